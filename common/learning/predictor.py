"""A loaded model with its normalisation: raw window(s) in, δx = (dx, dy, dθ) in metres/radians out.

The inference service, the offline evaluation and the latency benchmark all predict through this.
"""

from __future__ import annotations

import numpy as np
import torch

from odomlearn.common.learning.model import ModelConfig
from odomlearn.common.learning.normalization import Normalizer
from odomlearn.common.learning.prior import prior_of


class Predictor:
    def __init__(self, model: torch.nn.Module, cfg: ModelConfig, norm: Normalizer, version: int = -1) -> None:
        self.model = model.eval()
        self.cfg, self.norm, self.version = cfg, norm, version

    @classmethod
    def from_snapshot(cls, snap, expected: ModelConfig | None = None) -> Predictor:
        from odomlearn.common.learning.snapshot import from_snapshot

        model, cfg, norm = from_snapshot(snap, expected)
        return cls(model, cfg, norm, snap.version)

    @torch.inference_mode()
    def predict(self, window: np.ndarray) -> np.ndarray:
        """One (T, C) window → (3,) δx."""
        x = torch.from_numpy(self.norm.inputs(window)[None])
        return self.norm.untarget(self.model(x)[0].numpy().astype(np.float64)) + prior_of(self.cfg, window)

    @torch.inference_mode()
    def predict_batch(self, windows: np.ndarray, batch: int = 4096) -> np.ndarray:
        """(M, T, C) windows → (M, 3) δx, in chunks (offline evaluation)."""
        out = np.empty((len(windows), 3))
        for i in range(0, len(windows), batch):
            w = windows[i : i + batch]
            x = torch.from_numpy(self.norm.inputs(w))
            out[i : i + batch] = self.norm.untarget(self.model(x).numpy().astype(np.float64)) + prior_of(self.cfg, w)
        return out

"""A network behind a backend, with its normalisation and prior: raw window(s) in, δx = (dx, dy, dθ) in
metres/radians out.

The inference service, the offline evaluation, the snapshot probe and the latency benchmark all predict
through this. Two backends compute the network itself, standardised windows → standardised outputs:
"onnx" (ONNX Runtime on a graph built from the snapshot's tensors, common/learning/onnx_graph.py, no
torch) and "torch" (the training code's modules, common/learning/model.TorchNet). What surrounds the
network (Normalizer.inputs before, Normalizer.untarget and the prior after) is written once, in
Predictor._forward, for both.

No torch at import: the robot's inference process runs without it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np

from odomlearn.common.learning.config import ModelConfig
from odomlearn.common.learning.normalization import Normalizer
from odomlearn.common.learning.prior import prior_of
from odomlearn.common.learning.snapshot import PROBE_TOLERANCE, SnapshotError, VerifiedSnapshot, verify
from odomlearn.common.odometry.kinematics import wheels_still
from odomlearn.common.wire.channels import CHANNELS

if TYPE_CHECKING:
    import torch

    from odomlearn.common.wire.messages import WeightSnapshot

BACKENDS = ("onnx", "torch")
_VL, _VR, _WZ = CHANNELS.index("v_l"), CHANNELS.index("v_r"), CHANNELS.index("wz")
DEFAULT_BACKEND = "onnx"


class Net(Protocol):
    """A backend: standardised (B, T, C) float32 windows → standardised (B, 3) float32 outputs."""

    name: str

    def __call__(self, x: np.ndarray) -> np.ndarray: ...


def make_net(v: VerifiedSnapshot, backend: str = DEFAULT_BACKEND, threads: int | None = 1) -> Net:
    """The backend's network for a verified snapshot (imports onnxruntime or torch only now)."""
    if backend == "onnx":
        from odomlearn.common.learning.onnx_graph import OnnxNet, build_graph

        return OnnxNet(build_graph(v.cfg, v.params), threads=threads or 1)
    if backend == "torch":
        from odomlearn.common.learning.model import TorchNet
        from odomlearn.common.learning.snapshot import torch_model

        return TorchNet(torch_model(v), threads=threads)
    raise ValueError(f"unknown backend {backend!r}; known: {BACKENDS}")


class Predictor:
    def __init__(self, net: Net, cfg: ModelConfig, norm: Normalizer, version: int = -1) -> None:
        self.net, self.cfg, self.norm, self.version = net, cfg, norm, version

    @property
    def backend(self) -> str:
        return self.net.name

    @classmethod
    def from_torch(cls, model: torch.nn.Module, cfg: ModelConfig, norm: Normalizer, version: int = -1) -> Predictor:
        from odomlearn.common.learning.model import TorchNet

        return cls(TorchNet(model), cfg, norm, version)

    @classmethod
    def from_snapshot(
        cls,
        snap: WeightSnapshot,
        expected: ModelConfig | None = None,
        backend: str = DEFAULT_BACKEND,
        threads: int | None = 1,
    ) -> Predictor:
        """Verifies the snapshot, builds the backend, and checks it on the snapshot's probe; raises
        SnapshotError (reason bad_checksum, ..., backend_error, probe_mismatch)."""
        v = verify(snap, expected)
        try:
            net = make_net(v, backend, threads)
        except ImportError:  # a missing backend is an installation error, not a bad snapshot
            raise
        except Exception as exc:  # a graph that the onnx checker or ONNX Runtime refuses
            raise SnapshotError("backend_error", f"{backend}: {str(exc)[:300]}") from None
        p = cls(net, v.cfg, v.norm, v.version)
        p.check_probe(v.probe, v.probe_output)
        return p

    def check_probe(self, windows: np.ndarray, expected: np.ndarray) -> float:
        """max |δx − expected| over the windows, by the batch and the per-window path; raises
        SnapshotError("probe_mismatch") above PROBE_TOLERANCE."""
        err = max(
            float(np.max(np.abs(self.predict_batch(windows) - expected))),
            max(float(np.max(np.abs(self.predict(w) - e))) for w, e in zip(windows, expected)),
        )
        if not err <= PROBE_TOLERANCE:  # NaN fails too
            raise SnapshotError("probe_mismatch", f"{self.backend}: max |Δδx| {err:.3g} > {PROBE_TOLERANCE:g}")
        return err

    def network_deltas(self, windows: np.ndarray) -> np.ndarray:
        """(M, T, C) raw windows → (M, 3) δx of the network and its prior, without the standstill rule
        of _forward (for diagnostics: benchmarks/learner_steadiness.py)."""
        y = self.net(self.norm.inputs(windows))
        return self.norm.untarget(y.astype(np.float64)) + prior_of(self.cfg, windows)

    def _forward(self, windows: np.ndarray) -> np.ndarray:
        """(M, T, C) raw windows → (M, 3) δx: the one definition of what surrounds the network.
        A window whose newest sample is a standstill (kinematics.wheels_still) gives δx = 0: the
        network's output at rest is its targets' mean, which is motion (docs/model.md)."""
        d = self.network_deltas(windows)
        last = windows[:, -1, :]
        d[wheels_still(last[:, _VL], last[:, _VR], last[:, _WZ])] = 0.0
        return d

    def predict(self, window: np.ndarray) -> np.ndarray:
        """One (T, C) window → (3,) δx."""
        return self._forward(window[None])[0]

    def predict_batch(self, windows: np.ndarray, batch: int = 4096) -> np.ndarray:
        """(M, T, C) windows → (M, 3) δx, in chunks (offline evaluation)."""
        out = np.empty((len(windows), 3))
        for i in range(0, len(windows), batch):
            out[i : i + batch] = self._forward(windows[i : i + batch])
        return out

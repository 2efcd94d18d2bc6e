"""Standardisation of model inputs and targets, fitted once and then frozen.

Online learning cannot know the data's statistics in advance, so the trainer fits them on its
first labelled pairs (a warm-up) and freezes them: the snapshot carries them, and inference uses
exactly the same. Standard deviations are floored at physical scales so that a channel that
happens to be quiet during the warm-up (roll rate, say) is not blown up into pure noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from odomlearn.common.wire.messages import Normalization

# Floors, in channel order v_l, v_r [m/s], ax, ay, az [m/s²], wx, wy, wz [rad/s].
INPUT_STD_FLOOR = np.array([0.05, 0.05, 0.1, 0.1, 0.1, 0.05, 0.05, 0.05], dtype=np.float32)
# δx per 40 ms step: dx [m], dy [m], dθ [rad].
TARGET_STD_FLOOR = np.array([2e-3, 5e-4, 2e-3], dtype=np.float32)


@dataclass
class Normalizer:
    input_mean: np.ndarray
    input_std: np.ndarray
    target_mean: np.ndarray
    target_std: np.ndarray

    @classmethod
    def fit(cls, windows: np.ndarray, targets: np.ndarray) -> Normalizer:
        flat = windows.reshape(-1, windows.shape[-1])
        return cls(
            flat.mean(0).astype(np.float32),
            np.maximum(flat.std(0), INPUT_STD_FLOOR[: flat.shape[1]]).astype(np.float32),
            targets.mean(0).astype(np.float32),
            np.maximum(targets.std(0), TARGET_STD_FLOOR).astype(np.float32),
        )

    @classmethod
    def fit_correction(cls, cfg, windows: np.ndarray, targets: np.ndarray) -> Normalizer:
        """The learners' rule: fit on the correction targets − prior (ModelConfig cfg); where the
        gyro owns the heading (cfg.heading == "gyro") the dθ correction is 0, so its mean is too; an
        "auto" learner learns it like "learned" (and zeroes it in a snapshot that chooses the gyro)."""
        from odomlearn.common.learning.prior import prior_of

        norm = cls.fit(windows, targets - prior_of(cfg, windows))
        if getattr(cfg, "heading", "learned") == "gyro":
            norm.target_mean[2] = 0.0
        return norm

    def inputs(self, windows: np.ndarray) -> np.ndarray:
        return ((windows - self.input_mean) / self.input_std).astype(np.float32)

    def targets(self, targets: np.ndarray) -> np.ndarray:
        return ((targets - self.target_mean) / self.target_std).astype(np.float32)

    def untarget(self, y: np.ndarray) -> np.ndarray:
        return y * self.target_std + self.target_mean

    def to_message(self) -> Normalization:
        return Normalization(
            input_mean=self.input_mean.tolist(),
            input_std=self.input_std.tolist(),
            target_mean=self.target_mean.tolist(),
            target_std=self.target_std.tolist(),
        )

    @classmethod
    def from_message(cls, m: Normalization) -> Normalizer:
        f = lambda v: np.asarray(v, dtype=np.float32)  # noqa: E731
        return cls(f(m.input_mean), f(m.input_std), f(m.target_mean), f(m.target_std))

"""The kinematic prior the network corrects: δx_prior from the newest sample of each window.

    none        δx_prior = 0: the network predicts δx directly (the paper's formulation)
    wheel       the stock wheel odometry arc (v = (v_l + v_r)/2, ω = (v_r − v_l)/track_eff)
    gyro_wheel  wheel translation along an arc whose heading change is the gyro's wz·dt
                ("gyrodometry", what a user would write by hand)

With a prior, the network's output is the correction δx − δx_prior and its last layer starts at
zero, so an untrained model already gives the prior, and every optimiser step can only refine it.
Why this exists and what it changes is measured in docs/model.md.
"""

from __future__ import annotations

import numpy as np

from odomlearn.common.odometry.kinematics import arc_deltas, wheel_twist
from odomlearn.common.wire.channels import CHANNELS

PRIORS = ("none", "wheel", "gyro_wheel")
_VL, _VR, _WZ = CHANNELS.index("v_l"), CHANNELS.index("v_r"), CHANNELS.index("wz")


def prior_deltas(windows: np.ndarray, prior: str, track_eff: float, dt: float) -> np.ndarray:
    """(M, T, C) raw windows → (M, 3) prior pose changes for each window's newest sample."""
    last = np.asarray(windows, dtype=np.float64)[..., -1, :]
    if prior == "none":
        return np.zeros(last.shape[:-1] + (3,))
    v, w = wheel_twist(last[..., _VL], last[..., _VR], track_eff)
    if prior == "wheel":
        return arc_deltas(v * dt, w * dt)
    if prior == "gyro_wheel":  # the wheels' translation, the gyro's turn
        return arc_deltas(v * dt, last[..., _WZ] * dt)
    raise ValueError(f"unknown prior {prior!r}; known: {PRIORS}")


def prior_of(cfg, windows: np.ndarray) -> np.ndarray:
    """prior_deltas() with the prior settings of a ModelConfig."""
    return prior_deltas(windows, cfg.prior, cfg.track_eff, cfg.dt)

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

from odomlearn.common.wire.channels import CHANNELS

PRIORS = ("none", "wheel", "gyro_wheel")
_VL, _VR, _WZ = CHANNELS.index("v_l"), CHANNELS.index("v_r"), CHANNELS.index("wz")


def arc_deltas(dist: np.ndarray, dth: np.ndarray) -> np.ndarray:
    """(dx, dy, dθ) of a constant-curvature arc of length dist turning by dth (vectorised)."""
    # sin(θ)/θ = sinc(θ/π); (1 − cos θ)/θ = (θ/2)·sinc(θ/2π)²: both exact and finite at θ = 0.
    return np.stack([dist * np.sinc(dth / np.pi), dist * 0.5 * dth * np.sinc(dth / (2 * np.pi)) ** 2, dth], axis=-1)


def prior_deltas(windows: np.ndarray, prior: str, track_eff: float, dt: float) -> np.ndarray:
    """(M, T, C) raw windows → (M, 3) prior pose changes for each window's newest sample."""
    last = np.asarray(windows, dtype=np.float64)[..., -1, :]
    if prior == "none":
        return np.zeros(last.shape[:-1] + (3,))
    dist = 0.5 * (last[..., _VL] + last[..., _VR]) * dt
    if prior == "wheel":
        dth = (last[..., _VR] - last[..., _VL]) / track_eff * dt
    elif prior == "gyro_wheel":
        dth = last[..., _WZ] * dt
    else:
        raise ValueError(f"unknown prior {prior!r}; known: {PRIORS}")
    return arc_deltas(dist, dth)


def prior_of(cfg, windows: np.ndarray) -> np.ndarray:
    """prior_deltas() with the prior settings of a ModelConfig."""
    return prior_deltas(windows, cfg.prior, cfg.track_eff, cfg.dt)

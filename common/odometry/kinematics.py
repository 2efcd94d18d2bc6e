"""Differential-drive (wheel odometry) increments, shared by the simulator and the inference baseline.

A skid-steer robot's stock odometry treats it as a differential drive with an *effective* track
width (the Jackal's diff-drive controller: ``wheel_separation_multiplier · track``):

    v = (v_l + v_r) / 2,    ω = (v_r − v_l) / track_eff

and integrates (v, ω) over one sample period. Here the integration is the exact arc for constant
(v, ω) over dt, so the result does not depend on how finely the motion is sampled.
"""

from __future__ import annotations

import math

import numpy as np

#: Below this |dθ| the arc formulas switch to their Taylor series (avoids 0/0, keeps full precision).
_SMALL_ANGLE = 1e-6


def wheel_delta(v_l: float, v_r: float, dt: float, track_eff: float) -> tuple[float, float, float]:
    """Pose change (dx, dy, dθ) over dt, in the robot frame at the start of the interval.

    v_l, v_r: left/right wheel ground speeds [m/s] (encoder angular speed × wheel radius);
    dt: interval [s]; track_eff: effective track width [m] (geometric track × multiplier).
    Exact for constant wheel speeds over dt: the robot moves on an arc of curvature ω/v
    (dx = d·sin(dθ)/dθ, dy = d·(1 − cos dθ)/dθ with d = v·dt, dθ = ω·dt).
    """
    v = 0.5 * (v_l + v_r)
    dth = (v_r - v_l) / track_eff * dt
    d = v * dt
    if abs(dth) < _SMALL_ANGLE:
        # sin(x)/x ≈ 1 − x²/6, (1 − cos x)/x ≈ x/2 − x³/24
        return d * (1.0 - dth * dth / 6.0), d * (0.5 * dth - dth ** 3 / 24.0), dth
    return d * math.sin(dth) / dth, d * (1.0 - math.cos(dth)) / dth, dth


def wheel_deltas(v_l, v_r, dt: float, track_eff: float) -> np.ndarray:
    """Vectorised wheel_delta for arrays of wheel speeds: returns (N, 3) rows (dx, dy, dθ)."""
    v_l = np.asarray(v_l, dtype=float)
    v_r = np.asarray(v_r, dtype=float)
    d = 0.5 * (v_l + v_r) * dt
    dth = (v_r - v_l) / track_eff * dt
    # np.sinc(x) = sin(πx)/(πx) is well defined at 0:
    #   sin(θ)/θ = sinc(θ/π),  (1 − cos θ)/θ = 2 sin²(θ/2)/θ = (θ/2)·sinc(θ/2π)².
    s = np.sinc(dth / np.pi)
    c = 0.5 * dth * np.sinc(dth / (2.0 * np.pi)) ** 2
    return np.stack([d * s, d * c, dth], axis=-1)

"""Planar motion over one sample period: the arc formula, and the stock wheel odometry built on it.

A skid-steer robot's stock odometry treats it as a differential drive with an *effective* track
width (the Jackal's diff-drive controller: ``wheel_separation_multiplier · track``, see
common/odometry/robot.py):

    v = (v_l + v_r) / 2,    ω = (v_r − v_l) / track_eff

and integrates (v, ω) over one sample period. The integration is the exact arc for constant
(v, ω) over dt, so the result does not depend on how finely the motion is sampled. The same arc
turns the model's kinematic prior (common/learning/prior.py) into a pose change.
"""

from __future__ import annotations

import math

import numpy as np

#: Standstill, as the wheels report it: both wheel speeds at most STILL_SPEED [m/s]. The gyro-bias
#: estimator takes such samples as bias measurements; the learned odometry does not move on them.
STILL_SPEED = 1e-3
#: ...and the (bias-compensated) gyro at most STILL_RATE [rad/s]: a differential drive cannot turn with
#: both wheels still, so a gyro that says otherwise means the wheel data are stuck, not the robot.
STILL_RATE = 0.05


def wheels_still(v_l, v_r, wz) -> np.ndarray:
    """True where the robot stands still by its wheels (and its gyro agrees): see STILL_SPEED."""
    return (np.abs(v_l) <= STILL_SPEED) & (np.abs(v_r) <= STILL_SPEED) & (np.abs(wz) <= STILL_RATE)


def arc_deltas(dist, dth) -> np.ndarray:
    """(dx, dy, dθ) of a constant-curvature arc of length dist turning by dth, in the frame at its
    start: dx = d·sin(dθ)/dθ, dy = d·(1 − cos dθ)/dθ. Scalars give (3,), arrays (..., 3)."""
    dist = np.asarray(dist, dtype=float)
    dth = np.asarray(dth, dtype=float)
    # sin(θ)/θ = sinc(θ/π); (1 − cos θ)/θ = 2 sin²(θ/2)/θ = (θ/2)·sinc(θ/2π)²: exact and finite at θ = 0.
    return np.stack([dist * np.sinc(dth / np.pi), dist * 0.5 * dth * np.sinc(dth / (2.0 * np.pi)) ** 2, dth], axis=-1)


def arc_step(dist: float, dth: float) -> tuple[float, float, float]:
    """arc_deltas() of one step in plain floats: the per-sample path of the services, where numpy's
    per-call cost on a 3-vector is most of the time (the same formula; tests check they agree)."""
    if dth == 0.0:
        return (dist, 0.0, 0.0)
    h = math.sin(0.5 * dth)  # (1 − cos θ)/θ = 2 sin²(θ/2)/θ: no cancellation for small θ
    return (dist * math.sin(dth) / dth, dist * 2.0 * h * h / dth, dth)


def wheel_step(v_l: float, v_r: float, dt: float, track_eff: float) -> tuple[float, float, float]:
    """wheel_deltas() of one sample in plain floats (see arc_step)."""
    v, w = 0.5 * (v_l + v_r), (v_r - v_l) / track_eff
    return arc_step(v * dt, w * dt)


def gyro_wheel_step(v_l: float, v_r: float, wz: float, dt: float) -> tuple[float, float, float]:
    """The gyro-wheel step of one sample: the wheels' translation along an arc turning by the gyro's
    wz·dt (the model's kinematic prior, common/learning/prior.py, for one sample in plain floats)."""
    return arc_step(0.5 * (v_l + v_r) * dt, wz * dt)


def wheel_twist(v_l, v_r, track_eff: float):
    """Differential-drive twist (v [m/s], ω [rad/s]) of left/right wheel ground speeds."""
    return 0.5 * (v_l + v_r), (v_r - v_l) / track_eff


def wheel_speeds(v, w, track_eff: float):
    """The inverse of wheel_twist: (v_l, v_r) = v ∓ ω·track_eff/2."""
    return v - 0.5 * w * track_eff, v + 0.5 * w * track_eff


def wheel_deltas(v_l, v_r, dt: float, track_eff: float) -> np.ndarray:
    """Wheel-odometry pose changes over dt in the robot frame at the start of the interval.

    v_l, v_r: left/right wheel ground speeds [m/s] (encoder angular speed × wheel radius), scalars
    or arrays; dt: interval [s]; track_eff: effective track width [m]. Returns (3,) or (N, 3).
    """
    v, w = wheel_twist(np.asarray(v_l, dtype=float), np.asarray(v_r, dtype=float), track_eff)
    return arc_deltas(v * dt, w * dt)

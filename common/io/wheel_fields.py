"""Wheel speeds from a message's rate field, or from its positions differentiated on its stamps.

A JointState carries each wheel's angle (position) and, usually, its rate (velocity). Drivers do not
always fill the velocity in rad/s: a TurtleBot3's `velocity` reads about 0.007× the derivative of
its `position` on the real robot (a motor-unit rate), other drivers leave it empty or zero. The
positions are the encoder counts themselves, so they are the reference: every message's positions
are differentiated on the stream's own header stamps and compared with its velocities, and the
wheel speeds come from the field the topic map names (``wheels.field``).

A wheel odometry (nav_msgs/Odometry) is the same pair: its twist is the rate, its pose the position.
REP-105 puts the twist in the child frame (base_link), but some publishers give it in the parent
frame (odom: its linear x is then the world x velocity, v·cos(heading)), and a controller's
rolling-window twist lags its pose by a few hundred ms. Its pose increments, turned into the
earlier pose's frame, are the forward speed and the yaw rate the twist should have said.

A position difference spans at least BASELINE_S (about one 40 ms grid period, as encoders count
ticks over their sample interval): over a single 20 ms message period, 1 ms of stamp jitter is a 5 %
error on the speed. It is the mean speed about the middle of its span, and is stamped half a grid
period later: a fused sample at t describes the interval (t − 40 ms, t] (common/io/fusion.py), as the
IMU's interval mean and a velocity field counted over the last 40 ms do.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from odomlearn.common.io.fusion import GRID_NS
from odomlearn.common.io.signals import R_CLEAR, delay
from odomlearn.common.wire.channels import DT

BASELINE_S = 0.035  # shortest span a position difference is taken over [s]
MOVING = 0.1  # rad/s: joint rates below this are left out of the comparison (rest, creep)
MIN_COMPARED = 50  # joint samples the comparison needs
AGREE, PLAUSIBLE = 0.03, 0.10  # |velocity / d(position)/dt − 1| below: same unit; above PLAUSIBLE: another unit
R_AGREE = 0.9  # correlation of the two fields needed to call them the same signal
MAX_SERIES = 200_000  # odometry yaw rates kept for the twist's lag (over 5 h at 10 Hz)
MIN_TURN_SAMPLES = 250  # grid samples of turning the lag needs (10 s)


@dataclass
class FieldComparison:
    """The velocity field against the derivative of the position field, over the moving samples."""

    ratio: float  # velocity / (d position / dt): 1 when the velocity is in rad/s; 0 when it is empty or zero
    r: float  # their correlation (through zero)
    n: int  # samples compared
    of: str = "the derivative of position"  # what the velocity was compared with

    @property
    def agrees(self) -> bool:
        return abs(self.ratio - 1) <= AGREE and self.r >= R_AGREE

    @property
    def same_signal(self) -> bool:
        """The same signal, give or take a calibration (within PLAUSIBLE, r ≥ 0.95)."""
        return abs(self.ratio - 1) <= PLAUSIBLE and self.r >= 0.95

    @property
    def other_unit(self) -> bool:
        """The velocity is not the positions' rate in rad/s: another unit, another signal, or empty."""
        return abs(self.ratio - 1) > PLAUSIBLE or self.r < R_AGREE

    def line(self) -> str:
        return f"{self.ratio:.3g}× {self.of} (r = {self.r:+.2f} over {self.n} samples)"


class _Spans:
    """Per message, the newest earlier one at least BASELINE_S older (within the gap limit), and the
    running comparison of a rate field with the rates of the positions."""

    of = "the derivative of position"

    def __init__(self, max_gap_s: float) -> None:
        self.max_gap_ns = max(int(max_gap_s * 1e9), int(2 * BASELINE_S * 1e9))
        self.hist: deque[tuple[int, list[float], list[float] | None]] = deque(maxlen=512)
        self.out_of_order = 0
        self._vp = self._pp = self._vv = 0.0
        self._count = 0
        self.with_velocity = 0  # messages compared that carried velocities

    def _span(self, t_ns: int, pos: list[float], vel: list[float] | None):
        """The base entry this message spans from, or None (first messages, a gap, out of order)."""
        if self.hist and t_ns <= self.hist[-1][0]:
            self.out_of_order += 1  # a duplicate or a late message: its span would be ≤ 0
            return None
        base = None
        for entry in reversed(self.hist):
            if t_ns - entry[0] >= BASELINE_S * 1e9:
                base = entry
                break
        if base is not None:
            while self.hist[0][0] < base[0]:
                self.hist.popleft()  # later messages span from base or a newer one, never from these
        self.hist.append((t_ns, pos, vel))
        if base is None or t_ns - base[0] > self.max_gap_ns:
            return None  # a gap: no rate across it
        return base

    def _compare(self, rate: list[float], vel: list[float]) -> None:
        used = False
        for r, v in zip(rate, vel):
            if abs(r) > MOVING and math.isfinite(r) and math.isfinite(v):
                self._vp += v * r
                self._pp += r * r
                self._vv += v * v
                self._count += 1
                used = True
        self.with_velocity += used

    def comparison(self) -> FieldComparison | None:
        if self._count < MIN_COMPARED or self._pp <= 0:
            return None
        # Both fields carry noise (position differences most): the ratio of their norms, signed by their
        # product, is not pulled toward 0 as a least-squares slope on a noisy regressor would be.
        ratio = float(np.sign(self._vp) * np.sqrt(self._vv / self._pp))
        r = float(self._vp / np.sqrt(self._vv * self._pp)) if self._vv > 0 else 0.0
        return FieldComparison(ratio, r, self._count, self.of)


class JointDerivative(_Spans):
    """The positions of the mapped joints differentiated over ≥ BASELINE_S on the message stamps,
    and the running comparison of the velocity field with them."""

    def __init__(self, n_joints: int, max_gap_s: float) -> None:
        super().__init__(max_gap_s)
        self.n = n_joints

    def add(self, t_ns: int, pos: list[float], vel: list[float] | None) -> tuple[int, list[float]] | None:
        """(stamp, joint rates [rad/s], NaN where a joint is missing) for this message, or None (the
        first messages, a gap, or a stamp not after the previous one); the stamp is the middle of the
        span plus half a grid period. Plain floats: this runs once per message."""
        base = self._span(t_ns, pos, vel)
        if base is None:
            return None
        t_j, p_j, v_j = base
        dt = (t_ns - t_j) * 1e-9
        rate = [(p - q) / dt for p, q in zip(pos, p_j)]
        if vel is not None and v_j is not None:
            self._compare(rate, [0.5 * (a + b) for a, b in zip(vel, v_j)])  # the velocity's mean over the span
        return (t_ns + t_j) // 2 + GRID_NS // 2, rate


class OdometryDerivative(_Spans):
    """A wheel odometry's pose differentiated over ≥ BASELINE_S: (forward speed, yaw rate) in the
    frame of the span's middle heading, compared with its twist (linear.x, angular.z); and the
    twist's linear (x, y) compared with the pose's world-frame velocity, which it matches when the
    publisher gave the twist in the parent frame."""

    of = "the rate of its pose"

    def __init__(self, max_gap_s: float) -> None:
        super().__init__(max_gap_s)
        self.world = _Spans(max_gap_s)
        self.world.of = "the pose's velocity in the odometry's parent frame"
        self._yaw: list[tuple[int, float, float]] = []  # (stamp, the pose's yaw rate, the twist's)

    def twist_lag(self) -> tuple[float, float] | None:
        """(lag [s] by which the twist's yaw rate follows its pose's, their correlation at it), from
        the cross-correlation of the two on the 25 Hz grid; None without enough turning. A
        controller's rolling-window twist lags its pose (on a real Husky's recording, by 0.5 s)."""
        if len(self._yaw) < 20:
            return None
        a = np.array(self._yaw)
        t = (a[:, 0] - a[0, 0]) * 1e-9
        grid = np.arange(0.0, t[-1], DT)
        pose_w, twist_w = np.interp(grid, t, a[:, 1]), np.interp(grid, t, a[:, 2])
        if (np.abs(pose_w) > MOVING).sum() < MIN_TURN_SAMPLES:
            return None
        lag_s, r = delay(twist_w, pose_w)
        return (lag_s, r) if r > R_CLEAR else None

    def add(self, t_ns: int, pose: list[float], twist: list[float]) -> tuple[int, list[float]] | None:
        """pose (x, y, yaw), twist (linear.x, angular.z, linear.y) → (stamp, [v, ω]) or None."""
        base = self._span(t_ns, pose, twist)
        if base is None:
            return None
        t_j, p_j, tw_j = base
        dt = (t_ns - t_j) * 1e-9
        dx, dy = pose[0] - p_j[0], pose[1] - p_j[1]
        dyaw = math.remainder(pose[2] - p_j[2], math.tau)
        mid = p_j[2] + 0.5 * dyaw
        v = (dx * math.cos(mid) + dy * math.sin(mid)) / dt
        rate = [v, dyaw / dt]
        if tw_j is not None:
            mean = [0.5 * (a + b) for a, b in zip(twist, tw_j)]
            self._compare(rate, mean[:2])
            self.world._compare([dx / dt, dy / dt], [mean[0], mean[2]])
            if len(self._yaw) < MAX_SERIES:
                self._yaw.append(((t_ns + t_j) // 2, rate[1], mean[1]))
        return (t_ns + t_j) // 2 + GRID_NS // 2, rate

"""Is a predicted step physically possible? And is a model that keeps predicting impossible ones sick?

A model's δx for one 40 ms step must stay within what the robot can move in that time: its speed and
yaw-rate limits (the robot description's ``limits``; generic ground-robot limits when it has none),
with a margin, and never below what the wheels and the gyro of that very sample report (a robot
pushed faster than its controller limit is still measured correctly by its wheels). Beyond that the
step is replaced by the wheel δ, flagged and counted; a model doing it too often is unloaded.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

from odomlearn.common.odometry.robot import RobotDescription

GENERIC_V_MAX = 5.0  # m/s, a fast ground robot, for descriptions without limits
GENERIC_W_MAX = 10.0  # rad/s


@dataclass(frozen=True)
class StepBound:
    """The largest plausible |(dx, dy)| [m] and |dθ| [rad] of one sample period."""

    v_max: float
    w_max: float
    dt: float
    margin: float = 2.0

    @classmethod
    def for_robot(cls, robot: RobotDescription, margin: float = 2.0) -> StepBound:
        lim = robot.limits
        v, w = (lim.v_max, lim.w_max) if lim is not None else (GENERIC_V_MAX, GENERIC_W_MAX)
        return cls(v, w, robot.sample_period, margin)

    def violation(
        self, d: tuple[float, float, float], d_wheel: tuple[float, float, float], gyro_z: float
    ) -> str | None:
        """None if the step d = (dx, dy, dθ) is possible, else a short description of why not."""
        if not all(math.isfinite(v) for v in d):
            return "non-finite step"
        wheel_xy = math.hypot(d_wheel[0], d_wheel[1])
        max_xy = self.margin * max(self.v_max * self.dt, wheel_xy)
        max_th = self.margin * max(self.w_max * self.dt, abs(d_wheel[2]), abs(gyro_z) * self.dt)
        xy = math.hypot(d[0], d[1])
        if xy > max_xy:
            return f"|(dx, dy)| = {xy:.3g} m in {self.dt * 1e3:.0f} ms (at most {max_xy:.3g})"
        if abs(d[2]) > max_th:
            return f"|dθ| = {abs(d[2]):.3g} rad in {self.dt * 1e3:.0f} ms (at most {max_th:.3g})"
        return None


class ModelHealth:
    """Rolling record of a loaded model's impossible steps: sick when ``max_bad`` of the last
    ``window`` predictions were impossible, or ``max_run`` in a row."""

    def __init__(self, window: int = 250, max_bad: int = 25, max_run: int = 10) -> None:
        self.window, self.max_bad, self.max_run = window, max_bad, max_run
        self.reset()

    def reset(self) -> None:
        self.recent: collections.deque[bool] = collections.deque(maxlen=self.window)
        self.bad = 0
        self.run = 0
        self.last_reason = ""

    def record(self, reason: str | None) -> bool:
        """Records one prediction (reason None = fine); returns True when the model is now sick."""
        if len(self.recent) == self.window and self.recent[0]:
            self.bad -= 1
        bad = reason is not None
        self.recent.append(bad)
        self.bad += bad
        self.run = self.run + 1 if bad else 0
        if bad:
            self.last_reason = reason  # type: ignore[assignment]
        return self.bad >= self.max_bad or self.run >= self.max_run

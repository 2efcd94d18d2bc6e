"""The robot description: the one place a robot's geometry and stock calibration are written.

Every consumer takes a RobotDescription: the model's kinematic prior (through ModelConfig), wheel
odometry, the EKF baseline, bag import (wheel radius, controller track) and the simulator's nominal
calibration. Descriptions are small YAML files, `deploy/robots/<name>.yaml`, or any file given with
`--robot-description PATH`; `load_robot()` validates them (pydantic) and says what is wrong in one
line. Nothing falls back silently: every service logs which description it uses.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from odomlearn import deploy
from odomlearn.common.odometry.kinematics import wheel_deltas, wheel_step
from odomlearn.common.odometry.rotations import Rotation
from odomlearn.common.wire.channels import DT

log = logging.getLogger(__name__)
DEFAULT_ROBOT_DESCRIPTION = "jackal"


class RobotError(ValueError):
    """A robot description that cannot be used, as one line for the user."""


class WheelJoints(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    left: tuple[str, ...] = ()
    right: tuple[str, ...] = ()


class Limits(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    v_max: float = Field(gt=0, le=20)  # m/s
    w_max: float = Field(gt=0, le=50)  # rad/s


class RobotDescription(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    wheel_radius: float = Field(gt=0, le=5)  # m, nominal (what encoder ticks are scaled with)
    track: float = Field(gt=0, le=20)  # m, geometric left–right wheel distance
    wheelbase: float | None = Field(default=None, gt=0, le=20)  # m, front–rear (skid-steer only)
    wheel_separation_multiplier: float = Field(default=1.0, gt=0, le=10)  # stock calibration
    wheel_radius_multiplier: float = Field(default=1.0, gt=0, le=10)  # stock calibration
    imu_mount: Rotation = Rotation()  # IMU frame in base_link: v_base = R v_imu
    sample_period: float = DT  # s, the fused stream's period (the grid every service works on)
    wheel_joints: WheelJoints = WheelJoints()
    limits: Limits | None = None
    ekf: str | None = None  # EKF noise file (odomlearn tune-ekf), relative to this description
    path: str | None = None  # where it was loaded from (filled by load_robot)

    @field_validator("sample_period")
    @classmethod
    def _grid(cls, v: float) -> float:
        if abs(v - DT) > 1e-9:  # the window length T and the prior are defined on this grid
            raise ValueError(f"sample_period {v} s: odomlearn fuses every robot to {DT} s (25 Hz)")
        return v

    @property
    def track_eff(self) -> float:
        """Effective track of the stock calibration [m]: wheel_separation_multiplier × track."""
        return self.wheel_separation_multiplier * self.track

    def wheel_deltas(self, v_l, v_r) -> np.ndarray:
        """Stock wheel-odometry increments (N, 3) over one sample period (common/odometry/kinematics)."""
        return wheel_deltas(v_l, v_r, self.sample_period, self.track_eff)

    def wheel_step(self, v_l: float, v_r: float) -> tuple[float, float, float]:
        """wheel_deltas() of one sample in plain floats (the services' per-sample path)."""
        return wheel_step(float(v_l), float(v_r), self.sample_period, self.track_eff)

    def ekf_path(self) -> str | None:
        if self.ekf is None:
            return None
        base = Path(self.path).parent if self.path else Path(deploy.path("robots"))
        return str(base / self.ekf)


def builtin_robots() -> list[str]:
    return sorted(p.stem for p in Path(deploy.path("robots")).glob("*.yaml"))


@functools.lru_cache(maxsize=16)
def load_robot(spec: str = DEFAULT_ROBOT_DESCRIPTION) -> RobotDescription:
    """A robot by builtin name (deploy/robots/<name>.yaml) or by path to a YAML file."""
    path = Path(spec)
    if not (spec.endswith((".yaml", ".yml")) or path.exists()):
        path = Path(deploy.path("robots", f"{spec}.yaml"))
        if not path.exists():
            raise RobotError(f"no robot description {spec!r}: give a YAML file or one of {', '.join(builtin_robots())}")
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise RobotError(f"robot description {path}: {' '.join(str(exc).split())[:200]}") from None
    if not isinstance(data, dict):
        raise RobotError(f"robot description {path}: expected a mapping")
    try:
        return RobotDescription.model_validate({**data, "path": str(path)})
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err.get("loc", ())) or "(top level)"
        raise RobotError(f"robot description {path}: {where}: {err.get('msg', 'invalid')}") from None


def default_robot() -> RobotDescription:
    return load_robot(DEFAULT_ROBOT_DESCRIPTION)

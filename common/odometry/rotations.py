"""3D rotations where the planar robot meets its sensors: IMU mounts and quaternion ↔ yaw.

Conventions are ROS's: a joint's rpy is R = Rz(yaw) Ry(pitch) Rx(roll) (URDF/tf); quaternions are
(x, y, z, w).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, model_validator


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll): the URDF/tf convention of a joint's rpy."""
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll),
        math.sin(roll),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(yaw),
        math.sin(yaw),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def quaternion_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if n < 1e-9:
        raise ValueError("zero quaternion")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_rpy(R: np.ndarray) -> tuple[float, float, float]:
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    if abs(R[2, 0]) < 1 - 1e-9:
        return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])
    return 0.0, pitch, math.atan2(-R[0, 1], R[1, 1])  # gimbal lock: put it all in yaw


def quaternion_yaw(x: float, y: float, z: float, w: float) -> float:
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def yaw_quaternion(theta: float) -> tuple[float, float, float, float]:
    """(qx, qy, qz, qw) of a rotation by theta about z."""
    return 0.0, 0.0, math.sin(0.5 * theta), math.cos(0.5 * theta)


class Rotation(BaseModel):
    """IMU frame → base_link: the orientation of the IMU in base_link (the static tf base_link →
    imu_link, or the URDF joint's rpy), so v_base = R · v_imu. Give exactly one form; none is identity."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    rpy_deg: tuple[float, float, float] | None = None
    rpy: tuple[float, float, float] | None = None  # radians
    quaternion: tuple[float, float, float, float] | None = None  # x, y, z, w

    @model_validator(mode="after")
    def _one(self) -> Rotation:
        given = [k for k in ("rpy_deg", "rpy", "quaternion") if getattr(self, k) is not None]
        if len(given) > 1:
            raise ValueError(f"give one of rpy_deg, rpy, quaternion, not {' and '.join(given)}")
        if self.quaternion is not None and sum(v * v for v in self.quaternion) < 1e-12:
            raise ValueError("quaternion is zero")
        return self

    def matrix(self) -> np.ndarray:
        if self.quaternion is not None:
            return quaternion_matrix(*self.quaternion)
        if self.rpy is not None:
            return rpy_matrix(*self.rpy)
        if self.rpy_deg is not None:
            return rpy_matrix(*(math.radians(v) for v in self.rpy_deg))
        return np.eye(3)

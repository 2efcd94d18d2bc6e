"""What a recording says beyond its 25 Hz fused stream, for the checks that need it.

The fused stream keeps the planar label pose and the wheel speeds of the topic map's choice. Some
causes can only be told apart with what was dropped on the way:

- the JointState's other field (common/io/wheel_fields.py): a velocity field that is not the rate of the
  positions names the field, not the wheel geometry, as the cause of wrong wheel speeds;
- the label sensor's 3D motion: in its own frame, its velocity points along the robot's forward
  axis and its angular velocity along the robot's up axis, whatever frame convention the sensor
  uses (a camera optical frame, a y-up mocap): that measures the rotation of the label frame;
- the robot's URDF and static transforms (common/io/urdf.py): wheel radius, track, IMU mount.

A bag import has all of it (MessageDecoder with keep_label_poses); a fused file or a live stream
has none, and the checks then say what they cannot tell.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from odomlearn.common.io.urdf import RobotModel
from odomlearn.common.io.wheel_fields import FieldComparison


@dataclass
class LabelMotion:
    """The label sensor's motion on the fused grid, in the sensor's own frame."""

    v: np.ndarray  # (N, 3) velocity [label units/s]
    w: np.ndarray  # (N, 3) angular velocity [rad/s]
    world_z: np.ndarray  # (N, 3) the label world frame's z axis in the sensor frame
    ok: np.ndarray  # (N,) bool: both neighbouring label messages within the label gap


@dataclass
class Evidence:
    wheel_type: str | None = None  # joint_state | odometry (None: not known, a fused file)
    wheel_field: str | None = None  # velocity | position: the field the wheel speeds were taken from
    fields: FieldComparison | None = None  # the velocity field (twist) against d(position)/dt (the pose's rate)
    label_motion: LabelMotion | None = None
    robot_model: RobotModel | None = None
    twist_world: FieldComparison | None = None  # odometry: the twist against the pose's parent-frame velocity
    twist_lag: tuple[float, float] | None = None  # odometry: (lag [s], r) of its twist's yaw rate behind its pose's
    # sensor: the label source measures its orientation (VIO, mocap); track: a GNSS track's heading,
    # derived from positions (common/io/gnss.py), whose yaw rate says nothing about a gyro's scale
    label_heading: str = "sensor"


def _rotvec(R: np.ndarray) -> np.ndarray:
    """(K, 3) rotation vectors of (K, 3, 3) rotations (axis × angle)."""
    vee = 0.5 * np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    s = np.linalg.norm(vee, axis=1)
    c = 0.5 * (np.trace(R, axis1=1, axis2=2) - 1)
    angle = np.arctan2(s, c)
    k = np.where(s > 1e-9, angle / np.maximum(s, 1e-12), 1.0)
    return vee * k[:, None]


def label_motion(poses: list[tuple[int, np.ndarray]], stamps_ns: np.ndarray, max_gap_s: float) -> LabelMotion | None:
    """The sensor-frame velocity and angular velocity of the label messages (stamp, [x, y, z, R row
    by row]) between consecutive messages, interpolated at the fused stamps; None with too few."""
    if len(poses) < 20 or len(stamps_ns) < 20:
        return None
    t = np.array([p[0] for p in poses], dtype=np.int64)
    a = np.stack([p[1] for p in poses])
    order = np.argsort(t, kind="stable")
    t, a = t[order], a[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    t, a = t[keep], a[keep]
    p, R = a[:, :3], a[:, 3:].reshape(-1, 3, 3)
    dt = np.diff(t) * 1e-9
    good = (dt > 1e-4) & (dt <= max_gap_s)
    Rt = np.transpose(R[:-1], (0, 2, 1))
    v = np.einsum("kij,kj->ki", Rt, p[1:] - p[:-1]) / dt[:, None]
    w = _rotvec(Rt @ R[1:]) / dt[:, None]
    world_z = R[:-1, 2, :]  # row 2 of R_WC: the world z axis in sensor coordinates
    mid = (t[:-1] + t[1:]) // 2
    mid, v, w, world_z = mid[good], v[good], w[good], world_z[good]
    if len(mid) < 10:
        return None
    # A grid stamp takes the step whose span holds it (steps are ~33 ms at 30 Hz; the grid is 40 ms).
    t_end = t[1:][good]
    t_start = t[:-1][good]
    i = np.clip(np.searchsorted(t_end, stamps_ns, "left"), 0, len(mid) - 1)
    ok = (t_start[i] <= stamps_ns) & (stamps_ns <= t_end[i])
    return LabelMotion(v=v[i], w=w[i], world_z=world_z[i], ok=ok)

"""The topic map, and the one conversion of ROS messages into the raw streams that fusion takes.

The topic map (YAML or TOML, see deploy/topic_map.example.yaml and docs/bags.md) says which topic
is the IMU, the wheels and the labels, how the IMU is mounted, which joint is which wheel, and
the small corrections `odomlearn calibrate` measures (time offsets, accelerometer scale, label
scale). Bags (common/io/bags.py) and live ROS 2 topics (common/ros2/source.py) both turn their
messages into stream rows with MessageDecoder, so a message means the same wherever it comes from.
Every problem raises BagError with a one-line message that names it.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from odomlearn.common.io.fusion import FusionConfig, Streams
from odomlearn.common.odometry import se2
from odomlearn.common.odometry.kinematics import wheel_speeds
from odomlearn.common.odometry.robot import RobotDescription
from odomlearn.common.odometry.rotations import Rotation, quaternion_yaw

IMU_TYPE = "sensor_msgs/msg/Imu"
JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped")
LABEL_TYPES = (ODOMETRY_TYPE, *POSE_TYPES)
WHEEL_TYPES = (JOINT_STATE_TYPE, ODOMETRY_TYPE)
ROLE_TYPES = {"imu": (IMU_TYPE,), "wheels": WHEEL_TYPES, "labels": LABEL_TYPES}


class BagError(Exception):
    """A bag, topic-map or live-source problem, as one line for the user (no traceback)."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ImuMap(_Model):
    topic: str
    # IMU frame in base_link (v_base = R v_imu); default: the robot description's imu_mount.
    rotation: Rotation | None = None
    # Multiplies linear_acceleration before the rotation: 9.80665 for an IMU that reports g, −1 for a
    # driver that reports acceleration (−9.81 on "up" at rest) instead of specific force (REP-145).
    accel_scale: float = Field(1.0, ge=-20, le=20)
    # Added to the header stamps [s]: the IMU's delay against the wheels (odomlearn calibrate).
    time_offset_s: float = Field(0.0, ge=-10, le=10)

    @field_validator("accel_scale")
    @classmethod
    def _nonzero(cls, v: float) -> float:
        if abs(v) < 1e-3:
            raise ValueError("accel_scale must not be zero")
        return v


class Joint(_Model):
    name: str
    side: Literal["left", "right"]
    sign: Literal[1, -1] = 1  # -1 when forward driving turns this joint backwards (mirrored motor)


class WheelMap(_Model):
    topic: str
    type: Literal["joint_state", "odometry"] | None = None  # default: from the topic's message type
    # m, joint_state: ground speed = ω · radius (default: the robot description's nominal radius)
    radius: float | None = Field(None, gt=0, le=5)
    joints: list[Joint] = []  # joint_state: which joint is which wheel (2 or 4, averaged per side)
    # m, odometry: v_l,r = v ∓ ω · track / 2 (default: the robot description's effective track, i.e.
    # that of the controller that published the twist)
    track: float | None = Field(None, gt=0, le=20)

    @model_validator(mode="after")
    def _sides(self) -> WheelMap:
        if self.joints:
            sides = {j.side for j in self.joints}
            if sides != {"left", "right"}:
                raise ValueError("joints: need at least one left and one right wheel")
            names = [j.name for j in self.joints]
            if len(set(names)) != len(names):
                raise ValueError("joints: a joint is listed twice")
        return self


class LabelMap(_Model):
    topic: str
    # Pose of the label sensor (camera, mocap marker) in base_link: x [m], y [m], yaw [deg].
    extrinsic: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # The label's length unit against metres: positions are divided by it (a VIO whose map is 1.34×
    # too large has scale 1.34; odomlearn calibrate measures it against the wheels and accelerometer).
    scale: float = Field(1.0, gt=1e-4, le=1e4)
    # Added to the header stamps [s]: the labels' delay against the wheels (odomlearn calibrate).
    time_offset_s: float = Field(0.0, ge=-10, le=10)


class FusionMap(_Model):
    label_gap_s: float = Field(0.2, gt=0, le=60)
    wheel_gap_s: float = Field(0.2, gt=0, le=60)
    imu_gap_s: float = Field(0.1, gt=0, le=60)


class TopicMap(_Model):
    imu: ImuMap
    wheels: WheelMap
    labels: LabelMap | None = None
    fusion: FusionMap = FusionMap()
    stamps: Literal["header", "receive"] = "header"  # header stamps unless a driver leaves them empty

    def fusion_config(self) -> FusionConfig:
        return FusionConfig(
            label_gap_s=self.fusion.label_gap_s, wheel_gap_s=self.fusion.wheel_gap_s, imu_gap_s=self.fusion.imu_gap_s
        )

    def topics(self) -> dict[str, str]:
        """role → topic."""
        out = {"imu": self.imu.topic, "wheels": self.wheels.topic}
        if self.labels is not None:
            out["labels"] = self.labels.topic
        return out

    def dump(self) -> dict:
        """Plain data without the defaults (what a user would write)."""
        return self.model_dump(mode="json", exclude_defaults=True)


def parse_topic_map(data: Any, source: str = "topic map") -> TopicMap:
    if not isinstance(data, dict):
        raise BagError(f"{source}: expected a mapping with imu, wheels and labels, got {type(data).__name__}")
    try:
        return TopicMap.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err.get("loc", ())) or "(top level)"
        msg = err.get("msg", "invalid").removeprefix("Value error, ")
        raise BagError(f"{source}: {where}: {msg}") from None


def load_topic_map(path: str | Path) -> TopicMap:
    """A YAML (.yaml/.yml, or anything else) or TOML (.toml) topic map."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise BagError(f"topic map {p}: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(text) if p.suffix == ".toml" else yaml.safe_load(text)
    except (tomllib.TOMLDecodeError, yaml.YAMLError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise BagError(f"topic map {p}: not valid {'TOML' if p.suffix == '.toml' else 'YAML'}: {first}") from None
    return parse_topic_map(data, f"topic map {p}")


# ----------------------------------------------------------------------------------------------
# Messages → stream rows
# ----------------------------------------------------------------------------------------------


def header_stamp(msg, receive_ns: int, use_header: bool) -> tuple[int, bool]:
    """(stamp [ns], from the header?): the header stamp, or the receive time when it is zero."""
    if use_header:
        h = getattr(msg, "header", None)
        if h is not None:
            ns = int(h.stamp.sec) * 1_000_000_000 + int(h.stamp.nanosec)
            if ns > 0:
                return ns, True
    return int(receive_ns), False


def planar_pose(msg, msgtype: str) -> tuple[float, float, float]:
    """x, y, yaw of an Odometry, PoseStamped or PoseWithCovarianceStamped."""
    pose = msg.pose.pose if msgtype in (ODOMETRY_TYPE, POSE_TYPES[1]) else msg.pose
    q = pose.orientation
    return float(pose.position.x), float(pose.position.y), quaternion_yaw(q.x, q.y, q.z, q.w)


@dataclass
class ExtractStats:
    messages: dict[str, int] = field(default_factory=lambda: {"imu": 0, "wheels": 0, "labels": 0})
    receive_stamps: dict[str, int] = field(default_factory=lambda: {"imu": 0, "wheels": 0, "labels": 0})
    incomplete: int = 0  # JointState messages missing every joint of one side
    no_velocity: int = 0  # JointState messages without velocities
    seen_joints: set[str] = field(default_factory=set)

    def lines(self) -> list[str]:
        out = [f"read {', '.join(f'{n} {k}' for k, n in self.messages.items())} messages"]
        for k, n in self.receive_stamps.items():
            if n:
                out.append(f"{k}: {n} messages without a header stamp used their receive time")
        if self.incomplete:
            out.append(f"wheels: {self.incomplete} JointState messages lacked one side's joints (dropped)")
        if self.no_velocity:
            out.append(f"wheels: {self.no_velocity} JointState messages without velocities dropped")
        return out


class MessageDecoder:
    """One message of a role → (stamp [ns], row) in base_link, or None when it carries no usable row.

    imu: (ax, ay, az, wx, wy, wz) = R · (accel_scale · a, ω); wheels: (v_l, v_r) [m/s] from the
    joints (velocity × radius × sign, averaged per side) or an odometry twist (v ∓ ω·track/2);
    labels: the base pose (x, y, yaw) = (sensor pose / scale) ⊞ extrinsic⁻¹. Stamps are header
    stamps plus the map's time offsets. Radius, track and mount default to the robot description's.
    """

    def __init__(self, tm: TopicMap, robot: RobotDescription, wheel_type: str, label_type: str | None) -> None:
        self.tm, self.wheel_type, self.label_type = tm, wheel_type, label_type
        rot = tm.imu.rotation if tm.imu.rotation is not None else robot.imu_mount
        self.R = rot.matrix()
        self.accel_scale = tm.imu.accel_scale
        self.use_header = tm.stamps == "header"
        self.radius = tm.wheels.radius or robot.wheel_radius * robot.wheel_radius_multiplier
        self.track = tm.wheels.track or robot.track_eff
        self.joints = {j.name: (0 if j.side == "left" else 1, j.sign * self.radius) for j in tm.wheels.joints}
        self.offset = {
            "imu": int(round(tm.imu.time_offset_s * 1e9)),
            "wheels": 0,
            "labels": int(round(tm.labels.time_offset_s * 1e9)) if tm.labels else 0,
        }
        self.ext = None
        self.label_scale = 1.0
        if tm.labels is not None:
            ex, ey, eyaw = tm.labels.extrinsic
            self.ext = se2.inverse(np.array([ex, ey, math.radians(eyaw)]))
            self.label_scale = tm.labels.scale
        self.stats = ExtractStats()

    def _stamp(self, role: str, msg, recv: int) -> int:
        t, hdr = header_stamp(msg, recv, self.use_header)
        self.stats.messages[role] += 1
        self.stats.receive_stamps[role] += not hdr
        return t + self.offset[role]

    def imu(self, msg, recv: int) -> tuple[int, np.ndarray]:
        t = self._stamp("imu", msg, recv)
        a, w = msg.linear_acceleration, msg.angular_velocity
        acc = self.R @ (self.accel_scale * np.array([a.x, a.y, a.z], dtype=np.float64))
        return t, np.concatenate([acc, self.R @ np.array([w.x, w.y, w.z], dtype=np.float64)])

    def wheels(self, msg, recv: int) -> tuple[int, np.ndarray] | None:
        t = self._stamp("wheels", msg, recv)
        if self.wheel_type == ODOMETRY_TYPE:
            v, om = float(msg.twist.twist.linear.x), float(msg.twist.twist.angular.z)
            return t, np.array(wheel_speeds(v, om, self.track))
        vel, names = msg.velocity, list(msg.name)
        self.stats.seen_joints.update(names)
        if len(vel) != len(names):
            self.stats.no_velocity += 1
            return None
        sums, ns = [0.0, 0.0], [0, 0]
        for name, v in zip(names, vel):
            if name in self.joints:
                side, k = self.joints[name]
                sums[side] += float(v) * k
                ns[side] += 1
        if ns[0] == 0 or ns[1] == 0:
            self.stats.incomplete += 1
            return None
        return t, np.array([sums[0] / ns[0], sums[1] / ns[1]])

    def label(self, msg, recv: int) -> tuple[int, np.ndarray]:
        t = self._stamp("labels", msg, recv)
        x, y, yaw = planar_pose(msg, self.label_type or ODOMETRY_TYPE)
        pose = np.array([x / self.label_scale, y / self.label_scale, yaw])
        return t, se2.compose(pose, self.ext)  # sensor pose ⊞ (sensor → base)

    def decode(self, role: str, msg, recv: int) -> tuple[int, np.ndarray] | None:
        return {"imu": self.imu, "wheels": self.wheels, "labels": self.label}[role](msg, recv)


def streams_from_rows(rows: dict[str, tuple[list[int], list[Any]]], has_labels: bool) -> Streams:
    def arr(role: str, width: int) -> tuple[np.ndarray, np.ndarray]:
        t, v = rows[role]
        return np.array(t, dtype=np.int64), np.array(v, dtype=np.float64).reshape(-1, width)

    imu_t, imu = arr("imu", 6)
    wheel_t, wheel = arr("wheels", 2)
    lab_t, lab = arr("labels", 3)
    return Streams(imu_t, imu, wheel_t, wheel, lab_t if has_labels else None, lab if has_labels else None)

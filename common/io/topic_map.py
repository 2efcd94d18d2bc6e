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

from odomlearn.common.io.evidence import Evidence, label_motion
from odomlearn.common.io.fusion import FusionConfig, Streams
from odomlearn.common.io.gnss import NAVSATFIX_TYPE, GnssStats, GnssTrack, horizontal_sigma
from odomlearn.common.io.urdf import RobotModel
from odomlearn.common.io.wheel_fields import BASELINE_S, FieldComparison, JointDerivative, OdometryDerivative
from odomlearn.common.odometry import se2
from odomlearn.common.odometry.kinematics import wheel_speeds
from odomlearn.common.odometry.robot import RobotDescription
from odomlearn.common.odometry.rotations import Rotation, quaternion_matrix, quaternion_yaw

IMU_TYPE = "sensor_msgs/msg/Imu"
JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped")
LABEL_TYPES = (ODOMETRY_TYPE, *POSE_TYPES)
# Recordings may also be labelled by a GNSS receiver (common/io/gnss.py). Not live: its headings
# come half a window late, after the fusion has already decided those samples.
RECORDING_LABEL_TYPES = (*LABEL_TYPES, NAVSATFIX_TYPE)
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
    # Multiplies angular_velocity before the rotation: 0.0174533 (π/180) for a gyro that reports deg/s.
    gyro_scale: float = Field(1.0, ge=-100, le=100)
    # Added to the header stamps [s]: the IMU's delay against the wheels (odomlearn calibrate).
    time_offset_s: float = Field(0.0, ge=-10, le=10)

    @field_validator("accel_scale", "gyro_scale")
    @classmethod
    def _nonzero(cls, v: float) -> float:
        if abs(v) < 1e-3:
            raise ValueError("must not be zero")
        return v


class Joint(_Model):
    name: str
    side: Literal["left", "right"]
    sign: Literal[1, -1] = 1  # -1 when forward driving turns this joint backwards (mirrored motor)


class WheelMap(_Model):
    topic: str
    type: Literal["joint_state", "odometry"] | None = None  # default: from the topic's message type
    # The wheel speeds from the rate field (JointState velocity, Odometry twist), or from the positions
    # differentiated on the messages' own stamps (JointState position, Odometry pose): for drivers whose
    # velocity is not rad/s or is empty, and odometry whose twist is in the wrong frame or lags its pose.
    field: Literal["velocity", "position"] = "velocity"
    # m, joint_state: ground speed = ω · radius (default: the robot description's nominal radius)
    radius: float | None = Field(None, gt=0, le=5)
    joints: list[Joint] = []  # joint_state: which joint is which wheel (2 or 4, averaged per side)
    # m, odometry: v_l,r = v ∓ ω · track / 2 (default: the robot description's effective track, i.e.
    # that of the controller that published the twist)
    track: float | None = Field(None, gt=0, le=20)
    # odometry: its frames are left-handed (y and yaw negated, a mirrored convention): the pose (x, y, ψ)
    # and the twist (vx, vy, ω) are read as (x, −y, −ψ) and (vx, −vy, −ω), before anything else
    mirror: bool = False
    # odometry: the frame of the twist's linear part: child (base_link, REP-105) or parent (odom: the
    # forward speed is then vx·cos ψ + vy·sin ψ, with ψ the pose's own yaw)
    twist_frame: Literal["child", "parent"] = "child"

    @model_validator(mode="after")
    def _sides(self) -> WheelMap:
        if self.joints:
            sides = {j.side for j in self.joints}
            if sides != {"left", "right"}:
                raise ValueError("joints: need at least one left and one right wheel")
            names = [j.name for j in self.joints]
            if len(set(names)) != len(names):
                raise ValueError("joints: a joint is listed twice")
        if self.type == "odometry" and (self.radius is not None or self.joints):
            raise ValueError("radius and joints are for type joint_state (an odometry twist has neither)")
        if (self.type == "joint_state" or self.joints) and (self.mirror or self.twist_frame != "child"):
            # A JointState has no frame: a mirrored one has its joints' sides swapped.
            raise ValueError("mirror and twist_frame are for type odometry (a JointState's mirror: swap its sides)")
        return self


class GnssMap(_Model):
    """sensor_msgs/NavSatFix labels (common/io/gnss.py): the heading is the track's chord between the
    fixes half_window_s before and after each fix; a chord too short for the fixes' noise gives no
    label: shorter than min_chord_m when given, else than the one whose heading error is
    max_heading_sigma_rad for the fixes' reported covariance (0.5 m when they report none)."""

    half_window_s: float = Field(1.0, gt=0, le=30)
    min_chord_m: float | None = Field(None, gt=0, le=100)
    max_heading_sigma_rad: float = Field(0.05, gt=0, le=1)


class LabelMap(_Model):
    topic: str
    # NavSatFix labels only: how their heading is taken from the track (extrinsic = the antenna's x, y).
    gnss: GnssMap = GnssMap()
    # Pose of the label sensor (camera, mocap marker) in base_link: x [m], y [m], yaw [deg].
    extrinsic: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # The label's length unit against metres: positions are divided by it (a VIO whose map is 1.34×
    # too large has scale 1.34; odomlearn calibrate measures it against the wheels and accelerometer).
    scale: float = Field(1.0, gt=1e-4, le=1e4)
    # Added to the header stamps [s]: the labels' delay against the wheels (odomlearn calibrate).
    time_offset_s: float = Field(0.0, ge=-10, le=10)
    # Orientation of the label sensor's frame in base_link (v_base = R v_sensor) when its poses are not
    # REP-103 (a camera optical frame: {rpy_deg: [-90, 0, -90]}; a y-up mocap: {rpy_deg: [90, 0, 0]}).
    # Given, the labels are the sensor's 3D motion since its first pose, turned into base_link's (its
    # world frame then does not matter); the extrinsic's yaw must then be 0 (it is part of the rotation).
    rotation: Rotation | None = None
    # The label frames are left-handed (y and yaw negated): each pose is reflected (x, y, ψ) → (x, −y, −ψ)
    # (a 3D pose: p → S p, R → S R S, S = diag(1, −1, 1)) before the scale, extrinsic and rotation.
    mirror: bool = False

    @model_validator(mode="after")
    def _yaw_once(self) -> LabelMap:
        if self.rotation is not None and self.extrinsic[2] != 0:
            raise ValueError("extrinsic: with rotation, give the sensor's yaw in rotation (extrinsic yaw 0)")
        return self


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


MIRROR = np.diag([1.0, -1.0, 1.0])  # the reflection y → −y of a left-handed frame


def mirrored_planar(x: float, y: float, yaw: float) -> tuple[float, float, float]:
    """A planar pose of a left-handed frame in the right-handed one: (x, −y, −ψ)."""
    return x, -y, -yaw


def mirrored_3d(p: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A 3D pose of a left-handed frame in the right-handed one: (S p, S R S), S = diag(1, −1, 1). Its
    yaw is −ψ and its planar position (x, −y): the same as mirrored_planar."""
    return MIRROR @ p, MIRROR @ R @ MIRROR


def pose_3d(msg, msgtype: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(position (3,), rotation matrix) of an Odometry, PoseStamped or PoseWithCovarianceStamped;
    None for a zero quaternion."""
    pose = msg.pose.pose if msgtype in (ODOMETRY_TYPE, POSE_TYPES[1]) else msg.pose
    q, p = pose.orientation, pose.position
    try:
        R = quaternion_matrix(float(q.x), float(q.y), float(q.z), float(q.w))
    except ValueError:
        return None
    return np.array([float(p.x), float(p.y), float(p.z)]), R


MAX_RAW_LABELS = 200_000  # label poses kept for the label-frame check (over an hour at 30 Hz)


@dataclass
class ExtractStats:
    messages: dict[str, int] = field(default_factory=lambda: {"imu": 0, "wheels": 0, "labels": 0})
    receive_stamps: dict[str, int] = field(default_factory=lambda: {"imu": 0, "wheels": 0, "labels": 0})
    incomplete: int = 0  # JointState messages missing every joint of one side
    no_velocity: int = 0  # JointState messages without velocities
    no_position: int = 0  # JointState messages without positions
    seen_joints: set[str] = field(default_factory=set)
    wheel_field: str | None = None  # JointState: the field the wheel speeds were taken from
    fields: FieldComparison | None = None  # the velocity field (twist) against d(position)/dt (the pose's rate)
    twist_world: FieldComparison | None = None  # Odometry: the twist's linear x, y against the pose's world velocity
    position_out_of_order: int = 0  # JointState messages whose stamp did not follow the previous one
    # (stamp [ns], [x, y, z, rotation matrix row by row]) of each label (MessageDecoder keep_label_poses)
    label_poses: list[tuple[int, np.ndarray]] = field(default_factory=list)
    wheel_type: str | None = None  # joint_state | odometry: what the wheel topic is
    gnss: GnssStats | None = None  # NavSatFix labels: fixes read, dropped and not labelled
    odometry: OdometryDerivative | None = None  # wheel odometry: its twist against its pose (the twist's lag)
    robot_model: RobotModel | None = None  # the recording's URDF and /tf_static (common/io/urdf.py)

    def lines(self) -> list[str]:
        out = [f"read {', '.join(f'{n} {k}' for k, n in self.messages.items())} messages"]
        if self.robot_model is not None:
            out.append(self.robot_model.line())
        for k, n in self.receive_stamps.items():
            if n:
                out.append(f"{k}: {n} messages without a header stamp used their receive time")
        if self.incomplete:
            out.append(f"wheels: {self.incomplete} JointState messages lacked one side's joints (dropped)")
        if self.wheel_field is not None:
            out.append(self.field_line())
        if self.no_velocity and self.wheel_field == "velocity":
            out.append(f"wheels: {self.no_velocity} JointState messages without velocities dropped")
        if self.no_position and self.wheel_field == "position":
            out.append(f"wheels: {self.no_position} JointState messages without positions dropped")
        if self.position_out_of_order and self.wheel_field == "position":
            n = self.position_out_of_order
            out.append(f"wheels: {n} JointState messages duplicated or older than the previous one dropped")
        if self.gnss is not None:
            out.append(self.gnss.line())
        return out

    def field_line(self) -> str:
        """Which field the wheel speeds are from, and what the other one says."""
        odom = self.wheel_type == "odometry"
        rate, pos = ("twist", "pose") if odom else ("velocity field", "position field")
        kind = "Odometry" if odom else "JointState"
        if self.wheel_field == "position":
            head = (
                f"wheels: speeds from the {kind} {pos} (differentiated over ≥ "
                f"{BASELINE_S * 1e3:.0f} ms on the message stamps)"
            )
            if self.fields is not None:
                return f"{head}; its {rate} reads {self.fields.line()}"
            return head + (f"; it has no {rate}" if self.no_velocity else "")
        head = f"wheels: speeds from the {kind} {rate}"
        if self.fields is not None:
            return f"{head} ({self.fields.line()})"
        return head + (f"; no {pos} to compare it with" if self.no_position else "")


class MessageDecoder:
    """One message of a role → (stamp [ns], row) in base_link, or None when it carries no usable row.

    imu: (ax, ay, az, wx, wy, wz) = R · (accel_scale · a, gyro_scale · ω); wheels: (v_l, v_r) [m/s]
    from the joints (rate × radius × sign, averaged per side; the rate from the velocity field or the
    differentiated positions, common/io/wheel_fields.py) or an odometry twist (v ∓ ω·track/2; mirrored
    and turned into the child frame first when the map says so); labels: the base pose (x, y, yaw) =
    (sensor pose / scale) ⊞ extrinsic⁻¹, or with labels.rotation the sensor's 3D motion since its first
    pose in base_link's frame, the sensor pose mirrored first with labels.mirror (the extrinsic and the
    rotation are then in the right-handed base_link). Stamps are header stamps plus the map's time
    offsets. Radius, track and mount default to the robot description's. keep_label_poses: every
    label's 3D pose is kept in stats.label_poses (for the label-frame check of a recording).
    """

    def __init__(
        self,
        tm: TopicMap,
        robot: RobotDescription,
        wheel_type: str,
        label_type: str | None,
        keep_label_poses: bool = False,
    ) -> None:
        self.tm, self.wheel_type, self.label_type = tm, wheel_type, label_type
        rot = tm.imu.rotation if tm.imu.rotation is not None else robot.imu_mount
        self.R = rot.matrix()
        self.accel_scale, self.gyro_scale = tm.imu.accel_scale, tm.imu.gyro_scale
        self.use_header = tm.stamps == "header"
        self.radius = tm.wheels.radius or robot.wheel_radius * robot.wheel_radius_multiplier
        self.track = tm.wheels.track or robot.track_eff
        self.joint_names = [j.name for j in tm.wheels.joints]
        self.joint_side = [0 if j.side == "left" else 1 for j in tm.wheels.joints]
        self.joint_k = [j.sign * self.radius for j in tm.wheels.joints]
        self._names: list[str] | None = None
        self._idx: list[int] = []
        self.deriv = JointDerivative(len(self.joint_names), tm.fusion.wheel_gap_s)
        self.odom_deriv = OdometryDerivative(tm.fusion.wheel_gap_s)
        self.offset = {
            "imu": int(round(tm.imu.time_offset_s * 1e9)),
            "wheels": 0,
            "labels": int(round(tm.labels.time_offset_s * 1e9)) if tm.labels else 0,
        }
        self.ext = None
        self.label_scale = 1.0
        self.label_mirror = tm.labels is not None and tm.labels.mirror
        self.label_R: np.ndarray | None = None  # labels.rotation: the sensor frame in base_link
        self.label_t = np.zeros(3)
        self._label0: tuple[np.ndarray, np.ndarray] | None = None
        if tm.labels is not None:
            ex, ey, eyaw = tm.labels.extrinsic
            self.ext = se2.inverse(np.array([ex, ey, math.radians(eyaw)]))
            self.label_scale = tm.labels.scale
            if tm.labels.rotation is not None:
                self.label_R, self.label_t = tm.labels.rotation.matrix(), np.array([ex, ey, 0.0])
        self.gnss: GnssTrack | None = None
        if label_type == NAVSATFIX_TYPE and tm.labels is not None:
            if tm.labels.rotation is not None or tm.labels.mirror or tm.labels.extrinsic[2] != 0:
                raise BagError(
                    f"labels: {tm.labels.topic} is a NavSatFix (east-north-up, no orientation): "
                    "labels.rotation, labels.mirror and the extrinsic's yaw do not apply; give the antenna's x, y only"
                )
            g, ext = tm.labels.gnss, tm.labels.extrinsic
            self.gnss = GnssTrack(g.half_window_s, g.min_chord_m, g.max_heading_sigma_rad, (ext[0], ext[1]))
        # The wheels' latest forward speed [m/s] and yaw rate [rad/s]: how a GNSS antenna moves.
        self._forward, self._yaw_rate = 0.0, 0.0
        self.keep_label_poses = keep_label_poses and self.gnss is None  # a fix has no 3D orientation
        self.stats = ExtractStats()
        self.stats.wheel_type = "joint_state" if wheel_type == JOINT_STATE_TYPE else "odometry"
        self.stats.wheel_field = tm.wheels.field
        if wheel_type == ODOMETRY_TYPE:
            self.stats.odometry = self.odom_deriv
        if self.gnss is not None:
            self.stats.gnss = self.gnss.stats

    def _stamp(self, role: str, msg, recv: int) -> int:
        t, hdr = header_stamp(msg, recv, self.use_header)
        self.stats.messages[role] += 1
        self.stats.receive_stamps[role] += not hdr
        return t + self.offset[role]

    def imu(self, msg, recv: int) -> tuple[int, np.ndarray]:
        t = self._stamp("imu", msg, recv)
        a, w = msg.linear_acceleration, msg.angular_velocity
        acc = self.R @ (self.accel_scale * np.array([a.x, a.y, a.z], dtype=np.float64))
        gyro = self.R @ (self.gyro_scale * np.array([w.x, w.y, w.z], dtype=np.float64))
        return t, np.concatenate([acc, gyro])

    def wheels(self, msg, recv: int) -> tuple[int, np.ndarray] | None:
        t = self._stamp("wheels", msg, recv)
        if self.wheel_type == ODOMETRY_TYPE:
            pose, (v, om, vy) = self._odometry(msg)
            d = self.odom_deriv.add(t, list(pose), [v, om, vy])
            self.stats.fields = self.odom_deriv.comparison()
            self.stats.twist_world = self.odom_deriv.world.comparison()
            self.stats.position_out_of_order = self.odom_deriv.out_of_order
            if self.tm.wheels.field == "position":
                if d is None:
                    return None
                t, (v, om) = d
            self._forward, self._yaw_rate = v, om
            return t, np.array(wheel_speeds(v, om, self.track))
        names = msg.name
        if names != self._names:  # the layout of a driver's messages rarely changes: map it once
            self._names = list(names)
            where = {name: i for i, name in enumerate(names)}
            self._idx = [where.get(n, -1) for n in self.joint_names]
            self.stats.seen_joints.update(names)
        n = len(names)
        have_v, have_p = len(msg.velocity) == n > 0, len(msg.position) == n > 0
        self.stats.no_velocity += not have_v
        self.stats.no_position += not have_p
        vel = _pick(msg.velocity, self._idx) if have_v else None
        rate = None
        if have_p:  # positions are differentiated whichever field is used: the comparison needs them
            d = self.deriv.add(t, _pick(msg.position, self._idx), vel)
            self.stats.fields = self.deriv.comparison()
            self.stats.position_out_of_order = self.deriv.out_of_order
            if d is not None:
                t_rate, rate = d
        if self.tm.wheels.field == "position":
            if rate is None:
                return None
            t, w = t_rate, rate
        else:
            if vel is None:
                return None
            w = vel
        sums, counts = [0.0, 0.0], [0, 0]
        for x, side, k in zip(w, self.joint_side, self.joint_k):
            if x == x:  # not NaN (a joint this message lacks)
                sums[side] += x * k
                counts[side] += 1
        if not counts[0] or not counts[1]:
            self.stats.incomplete += 1
            return None
        speeds = np.array([sums[0] / counts[0], sums[1] / counts[1]])
        self._forward, self._yaw_rate = float(speeds.mean()), float(speeds[1] - speeds[0]) / self.track
        return t, speeds

    def _odometry(self, msg) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """An odometry's pose (x, y, ψ) and body-frame twist (forward, yaw rate, lateral): mirrored
        first (wheels.mirror), then the twist's linear part turned into the child frame by the
        (mirrored) yaw when it is the parent's (wheels.twist_frame). Mirroring vy and ψ together leaves
        vx·cos ψ + vy·sin ψ as it was, so the forward speed does not depend on that order."""
        tw = msg.twist.twist
        pose = planar_pose(msg, ODOMETRY_TYPE)
        vx, vy, om = float(tw.linear.x), float(tw.linear.y), float(tw.angular.z)
        if self.tm.wheels.mirror:
            pose, vy, om = mirrored_planar(*pose), -vy, -om
        if self.tm.wheels.twist_frame == "parent":
            c, s = math.cos(pose[2]), math.sin(pose[2])
            vx, vy = vx * c + vy * s, vy * c - vx * s
        return pose, (vx, om, vy)

    def label(self, msg, recv: int) -> tuple[int, np.ndarray] | None:
        t = self._stamp("labels", msg, recv)
        if self.gnss is not None:
            sigma = horizontal_sigma(msg.position_covariance, int(msg.position_covariance_type))
            fix = float(msg.latitude), float(msg.longitude), int(msg.status.status)
            got = self.gnss.add(t, *fix, sigma, self._forward, self._yaw_rate)
            if got is None:
                return None
            t, (e, n, heading) = got
            pose = np.array([e / self.label_scale, n / self.label_scale, heading])
            return t, se2.compose(pose, self.ext)  # antenna pose ⊞ (antenna → base)
        msgtype = self.label_type or ODOMETRY_TYPE
        if self.keep_label_poses or self.label_R is not None:
            pose3 = pose_3d(msg, msgtype)
            if pose3 is None:
                return None
            p, R = mirrored_3d(*pose3) if self.label_mirror else pose3
            if self.keep_label_poses and len(self.stats.label_poses) < MAX_RAW_LABELS:
                self.stats.label_poses.append((t, np.concatenate([p, R.ravel()])))
            if self.label_R is not None:
                return t, self._sensor_motion(p / self.label_scale, R)
        x, y, yaw = planar_pose(msg, msgtype)
        if self.label_mirror:
            x, y, yaw = mirrored_planar(x, y, yaw)
        pose = np.array([x / self.label_scale, y / self.label_scale, yaw])
        return t, se2.compose(pose, self.ext)  # sensor pose ⊞ (sensor → base)

    def _sensor_motion(self, p: np.ndarray, R: np.ndarray) -> np.ndarray:
        """The base pose since the first label, (x, y, yaw): T_BC · (T_0⁻¹ T_t) · T_CB, with T_BC the
        sensor frame in base_link (labels.rotation, the extrinsic's x, y)."""
        if self._label0 is None:
            self._label0 = (p, R)
        p0, R0 = self._label0
        R_rel, p_rel = R0.T @ R, R0.T @ (p - p0)
        A = self.label_R
        assert A is not None
        R_b = A @ R_rel @ A.T
        p_b = A @ p_rel + self.label_t - R_b @ self.label_t
        return np.array([p_b[0], p_b[1], math.atan2(R_b[1, 0], R_b[0, 0])])

    def decode(self, role: str, msg, recv: int) -> tuple[int, np.ndarray] | None:
        return {"imu": self.imu, "wheels": self.wheels, "labels": self.label}[role](msg, recv)


def _pick(values, idx: list[int]) -> list[float]:
    """values[i] for each index, NaN for -1 (a mapped joint the message does not have)."""
    return [float(values[i]) if i >= 0 else math.nan for i in idx]


def evidence(stats: ExtractStats, stamps_ns: np.ndarray, tm: TopicMap) -> Evidence:
    """What a decoded recording says beyond its fused stream (stamps_ns: the fused samples')."""
    motion = None
    if stats.label_poses:
        motion = label_motion(stats.label_poses, stamps_ns, tm.fusion.label_gap_s)
    twist_lag = stats.odometry.twist_lag() if stats.odometry is not None else None
    return Evidence(
        stats.wheel_type,
        stats.wheel_field,
        stats.fields,
        motion,
        stats.robot_model,
        stats.twist_world,
        twist_lag,
        "track" if stats.gnss is not None else "sensor",
    )


def streams_from_rows(rows: dict[str, tuple[list[int], list[Any]]], has_labels: bool) -> Streams:
    def arr(role: str, width: int) -> tuple[np.ndarray, np.ndarray]:
        t, v = rows[role]
        return np.array(t, dtype=np.int64), np.array(v, dtype=np.float64).reshape(-1, width)

    imu_t, imu = arr("imu", 6)
    wheel_t, wheel = arr("wheels", 2)
    lab_t, lab = arr("labels", 3)
    return Streams(imu_t, imu, wheel_t, wheel, lab_t if has_labels else None, lab if has_labels else None)

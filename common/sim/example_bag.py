"""Example bags made from the simulator: what a real Jackal recording looks like, with its quirks.

make_example_bag() writes, from the simulator's physics-rate streams: IMU at 200 Hz on a rotated
mount (upside down, turned 90°), wheels as a 4-joint JointState at 50 Hz with the right side's sign
inverted, wheel odometry at 50 Hz, VIO labels at 30 Hz from a camera 0.15 m ahead of base_link in
its own world frame, with the simulator's VIO dropouts and one extra 2 s gap, header-stamp jitter,
receive-time latency, one message delivered out of order and one duplicated. The tests compare its
import with the simulator's own 25 Hz stream.

Quirks inject the errors `odomlearn calibrate` and the consistency checks must find, each with a
known true value: another IMU mount or rate, an accelerometer that reports acceleration instead of
specific force, a gyro in deg/s, a noisier accelerometer, stamp offsets, a label scale, a label
sensor frame that is not REP-103 (a camera optical frame), a JointState velocity field in the wrong
unit (positions right), a robot that publishes only its controller's odometry, that odometry's
twist in its parent frame, wheel odometry or labels in mirrored (left-handed) frames, slower wheels,
the floor's skid-steer track factor χ (the effective track is χ × the geometric track), and the URDF
(/robot_description) and static transforms (/tf_static) a robot_state_publisher records.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from odomlearn.common.odometry import se2
from odomlearn.common.odometry.rotations import rpy_matrix
from odomlearn.common.wire.channels import DT

EPOCH_NS = 1_700_000_000 * 10**9  # example bags start here (a multiple of 40 ms)
JOINTS = ("front_left_wheel_joint", "rear_left_wheel_joint", "front_right_wheel_joint", "rear_right_wheel_joint")
JOINT_SIGNS = (1.0, 1.0, -1.0, -1.0)
EXAMPLE_IMU_RPY_DEG = (180.0, 0.0, 90.0)
EXAMPLE_LABEL_EXTRINSIC = (0.15, 0.0, 0.0)  # camera pose in base_link: x, y [m], yaw [deg]
EXAMPLE_WORLD = (3.0, -2.0, 2.6)  # the camera's world frame is not the start pose
LABEL_TOPICS = {
    "bag": ("/t265/odom/sample", "nav_msgs/msg/Odometry"),
    "db3": ("/vrpn/jackal/pose", "geometry_msgs/msg/PoseStamped"),
    "mcap": ("/vio/pose", "geometry_msgs/msg/PoseWithCovarianceStamped"),
}
IMU_TOPIC, JOINT_TOPIC, ODOM_TOPIC = "/imu/data", "/joint_states", "/jackal_velocity_controller/odom"
URDF_TOPIC, TF_STATIC_TOPIC = "/robot_description", "/tf_static"
OPTICAL_RPY_DEG = (-90.0, 0.0, -90.0)  # a camera optical frame (z forward, x right, y down) in base_link
WHEEL_XY = (0.131, 0.187795)  # Jackal URDF: wheel joint origins at x = ±0.131 m (y: the URDF's ±track/2)


@dataclass(frozen=True)
class Quirks:
    """What the example recording gets wrong or different, with the true values (defaults: the
    standard example bag)."""

    imu_rpy_deg: tuple[float, float, float] = EXAMPLE_IMU_RPY_DEG  # IMU mount in base_link
    imu_every: int = 1  # IMU every n-th physics step (200 Hz / n: 10 → 20 Hz)
    wheel_every: int = 4  # JointState every n-th physics step (4 → 50 Hz, 20 → 10 Hz)
    accel_sign: float = 1.0  # −1: the driver reports acceleration (−9.81 on up), not specific force
    imu_time_offset_s: float = 0.0  # IMU header stamps = true time + this
    label_time_offset_s: float = 0.0  # label header stamps = true time + this
    label_scale: float = 1.0  # label positions × this (a VIO map at the wrong scale)
    encoder_scale: float = 1.0  # JointState positions and velocities × this (encoders that read 5 % slow: 0.95)
    joint_velocity_scale: float = 1.0  # JointState velocities × this: a velocity field not in rad/s (positions right)
    gyro_scale: float = 1.0  # angular_velocity × this (180/π: a gyro that reports deg/s)
    accel_noise: float = 0.0  # extra white noise σ [m/s²] on every accelerometer axis (a cheap, shaking IMU)
    # The label sensor frame's orientation in base_link (rpy [deg]) when its poses are not REP-103: the
    # labels are then the sensor frame's 3D pose in the sensor frame at the start (OPTICAL_RPY_DEG: a
    # camera optical frame, z forward, x right, y down). None: planar poses in a gravity-aligned frame.
    label_rpy_deg: tuple[float, float, float] | None = None
    wheels: str = "joint_state"  # joint_state: JointState and wheel odometry; odometry: wheel odometry only
    odom_twist_in_parent: bool = False  # the wheel odometry's twist.linear in odom (the world), not base_link
    # The wheel odometry / the labels in a mirrored (left-handed) frame: y and yaw negated (and the
    # twist's y and ω), as robot_localization's 2014 test bag has them.
    odom_mirrored: bool = False
    label_mirrored: bool = False
    # The controller's odometry twist is a rolling-window mean of the true twist that lags its pose by
    # this much (its window is twice as long), as a real Husky's does by ~0.4 s.
    odom_twist_lag_s: float = 0.0
    # Labels from a GNSS receiver instead of VIO: sensor_msgs/NavSatFix at 5 Hz of the antenna (at the
    # label extrinsic) with this white east/north noise σ [m] (0.01: an RTK fix; 1: a plain GPS).
    gnss_sigma_m: float | None = None
    urdf: bool = False  # record /robot_description (the URDF, std_msgs/String) and /tf_static (the IMU joint)
    chi: float | None = None  # one floor everywhere with this skid-steer track factor (None: the room's floors)
    stamp_jitter: bool = True  # header-stamp jitter (IMU σ 0.2 ms, wheels and labels σ 1 ms)
    mishaps: bool = True  # one IMU message out of order, one duplicated JointState, one extra 2 s label gap


DEG = 180.0 / math.pi
# Named defects (`odomlearn import --make-example-bag DIR --example-defect NAME`): each is one thing a
# real recording gets wrong, with what the consistency checks must say about it (docs/bags.md).
DEFECTS: dict[str, tuple[Quirks, str]] = {
    "gyro-deg": (Quirks(gyro_scale=DEG), "the gyro reports deg/s"),
    "joint-velocity": (
        Quirks(joint_velocity_scale=0.007),
        "the JointState velocity field reads 0.007× the rate of its positions (as a TurtleBot3's does)",
    ),
    "optical-labels": (
        Quirks(label_rpy_deg=OPTICAL_RPY_DEG),
        "the labels are a camera optical frame's 3D poses (z forward, x right, y down) in its first pose's frame",
    ),
    "noisy-accel": (
        Quirks(accel_noise=2.0),
        "an accelerometer with 2 m/s² of extra noise (metric labels: no label scale may be proposed)",
    ),
    "imu-lag": (Quirks(imu_time_offset_s=0.15), "the IMU's header stamps are 150 ms late"),
    "odometry-gyro-deg": (
        Quirks(wheels="odometry", gyro_scale=DEG),
        "wheels only as the controller's nav_msgs/Odometry, and a gyro in deg/s",
    ),
    "odometry-parent-twist": (
        Quirks(wheels="odometry", odom_twist_in_parent=True),
        "wheels only as nav_msgs/Odometry whose twist is in odom (the world frame), not base_link",
    ),
    "odometry-mirrored": (
        Quirks(wheels="odometry", odom_mirrored=True),
        "wheels only as nav_msgs/Odometry in a mirrored (left-handed) frame: its y, yaw and yaw rate negated",
    ),
    "urdf": (Quirks(urdf=True), "the robot's URDF on /robot_description and its IMU joint on /tf_static"),
    "odometry-twist-lag": (
        Quirks(wheels="odometry", odom_twist_lag_s=0.4),
        "wheels only as nav_msgs/Odometry whose twist is a rolling mean 0.4 s behind its pose (a Husky's)",
    ),
    "gnss-labels": (
        Quirks(gnss_sigma_m=0.01),
        "labels from an RTK GNSS receiver (sensor_msgs/NavSatFix at 5 Hz, 1 cm): positions, no orientation",
    ),
}
GNSS_TOPIC, GNSS_TYPE = "/gps/fix", "sensor_msgs/msg/NavSatFix"
GNSS_DATUM = (43.5600, 1.4690, 150.0)  # lat [deg], lon [deg], altitude [m] of the simulated world's origin
GNSS_HZ = 5.0


def with_defects(names: list[str], q: Quirks = Quirks()) -> Quirks:
    """q with the quirks of each named defect (the fields that differ from the plain example)."""
    plain = Quirks()
    for name in names:
        d = DEFECTS[name][0]
        q = replace(q, **{f: getattr(d, f) for f in d.__dataclass_fields__ if getattr(d, f) != getattr(plain, f)})
    return q


@dataclass
class ExampleBag:
    path: Path
    trace: object  # the SimTrace (25 Hz u, label, label_valid, truth) it was made from
    epoch_ns: int  # sim time 0 in bag time
    topic_map: dict  # the true mapping, as plain topic-map data
    label_gap: tuple[float, float]  # the injected label gap [s, sim time]
    params: object = None  # the simulator's JackalParams
    quirks: Quirks = Quirks()


class _Msgs:
    """Message constructors of one typestore (ROS 1 Noetic or ROS 2 Humble)."""

    def __init__(self, ts, ros1: bool) -> None:
        self.T, self.ros1 = ts.types, ros1
        self.cov, self.cov9 = np.zeros(36), np.zeros(9)

    def header(self, stamp_ns: int, frame: str, seq: int = 0):
        T = self.T
        stamp = T["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
        if self.ros1:
            return T["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id=frame)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def navsatfix(self, stamp_ns: int, seq: int, lat: float, lon: float, alt: float, sigma: float):
        T = self.T
        status = T["sensor_msgs/msg/NavSatStatus"](status=0, service=1)  # STATUS_FIX, SERVICE_GPS
        cov = np.diag([sigma**2, sigma**2, (2 * sigma) ** 2]).ravel()
        return T["sensor_msgs/msg/NavSatFix"](
            header=self.header(stamp_ns, "gps", seq),
            status=status,
            latitude=lat,
            longitude=lon,
            altitude=alt,
            position_covariance=cov,
            position_covariance_type=2,  # COVARIANCE_TYPE_DIAGONAL_KNOWN
        )

    def vec(self, v):
        return self.T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def pose(self, x, y, z, yaw, quat=None):
        T = self.T
        qx, qy, qz, qw = quat if quat is not None else (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
        q = T["geometry_msgs/msg/Quaternion"](x=float(qx), y=float(qy), z=float(qz), w=float(qw))
        return T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=float(z)), orientation=q
        )

    def transform(self, stamp_ns: int, parent: str, child: str, xyz, quat):
        T = self.T
        tf = T["geometry_msgs/msg/Transform"](
            translation=self.vec(xyz),
            rotation=T["geometry_msgs/msg/Quaternion"](x=quat[0], y=quat[1], z=quat[2], w=quat[3]),
        )
        return T["geometry_msgs/msg/TransformStamped"](
            header=self.header(stamp_ns, parent), child_frame_id=child, transform=tf
        )

    def imu(self, stamp_ns: int, seq: int, gyro, acc):
        no_orientation = np.zeros(9)
        no_orientation[0] = -1.0  # REP-145: this IMU gives no orientation estimate
        T = self.T
        return T["sensor_msgs/msg/Imu"](
            header=self.header(stamp_ns, "imu_link", seq),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=no_orientation,
            angular_velocity=self.vec(gyro),
            angular_velocity_covariance=self.cov9,
            linear_acceleration=self.vec(acc),
            linear_acceleration_covariance=self.cov9,
        )

    def joint_state(self, stamp_ns: int, seq: int, pos, vel):
        return self.T["sensor_msgs/msg/JointState"](
            header=self.header(stamp_ns, "base_link", seq),
            name=list(JOINTS),
            position=pos,
            velocity=vel,
            effort=np.zeros(0),
        )

    def odometry(self, stamp_ns: int, seq: int, frame: str, child: str, pose, twist=(0.0, 0.0), vy: float = 0.0):
        T = self.T
        tw = T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=self.vec((twist[0], vy, 0)), angular=self.vec((0, 0, twist[1]))),
            covariance=self.cov,
        )
        return T["nav_msgs/msg/Odometry"](
            header=self.header(stamp_ns, frame, seq),
            child_frame_id=child,
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=self.cov),
            twist=tw,
        )

    def label(self, label_type: str, stamp_ns: int, seq: int, x: float, y: float, yaw: float, z=0.3, quat=None):
        T = self.T
        p = self.pose(x, y, z, yaw, quat)
        if label_type == "nav_msgs/msg/Odometry":
            return self.odometry(stamp_ns, seq, "t265_odom_frame", "t265_pose_frame", p)
        h = self.header(stamp_ns, "t265_odom_frame", seq)
        if label_type == "geometry_msgs/msg/PoseStamped":
            return T["geometry_msgs/msg/PoseStamped"](header=h, pose=p)
        return T["geometry_msgs/msg/PoseWithCovarianceStamped"](
            header=h, pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=p, covariance=self.cov)
        )


def _interp_pose(t_src: np.ndarray, pose: np.ndarray, t: np.ndarray) -> np.ndarray:
    yaw = np.unwrap(pose[:, 2])
    return np.stack(
        [np.interp(t, t_src, pose[:, 0]), np.interp(t, t_src, pose[:, 1]), se2.wrap(np.interp(t, t_src, yaw))], axis=1
    )


def _to_ns(t_s) -> np.ndarray:
    return EPOCH_NS + np.round(np.asarray(t_s) * 1e9).astype(np.int64)


def _jitter(rng, n: int, sigma: float, q: Quirks) -> np.ndarray:
    if not q.stamp_jitter:
        rng.normal(0, sigma, n)  # keep the generator's sequence independent of the switch
        return np.zeros(n, dtype=np.int64)
    return np.round(rng.normal(0, sigma, n) * 1e9).astype(np.int64)


def _imu_messages(m: _Msgs, raw, rng, q: Quirks, seed: int) -> list:
    """IMU on its mount (v_imu = Rᵀ v_base), one message of every q.imu_every physics steps."""
    R = rpy_matrix(*(math.radians(v) for v in q.imu_rpy_deg))
    acc = raw.imu_acc
    if q.accel_noise:  # its own generator: the other streams stay those of the plain example bag
        acc = acc + np.random.default_rng(seed + 2000).normal(0.0, q.accel_noise, acc.shape)
    acc_i, gyro_i = q.accel_sign * acc @ R, q.gyro_scale * raw.imu_gyro @ R  # row-vector form of Rᵀ v
    k_all = np.arange(q.imu_every - 1, len(raw), q.imu_every)
    t_true = _to_ns(raw.t[k_all] + q.imu_time_offset_s)
    stamp = t_true + _jitter(rng, len(k_all), 0.2e-3, q)
    recv = stamp + rng.integers(1_000_000, 3_000_000, len(k_all))
    out = [
        (int(recv[j]), IMU_TOPIC, m.imu(int(stamp[j]), j, gyro_i[k], acc_i[k])) for j, k in enumerate(k_all.tolist())
    ]
    if q.mishaps:  # one IMU message delivered late: swap the receive times of two neighbours
        j = len(out) // 3
        (r1, tp1, m1), (r2, tp2, m2) = out[j], out[j + 1]
        out[j], out[j + 1] = (r2, tp1, m1), (r1, tp2, m2)
    return out


def _wheel_messages(m: _Msgs, raw, rng, params, q: Quirks) -> list:
    """JointState (right side inverted) and the stock controller's wheel odometry, on the wheel grid."""
    wk = np.arange(q.wheel_every - 1, len(raw), q.wheel_every)
    stamp = _to_ns(raw.t[wk]) + _jitter(rng, len(wk), 1e-3, q)
    recv = stamp + rng.integers(2_000_000, 6_000_000, len(wk))
    r_nom, track = params.wheel_radius_nominal, params.track_nominal
    dt = q.wheel_every * (raw.t[1] - raw.t[0])
    signs = np.array(JOINT_SIGNS)
    odom_pose = np.zeros(3)
    out = []
    twist = np.stack([raw.wheel_speed[wk].mean(axis=1), (raw.wheel_speed[wk, 1] - raw.wheel_speed[wk, 0]) / track], 1)
    if q.odom_twist_lag_s:  # a rolling mean over 2·lag: its output lags the twist by lag
        n = max(1, int(round(2 * q.odom_twist_lag_s / dt)) + 1)
        c = np.cumsum(np.vstack([np.zeros((1, 2)), twist]), axis=0)
        idx = np.arange(1, len(twist) + 1)
        twist = (c[idx] - c[np.maximum(idx - n, 0)]) / np.minimum(idx, n)[:, None]
    for j, k in enumerate(wk.tolist()):
        vl, vr = raw.wheel_speed[k]
        al, ar = raw.wheel_angle[k]
        vel = np.array([vl, vl, vr, vr]) / r_nom * signs * q.encoder_scale * q.joint_velocity_scale
        pos = np.array([al, al, ar, ar]) * signs * q.encoder_scale
        if q.wheels == "joint_state":
            js = m.joint_state(int(stamp[j]), j, pos, vel)
            out.append((int(recv[j]), JOINT_TOPIC, js))
            if q.mishaps and j == len(wk) // 2:
                out.append((int(recv[j]) + 1, JOINT_TOPIC, js))  # a duplicate (driver re-sent it)
        v, om = 0.5 * (vl + vr), (vr - vl) / track
        odom_pose = se2.compose(odom_pose, np.array([v * dt, 0.0, om * dt]))
        pose = m.pose(odom_pose[0], odom_pose[1], 0, odom_pose[2])
        v, om = twist[j]  # what the controller reports (the pose above integrates the true twist)
        vx, vy = v, 0.0
        if q.odom_twist_in_parent:  # the twist's linear part in odom, not base_link (REP-105 says child)
            vx, vy = v * math.cos(odom_pose[2]), v * math.sin(odom_pose[2])
        w = om
        if q.odom_mirrored:  # y → −y: the pose's y and yaw, the twist's y and yaw rate change sign
            pose, vy, w = m.pose(odom_pose[0], -odom_pose[1], 0, -odom_pose[2]), -vy, -om
        odom = m.odometry(int(stamp[j]), j, "odom", "base_link", pose, (vx, w), vy)
        out.append((int(recv[j]) + 100_000, ODOM_TOPIC, odom))
    return out


def _label_messages(m: _Msgs, raw, trace, rng, q: Quirks, label_type: str, label_topic: str, gap0: float) -> list:
    """Labels at 30 Hz: the true pose plus the simulator's VIO error, seen by a camera ahead of
    base_link, in the camera's own world frame; dropouts of the simulator plus one 2 s gap."""
    t_lab = np.arange(0.0, raw.t[-1], 1.0 / 30.0)
    truth = _interp_pose(raw.t, raw.pose, t_lab)
    err = trace.label - trace.truth
    err[:, 2] = np.unwrap(se2.wrap(err[:, 2]))  # continuous, so that interpolation does not cross a ±π wrap
    base = truth + np.stack([np.interp(t_lab, trace.t, err[:, i]) for i in range(3)], axis=1)
    base[:, 2] = se2.wrap(base[:, 2])
    ext = np.array([EXAMPLE_LABEL_EXTRINSIC[0], EXAMPLE_LABEL_EXTRINSIC[1], math.radians(EXAMPLE_LABEL_EXTRINSIC[2])])
    idx = np.minimum(np.ceil(t_lab / DT - 1e-9).astype(int), len(trace.t) - 1)
    keep = trace.label_valid[idx]
    if q.mishaps:
        keep &= ~((t_lab >= gap0) & (t_lab < gap0 + 2.0))
    stamp = _to_ns(t_lab + q.label_time_offset_s) + _jitter(rng, len(t_lab), 1e-3, q)
    recv = stamp + rng.integers(20_000_000, 40_000_000, len(t_lab))
    if q.label_rpy_deg is not None:
        p, quat = _sensor_frame_poses(base, ext, q.label_rpy_deg)
        p *= q.label_scale
        if q.label_mirrored:  # S p and S R S (S = diag(1, −1, 1)): the quaternion's x and z negated
            p[:, 1] *= -1
            quat[:, [0, 2]] *= -1
        return [
            (
                int(recv[j]),
                label_topic,
                m.label(label_type, int(stamp[j]), int(j), p[j, 0], p[j, 1], 0.0, p[j, 2], quat[j]),
            )
            for j in np.flatnonzero(keep)
        ]
    if q.gnss_sigma_m is not None:
        return _gnss_messages(m, se2.compose(truth, ext), stamp, recv, keep, rng, q.gnss_sigma_m)
    world = se2.compose(np.array(EXAMPLE_WORLD), se2.compose(base, ext))
    world[:, :2] *= q.label_scale
    if q.label_mirrored:
        world[:, 1:] *= -1  # y and yaw
    return [
        (int(recv[j]), label_topic, m.label(label_type, int(stamp[j]), int(j), *world[j])) for j in np.flatnonzero(keep)
    ]


def _sensor_frame_poses(base: np.ndarray, ext: np.ndarray, rpy_deg) -> tuple[np.ndarray, np.ndarray]:
    """The label sensor's 3D pose (position (P, 3), quaternion (P, 4) x y z w) in its own frame at the
    start, for a sensor at the planar extrinsic ext, 0.3 m up, whose frame is rotated by rpy_deg in
    base_link: T_0⁻¹ · T_t with T_t = base_t · (extrinsic, R_BC), what a VIO that starts its map at
    its first camera pose reports."""
    R_bc = rpy_matrix(*(math.radians(v) for v in rpy_deg))
    t_bc = np.array([ext[0], ext[1], 0.3])
    R_bc = rpy_matrix(0.0, 0.0, float(ext[2])) @ R_bc

    def world(b) -> tuple[np.ndarray, np.ndarray]:
        Rz = rpy_matrix(0.0, 0.0, float(b[2]))
        return Rz @ R_bc, np.array([b[0], b[1], 0.0]) + Rz @ t_bc

    R0, p0 = world(base[0])
    pos, quat = np.zeros((len(base), 3)), np.zeros((len(base), 4))
    for i, b in enumerate(base):
        R, p = world(b)
        pos[i] = R0.T @ (p - p0)
        quat[i] = _quaternion(R0.T @ R)
    return pos, quat


def _quaternion(R: np.ndarray) -> np.ndarray:
    """(x, y, z, w) of a rotation matrix (Shepperd's method: the largest of w, x, y, z first)."""
    tr = float(np.trace(R))
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        return np.array([(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s])
    i = int(np.argmax(np.diag(R)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * math.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
    q = np.zeros(4)
    q[i], q[j], q[k], q[3] = 0.25 * s, (R[j, i] + R[i, j]) / s, (R[k, i] + R[i, k]) / s, (R[k, j] - R[j, k]) / s
    return q


def urdf_text(params, q: Quirks = Quirks()) -> str:
    """The URDF a Jackal's robot_state_publisher would publish for this robot: base_link, the four
    wheel joints (continuous, at ±WHEEL_XY[0] m, ±track/2, the axis of the right ones along −y as
    their JointState counts backwards) with cylinder wheels of the nominal radius, and the IMU joint
    with its mount."""
    r, half = params.wheel_radius_nominal, 0.5 * params.track_geometric
    rpy = " ".join(f"{math.radians(v):.9g}" for v in q.imu_rpy_deg)
    wheel = (
        '  <link name="{n}_link"><visual><origin xyz="0 0 0" rpy="1.5708 0 0"/><geometry>'
        '<cylinder radius="{r}" length="0.04"/></geometry></visual><collision><origin xyz="0 0 0" rpy="1.5708 0 0"/>'
        '<geometry><cylinder radius="{r}" length="0.04"/></geometry></collision></link>\n'
        '  <joint name="{n}_joint" type="continuous"><parent link="chassis_link"/><child link="{n}_link"/>'
        '<origin xyz="{x} {y} 0.0345" rpy="0 0 0"/><axis xyz="0 {a} 0"/></joint>\n'
    )
    sign = dict(zip(JOINTS, JOINT_SIGNS))  # the axis of a joint that counts backwards points along −y
    wheels = "".join(
        wheel.format(
            n=f"{fr}_{side}_wheel",
            r=r,
            x=WHEEL_XY[0] * (1 if fr == "front" else -1),
            y=half * sy,
            a=int(sign[f"{fr}_{side}_wheel_joint"]),
        )
        for fr in ("front", "rear")
        for side, sy in (("left", 1), ("right", -1))
    )
    return (
        '<?xml version="1.0"?>\n<robot name="jackal">\n  <link name="base_link"/>\n'
        '  <link name="chassis_link"><visual><geometry><box size="0.42 0.31 0.184"/></geometry></visual></link>\n'
        '  <joint name="chassis_joint" type="fixed"><parent link="base_link"/><child link="chassis_link"/>'
        '<origin xyz="0 0 0" rpy="0 0 0"/></joint>\n'
        + wheels
        + '  <link name="imu_link"/>\n  <joint name="imu_joint" type="fixed"><parent link="base_link"/>'
        f'<child link="imu_link"/><origin xyz="0.0 0.0 0.05" rpy="{rpy}"/></joint>\n</robot>\n'
    )


def _urdf_messages(m: _Msgs, params, q: Quirks, t0_ns: int) -> list:
    """/robot_description (latched, once) and /tf_static with the fixed joints, at the start."""
    R = rpy_matrix(*(math.radians(v) for v in q.imu_rpy_deg))
    tfs = [
        m.transform(t0_ns, "base_link", "chassis_link", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
        m.transform(t0_ns, "base_link", "imu_link", (0.0, 0.0, 0.05), tuple(float(v) for v in _quaternion(R))),
    ]
    return [
        (t0_ns, URDF_TOPIC, m.T["std_msgs/msg/String"](data=urdf_text(params, q))),
        (t0_ns, TF_STATIC_TOPIC, m.T["tf2_msgs/msg/TFMessage"](transforms=tfs)),
    ]


def _gnss_messages(m: _Msgs, antenna, stamp, recv, keep, rng, sigma: float) -> list:
    """NavSatFix of the antenna's true position plus white noise, every 1/GNSS_HZ s of the label times
    (30 Hz): east = the simulated world's x, north = its y, about GNSS_DATUM."""
    from odomlearn.common.io.gnss import tangent_plane

    lat0, lon0, alt0 = GNSS_DATUM
    m_lat, m_lon = tangent_plane(lat0)
    every = int(round(30.0 / GNSS_HZ))
    out = []
    for j in np.flatnonzero(keep):
        if j % every:
            continue
        e, n = antenna[j, :2] + rng.normal(0.0, sigma, 2)
        lat, lon = lat0 + math.degrees(n / m_lat), lon0 + math.degrees(e / m_lon)
        out.append((int(recv[j]), GNSS_TOPIC, m.navsatfix(int(stamp[j]), int(j // every), lat, lon, alt0, sigma)))
    return out


def true_topic_map(fmt: str, params, q: Quirks = Quirks()) -> dict:
    """The mapping a correct topic map gives for an example bag (plain topic-map data)."""
    label_topic = LABEL_TOPICS[fmt][0]
    imu: dict = {"topic": IMU_TOPIC, "rotation": {"rpy_deg": list(q.imu_rpy_deg)}}
    if q.accel_sign < 0:
        imu["accel_scale"] = -1.0
    if q.gyro_scale != 1.0:
        imu["gyro_scale"] = 1.0 / q.gyro_scale
    if q.imu_time_offset_s:
        imu["time_offset_s"] = -q.imu_time_offset_s
    labels: dict = {"topic": label_topic, "extrinsic": list(EXAMPLE_LABEL_EXTRINSIC)}
    if q.label_rpy_deg is not None:
        labels["rotation"] = {"rpy_deg": list(q.label_rpy_deg)}
    if q.label_scale != 1.0:
        labels["scale"] = q.label_scale
    if q.label_time_offset_s:
        labels["time_offset_s"] = -q.label_time_offset_s
    if q.label_mirrored:
        labels["mirror"] = True
    label_gap = 0.2
    if q.gnss_sigma_m is not None:
        labels = {"topic": GNSS_TOPIC, "extrinsic": list(EXAMPLE_LABEL_EXTRINSIC)}
        label_gap = round(3 / GNSS_HZ, 2)
    wheel_gap = max(0.2, round(3 * q.wheel_every / 200.0, 2))
    imu_gap = max(0.1, round(3 * q.imu_every / 200.0, 2))
    wheels: dict = {
        "topic": JOINT_TOPIC,
        "type": "joint_state",
        "field": "velocity" if q.joint_velocity_scale == 1.0 else "position",
        "radius": params.wheel_radius_nominal,
        "joints": [
            {"name": n, "side": "left" if "left" in n else "right", "sign": int(s)} for n, s in zip(JOINTS, JOINT_SIGNS)
        ],
    }
    if q.wheels == "odometry":
        wheels = {"topic": ODOM_TOPIC, "type": "odometry", "track": round(params.track_nominal, 6)}
        if q.odom_twist_in_parent or q.odom_twist_lag_s:
            wheels["field"] = "position"
        if q.odom_mirrored:
            wheels["mirror"] = True
    return {
        "imu": imu,
        "wheels": wheels,
        "labels": labels,
        "fusion": {"label_gap_s": label_gap, "wheel_gap_s": wheel_gap, "imu_gap_s": imu_gap},
        "stamps": "header",
    }


def example_params(q: Quirks = Quirks()):
    """The simulator's parameters for these quirks (one uniform floor when q.chi is set)."""
    from odomlearn.common.sim.simulator import TILES, JackalParams

    params = JackalParams()
    if q.chi is not None:
        params = replace(params, floor_default=replace(TILES, chi=q.chi), floor_patches=())
    return params


def make_example_bag(
    path: str | Path,
    fmt: str = "mcap",
    duration_s: float = 60.0,
    seed: int = 0,
    profile: str = "teleop",
    label_gap_at: float | None = None,
    quirks: Quirks = Quirks(),
) -> ExampleBag:
    """Writes a simulated Jackal recording in a real bag format ("mcap", "db3" or ROS 1 "bag")."""
    from rosbags.typesys import Stores, get_typestore

    from odomlearn.common.sim.simulator import simulate

    if fmt not in LABEL_TOPICS:
        raise ValueError(f"format must be one of {', '.join(LABEL_TOPICS)}")
    path = Path(path)
    params = example_params(quirks)
    trace = simulate(profile, duration_s, seed=seed, params=params, raw=True)
    assert trace.raw is not None  # simulate(raw=True) keeps the physics-rate streams
    rng = np.random.default_rng(seed + 1000)
    ts = get_typestore(Stores.ROS1_NOETIC if fmt == "bag" else Stores.ROS2_HUMBLE)
    m = _Msgs(ts, fmt == "bag")
    label_topic, label_type = (GNSS_TOPIC, GNSS_TYPE) if quirks.gnss_sigma_m is not None else LABEL_TOPICS[fmt]
    gap0 = 0.4 * duration_s if label_gap_at is None else label_gap_at
    out = _imu_messages(m, trace.raw, rng, quirks, seed)
    out += _wheel_messages(m, trace.raw, rng, params, quirks)
    out += _label_messages(m, trace.raw, trace, rng, quirks, label_type, label_topic, gap0)
    out.sort(key=lambda r: r[0])  # a recorder writes in receive order
    types = {IMU_TOPIC: "sensor_msgs/msg/Imu", ODOM_TOPIC: "nav_msgs/msg/Odometry", label_topic: label_type}
    if quirks.wheels == "joint_state":
        types[JOINT_TOPIC] = "sensor_msgs/msg/JointState"
    if quirks.urdf:
        out = _urdf_messages(m, params, quirks, out[0][0] - 1) + out
        types.update({URDF_TOPIC: "std_msgs/msg/String", TF_STATIC_TOPIC: "tf2_msgs/msg/TFMessage"})
    _write(path, fmt, ts, types, out)
    return ExampleBag(
        path=path,
        trace=trace,
        epoch_ns=EPOCH_NS,
        topic_map=true_topic_map(fmt, params, quirks),
        label_gap=(gap0, gap0 + 2.0),
        params=params,
        quirks=quirks,
    )


def _write(path: Path, fmt: str, ts, types: dict[str, str], out) -> None:
    if fmt == "bag":
        from rosbags.rosbag1 import Writer as Writer1

        with Writer1(path) as w:
            conns = {t: w.add_connection(t, typ, typestore=ts) for t, typ in types.items()}
            for recv, topic, msg in out:
                w.write(conns[topic], recv, ts.serialize_ros1(msg, types[topic]))
        return
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
    with Writer2(path, version=9, storage_plugin=plugin) as w:
        conns = {t: w.add_connection(t, typ, typestore=ts) for t, typ in types.items()}
        for recv, topic, msg in out:
            w.write(conns[topic], recv, ts.serialize_cdr(msg, types[topic]))

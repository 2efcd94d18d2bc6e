"""Example bags made from the simulator: what a real Jackal recording looks like, with its quirks.

make_example_bag() writes, from the simulator's physics-rate streams: IMU at 200 Hz on a rotated
mount (upside down, turned 90°), wheels as a 4-joint JointState at 50 Hz with the right side's sign
inverted, wheel odometry at 50 Hz, VIO labels at 30 Hz from a camera 0.15 m ahead of base_link in
its own world frame, with the simulator's VIO dropouts and one extra 2 s gap, header-stamp jitter,
receive-time latency, one message delivered out of order and one duplicated. The tests compare its
import with the simulator's own 25 Hz stream.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from odomlearn.common.odometry import se2
from odomlearn.common.odometry.rotations import rpy_matrix
from odomlearn.common.wire.channels import DT

EPOCH_NS = 1_700_000_000 * 10**9  # example bags start here (a multiple of 40 ms)
JOINTS = ("front_left_wheel_joint", "rear_left_wheel_joint", "front_right_wheel_joint", "rear_right_wheel_joint")
EXAMPLE_IMU_RPY_DEG = (180.0, 0.0, 90.0)
EXAMPLE_LABEL_EXTRINSIC = (0.15, 0.0, 0.0)  # camera pose in base_link: x, y [m], yaw [deg]
EXAMPLE_WORLD = (3.0, -2.0, 2.6)  # the camera's world frame is not the start pose
LABEL_TOPICS = {
    "bag": ("/t265/odom/sample", "nav_msgs/msg/Odometry"),
    "db3": ("/vrpn/jackal/pose", "geometry_msgs/msg/PoseStamped"),
    "mcap": ("/vio/pose", "geometry_msgs/msg/PoseWithCovarianceStamped"),
}


@dataclass
class ExampleBag:
    path: Path
    trace: object  # the SimTrace (25 Hz u, label, label_valid, truth) it was made from
    epoch_ns: int  # sim time 0 in bag time
    topic_map: dict  # the true mapping, as plain topic-map data
    label_gap: tuple[float, float]  # the injected label gap [s, sim time]


def _interp_pose(t_src: np.ndarray, pose: np.ndarray, t: np.ndarray) -> np.ndarray:
    yaw = np.unwrap(pose[:, 2])
    return np.stack(
        [np.interp(t, t_src, pose[:, 0]), np.interp(t, t_src, pose[:, 1]), se2.wrap(np.interp(t, t_src, yaw))], axis=1
    )


def make_example_bag(
    path: str | Path,
    fmt: str = "mcap",
    duration_s: float = 60.0,
    seed: int = 0,
    profile: str = "teleop",
    label_gap_at: float | None = None,
) -> ExampleBag:
    """Writes a simulated Jackal recording in a real bag format ("mcap", "db3" or ROS 1 "bag")."""
    from rosbags.typesys import Stores, get_typestore

    from odomlearn.common.sim.simulator import JackalParams, simulate

    if fmt not in LABEL_TOPICS:
        raise ValueError(f"format must be one of {', '.join(LABEL_TOPICS)}")
    path = Path(path)
    params = JackalParams()
    trace = simulate(profile, duration_s, seed=seed, params=params, raw=True)
    raw = trace.raw
    assert raw is not None  # simulate(raw=True) keeps the physics-rate streams
    rng = np.random.default_rng(seed + 1000)
    ts = get_typestore(Stores.ROS1_NOETIC if fmt == "bag" else Stores.ROS2_HUMBLE)
    T = ts.types
    ros1 = fmt == "bag"

    def header(stamp_ns: int, frame: str, seq: int = 0):
        stamp = T["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
        if ros1:
            return T["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id=frame)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def vec(v):
        return T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def quat(yaw: float):
        return T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))

    def pose(x, y, z, yaw):
        return T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=float(z)), orientation=quat(float(yaw))
        )

    cov = np.zeros(36)
    cov9 = np.zeros(9)
    out: list[tuple[int, str, object]] = []  # (receive ns, topic, message)

    def to_ns(t_s: np.ndarray) -> np.ndarray:
        return EPOCH_NS + np.round(np.asarray(t_s) * 1e9).astype(np.int64)

    # IMU, 200 Hz, mounted upside down and turned 90°: v_imu = Rᵀ v_base.
    R = rpy_matrix(*(math.radians(v) for v in EXAMPLE_IMU_RPY_DEG))
    acc_i, gyro_i = raw.imu_acc @ R, raw.imu_gyro @ R  # row-vector form of Rᵀ v
    t_true = to_ns(raw.t)
    imu_stamp = t_true + np.round(rng.normal(0, 0.2e-3, len(t_true)) * 1e9).astype(np.int64)
    imu_recv = imu_stamp + rng.integers(1_000_000, 3_000_000, len(t_true))
    no_orientation = np.zeros(9)
    no_orientation[0] = -1.0  # REP-145: this IMU gives no orientation estimate
    for k in range(len(raw)):
        out.append(
            (
                int(imu_recv[k]),
                "/imu/data",
                T["sensor_msgs/msg/Imu"](
                    header=header(int(imu_stamp[k]), "imu_link", k),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                    orientation_covariance=no_orientation,
                    angular_velocity=vec(gyro_i[k]),
                    angular_velocity_covariance=cov9,
                    linear_acceleration=vec(acc_i[k]),
                    linear_acceleration_covariance=cov9,
                ),
            )
        )
    # One IMU message delivered late: swap the receive times of two neighbours.
    k = len(raw) // 3
    (r1, tp1, m1), (r2, tp2, m2) = out[k], out[k + 1]
    out[k], out[k + 1] = (r2, tp1, m1), (r1, tp2, m2)

    # Wheels: JointState at 50 Hz (every 4th physics step, on the 20 ms grid), right side inverted.
    wk = np.arange(3, len(raw), 4)
    w_stamp = t_true[wk] + np.round(rng.normal(0, 1e-3, len(wk)) * 1e9).astype(np.int64)
    w_recv = w_stamp + rng.integers(2_000_000, 6_000_000, len(wk))
    r_nom, track = params.wheel_radius_nominal, params.track_nominal
    signs = (1.0, 1.0, -1.0, -1.0)
    odom_pose = np.zeros(3)
    for j, k in enumerate(wk.tolist()):
        vl, vr = raw.wheel_speed[k]
        al, ar = raw.wheel_angle[k]
        vel = np.array([vl, vl, vr, vr]) / r_nom * signs
        pos = np.array([al, al, ar, ar]) * signs
        js = T["sensor_msgs/msg/JointState"](
            header=header(int(w_stamp[j]), "base_link", j),
            name=list(JOINTS),
            position=pos,
            velocity=vel,
            effort=np.zeros(0),
        )
        out.append((int(w_recv[j]), "/joint_states", js))
        if j == len(wk) // 2:
            out.append((int(w_recv[j]) + 1, "/joint_states", js))  # a duplicate (driver re-sent it)
        # The stock controller's wheel odometry from the same encoders.
        v, om = 0.5 * (vl + vr), (vr - vl) / track
        odom_pose = se2.compose(odom_pose, np.array([v * 0.02, 0.0, om * 0.02]))
        twist = T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=vec((v, 0, 0)), angular=vec((0, 0, om))), covariance=cov
        )
        out.append(
            (
                int(w_recv[j]) + 100_000,
                "/jackal_velocity_controller/odom",
                T["nav_msgs/msg/Odometry"](
                    header=header(int(w_stamp[j]), "odom", j),
                    child_frame_id="base_link",
                    pose=T["geometry_msgs/msg/PoseWithCovariance"](
                        pose=pose(odom_pose[0], odom_pose[1], 0, odom_pose[2]), covariance=cov
                    ),
                    twist=twist,
                ),
            )
        )

    # Labels at 30 Hz: the true pose plus the simulator's VIO error, seen by a camera ahead of
    # base_link, in the camera's own world frame; dropouts of the simulator plus one 2 s gap.
    t_lab = np.arange(0.0, raw.t[-1], 1.0 / 30.0)
    truth = _interp_pose(raw.t, raw.pose, t_lab)
    err = trace.label - trace.truth
    err[:, 2] = se2.wrap(err[:, 2])
    err_l = np.stack([np.interp(t_lab, trace.t, err[:, i]) for i in range(3)], axis=1)
    base = truth + err_l
    cam = se2.compose(
        base,
        np.array([EXAMPLE_LABEL_EXTRINSIC[0], EXAMPLE_LABEL_EXTRINSIC[1], math.radians(EXAMPLE_LABEL_EXTRINSIC[2])]),
    )
    world = se2.compose(np.array(EXAMPLE_WORLD), cam)
    idx = np.minimum(np.ceil(t_lab / DT - 1e-9).astype(int), len(trace.t) - 1)
    gap0 = 0.4 * duration_s if label_gap_at is None else label_gap_at
    keep = trace.label_valid[idx] & ~((t_lab >= gap0) & (t_lab < gap0 + 2.0))
    l_stamp = to_ns(t_lab) + np.round(rng.normal(0, 1e-3, len(t_lab)) * 1e9).astype(np.int64)
    l_recv = l_stamp + rng.integers(20_000_000, 40_000_000, len(t_lab))
    label_topic, label_type = LABEL_TOPICS[fmt]
    for j in np.flatnonzero(keep).tolist():
        x, y, yaw = world[j]
        h = header(int(l_stamp[j]), "t265_odom_frame", int(j))
        p = pose(x, y, 0.3, yaw)
        if label_type == "nav_msgs/msg/Odometry":
            msg = T["nav_msgs/msg/Odometry"](
                header=h,
                child_frame_id="t265_pose_frame",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=p, covariance=cov),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](linear=vec((0, 0, 0)), angular=vec((0, 0, 0))), covariance=cov
                ),
            )
        elif label_type == "geometry_msgs/msg/PoseStamped":
            msg = T["geometry_msgs/msg/PoseStamped"](header=h, pose=p)
        else:
            msg = T["geometry_msgs/msg/PoseWithCovarianceStamped"](
                header=h, pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=p, covariance=cov)
            )
        out.append((int(l_recv[j]), label_topic, msg))

    out.sort(key=lambda r: r[0])  # a recorder writes in receive order
    types = {
        "/imu/data": "sensor_msgs/msg/Imu",
        "/joint_states": "sensor_msgs/msg/JointState",
        "/jackal_velocity_controller/odom": "nav_msgs/msg/Odometry",
        label_topic: label_type,
    }
    _write(path, fmt, ts, types, out)
    tmap = {
        "imu": {"topic": "/imu/data", "rotation": {"rpy_deg": list(EXAMPLE_IMU_RPY_DEG)}},
        "wheels": {
            "topic": "/joint_states",
            "type": "joint_state",
            "radius": r_nom,
            "joints": [
                {"name": n, "side": "left" if "left" in n else "right", "sign": int(s)} for n, s in zip(JOINTS, signs)
            ],
        },
        "labels": {"topic": label_topic, "extrinsic": list(EXAMPLE_LABEL_EXTRINSIC)},
        "fusion": {"label_gap_s": 0.2, "wheel_gap_s": 0.2},
        "stamps": "header",
    }
    return ExampleBag(path=path, trace=trace, epoch_ns=EPOCH_NS, topic_map=tmap, label_gap=(gap0, gap0 + 2.0))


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

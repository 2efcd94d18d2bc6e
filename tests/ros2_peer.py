"""A ROS 2 node as rmw_zenoh's design describes it, in plain zenoh-python: the test's stand-in for a
robot running rmw_zenoh_cpp (no ROS can be installed here).

Written from rmw_zenoh's docs/design.md (summarised in docs/ros2.md), deliberately NOT from
odomlearn.common.ros2: every key, token and QoS string is spelled out here by string formatting
against the documented layout, and the attachment is built with zenoh.ext's serializer (int64,
int64, a 16-byte buffer: 33 bytes), not with struct. CDR and type hashes come from rosbags, as
they would from a ROS installation's typesupport.

It publishes what a robot's drivers publish (sensor_msgs/Imu, sensor_msgs/JointState and a VIO's
nav_msgs/Odometry) from the simulator's physics-rate streams, with node and publisher tokens and an
attachment on every sample; and it subscribes to odomlearn's outputs with a wildcard type hash, as
`ros2 topic echo` on another distro would, checking each sample's attachment.

As a Humble node (``DesignPeer(session, distro="humble")``) it does what rmw_zenoh's humble branch
does: Humble has no type hashes, so the hash chunk of every data key and token is the literal
``TypeHashNotSupported`` (the branch's rmw_publisher_data.cpp / rmw_subscription_data.cpp), and its
subscribers declare exactly that key, so they never hear a publisher of another distribution.
Everything else (token layout, QoS field, attachment) is the same on both branches.
"""

from __future__ import annotations

import hashlib
import math
import threading
import time
from dataclasses import dataclass

import numpy as np
import zenoh
import zenoh.ext

DEFAULT_QOS = "::,10:,:,:,,"  # the doc's example: reliable, volatile, keep-last 10
NO_HASH = "TypeHashNotSupported"  # Humble's type-hash chunk


def jazzy():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def humble():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def dds_name(rostype: str) -> str:
    pkg, kind, name = rostype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


@dataclass
class Received:
    key: str
    seq: int
    stamp_ns: int
    gid: bytes
    msg: object


@dataclass
class DesignPeer:
    session: zenoh.Session
    domain: int = 0
    node: str = "robot_driver"
    distro: str = "jazzy"  # or "humble"
    ts: object = None  # the distribution's types (rosbags), by default

    def __post_init__(self) -> None:
        if self.ts is None:
            self.ts = humble() if self.distro == "humble" else jazzy()
        self.zid = str(self.session.zid())
        self.tokens = [
            self.session.liveliness().declare_token(f"@ros2_lv/{self.domain}/{self.zid}/0/0/NN/%/%/{self.node}")
        ]
        self.pubs: dict[str, tuple] = {}
        self.received: list[Received] = []
        self.bad_attachments = 0
        self.lock = threading.Lock()
        self.subs: list = []

    def type_hash(self, rostype: str) -> str:
        return NO_HASH if self.distro == "humble" else self.ts.hash_rihs01(rostype)

    def key(self, topic: str, rostype: str) -> str:
        return f"{self.domain}/{topic.strip('/')}/{dds_name(rostype)}/{self.type_hash(rostype)}"

    # -- publishing as a ROS 2 node ------------------------------------------------------------
    def advertise(self, topic: str, rostype: str) -> str:
        """Declares the publisher token and the Zenoh publisher; returns the data key."""
        h = self.type_hash(rostype)
        key = self.key(topic, rostype)
        eid = len(self.pubs) + 1
        token = (
            f"@ros2_lv/{self.domain}/{self.zid}/0/{eid}/MP/%/%/{self.node}/"
            f"{topic.replace('/', '%')}/{dds_name(rostype)}/{h}/{DEFAULT_QOS}"
        )
        self.tokens.append(self.session.liveliness().declare_token(token))
        gid = hashlib.md5(token.encode()).digest()  # any stable 16 bytes per publisher
        pub = self.session.declare_publisher(key)
        self.pubs[topic] = (pub, rostype, gid, [0])
        return key

    def publish(self, topic: str, msg) -> None:
        pub, rostype, gid, seq = self.pubs[topic]
        seq[0] += 1
        att = zenoh.ext.z_serialize((zenoh.ext.Int64(seq[0]), zenoh.ext.Int64(time.time_ns()), gid))
        pub.put(bytes(self.ts.serialize_cdr(msg, rostype)), attachment=att)

    # -- subscribing like ros2 topic echo ------------------------------------------------------
    def echo(self, pattern: str, rostype: str, exact: bool = False) -> None:
        """Subscribes to <domain>/<pattern>/<dds type>/* (any type hash), or, exact, to the key with this
        node's own hash chunk, as an rmw_zenoh subscription does."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                a = sample.attachment
                seq, stamp, gid = zenoh.ext.z_deserialize(tuple[zenoh.ext.Int64, zenoh.ext.Int64, bytes], a)
                if len(a.to_bytes()) != 33 or len(gid) != 16:
                    raise ValueError("attachment")
                msg = self.ts.deserialize_cdr(sample.payload.to_bytes(), rostype)
            except Exception:
                with self.lock:
                    self.bad_attachments += 1
                return
            with self.lock:
                self.received.append(Received(str(sample.key_expr), int(seq), int(stamp), bytes(gid), msg))

        key = self.key(pattern, rostype) if exact else f"{self.domain}/{pattern}/{dds_name(rostype)}/*"
        self.subs.append(self.session.declare_subscriber(key, on_sample))

    def got(self) -> list[Received]:
        with self.lock:
            return list(self.received)

    def graph(self) -> list[str]:
        return [str(r.ok.key_expr) for r in self.session.liveliness().get(f"@ros2_lv/{self.domain}/**") if r.ok]

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        for t in self.tokens:
            t.undeclare()
        for pub, *_ in self.pubs.values():
            pub.undeclare()


# ----------------------------------------------------------------------------------------------
# A robot's drivers: IMU, JointState, VIO odometry from the simulator
# ----------------------------------------------------------------------------------------------

IMU_RPY_DEG = (180.0, 0.0, 90.0)  # mounted upside down, turned 90° (as the example bag)
JOINTS = ("left_wheel_joint", "right_wheel_joint")
EPOCH_NS = 1_750_000_000 * 10**9


def _rpy(roll, pitch, yaw) -> np.ndarray:
    """Rz(yaw) Ry(pitch) Rx(roll) composed from the three elementary rotations (an independent
    spelling of odomlearn's rotations.rpy_matrix: this peer is the test's oracle)."""

    def about(axis: int, a: float) -> np.ndarray:
        i, j = [k for k in range(3) if k != axis]
        m = np.eye(3)
        m[i, i] = m[j, j] = math.cos(a)
        m[i, j], m[j, i] = -math.sin(a), math.sin(a)
        return m.T if axis == 1 else m  # Ry's sines sit the other way round

    return about(2, yaw) @ about(1, pitch) @ about(0, roll)


def robot_messages(
    ts, duration_s: float, seed: int = 2, imu_every: int = 2, wheel_every: int = 4, label_hz: float = 30.0
):
    """(t [s], topic, message) of a simulated drive, in time order, and the simulator trace."""
    from odomlearn.common.sim.simulator import simulate

    tr = simulate("teleop", duration_s, seed=seed, raw=True)
    raw = tr.raw
    T = ts.types
    R = _rpy(*(math.radians(v) for v in IMU_RPY_DEG))
    acc, gyro = raw.imu_acc @ R, raw.imu_gyro @ R  # v_imu = Rᵀ v_base

    def header(t: float, frame: str):
        ns = EPOCH_NS + int(round(t * 1e9))
        return T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame
        )

    def vec(v):
        return T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    out = []
    for k in range(imu_every - 1, len(raw), imu_every):
        m = T["sensor_msgs/msg/Imu"](
            header=header(raw.t[k], "imu_link"),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=np.array([-1.0] + [0.0] * 8),
            angular_velocity=vec(gyro[k]),
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=vec(acc[k]),
            linear_acceleration_covariance=np.zeros(9),
        )
        out.append((raw.t[k], "/imu/data", m))
    r = 0.098
    for k in range(wheel_every - 1, len(raw), wheel_every):
        vl, vr = raw.wheel_speed[k]
        m = T["sensor_msgs/msg/JointState"](
            header=header(raw.t[k], "base_link"),
            name=list(JOINTS),
            position=np.array(raw.wheel_angle[k], dtype=float),
            velocity=np.array([vl / r, vr / r]),
            effort=np.zeros(0),
        )
        out.append((raw.t[k], "/joint_states", m))
    cov = np.zeros(36)
    for t in np.arange(0.0, raw.t[-1], 1.0 / label_hz):
        i = min(int(math.ceil(t / 0.04 - 1e-9)), len(tr.t) - 1)
        if not tr.label_valid[i]:
            continue
        x = float(np.interp(t, raw.t, raw.pose[:, 0]))
        y = float(np.interp(t, raw.t, raw.pose[:, 1]))
        yaw = float(np.interp(t, raw.t, np.unwrap(raw.pose[:, 2])))
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)),
        )
        m = T["nav_msgs/msg/Odometry"](
            header=header(t, "vio_odom"),
            child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](linear=vec((0, 0, 0)), angular=vec((0, 0, 0))), covariance=cov
            ),
        )
        out.append((t, "/vio/odom", m))
    out.sort(key=lambda e: e[0])
    return out, tr


TOPIC_TYPES = {
    "/imu/data": "sensor_msgs/msg/Imu",
    "/joint_states": "sensor_msgs/msg/JointState",
    "/vio/odom": "nav_msgs/msg/Odometry",
}


def play(publish, messages, speed: float, stop: threading.Event) -> int:
    """Publishes (t, topic, msg) at speed × their time; returns how many went out."""
    t0 = time.monotonic()
    n = 0
    for t, topic, msg in messages:
        if stop.is_set():
            break
        delay = t0 + t / speed - time.monotonic()
        if delay > 0:
            stop.wait(delay)
        publish(topic, msg)
        n += 1
    return n

"""ROS 2 messages without ROS: nav_msgs/msg/Odometry from our Odometry, as CDR (rosbags), with its
ros2msg definition text and the QoS metadata a ros2 recording carries.

The .msg definition is the type's text followed by each dependency as ``====…\\nMSG: pkg/Type\\n<text>``
(rosbags' generate_msgdef produces exactly this layout, without comments), which is what
`ros2 bag record -s mcap` stores as a ``ros2msg`` schema.
"""

from __future__ import annotations

import struct

import numpy as np

from odomlearn.common.odometry.rotations import yaw_quaternion
from odomlearn.common.wire.channels import DT
from odomlearn.common.wire.keys import ODOM_NAMES
from odomlearn.common.wire.messages import Odometry

ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
# Recording topics of the odometry sources: /odomlearn/odom/corrected, …/wheel, …/ekf.
TOPICS = {src: f"/odomlearn/odom/{name}" for src, name in ODOM_NAMES.items()}
# The QoS a default rclcpp publisher offers (reliable, volatile, keep-last), as ros2 bag record
# (Humble) serialises it into each channel's metadata.
QOS_PROFILE = """- history: 3
  depth: 0
  reliability: 1
  durability: 2
  deadline:
    sec: 9223372036
    nsec: 854775807
  lifespan:
    sec: 9223372036
    nsec: 854775807
  liveliness: 1
  liveliness_lease_duration:
    sec: 9223372036
    nsec: 854775807
  avoid_ros_namespace_conventions: false"""
# (x, y, θ) of the planar 3×3 covariance → (x, y, yaw) rows/columns of ROS's 6×6 (x y z roll pitch yaw).
_COV_INDEX = (0, 1, 5)

TF_TYPE = "tf2_msgs/msg/TFMessage"
_stores: dict[str, object] = {}


def _get(name: str):
    if name not in _stores:
        from rosbags.typesys import Stores, get_typestore

        _stores[name] = get_typestore(getattr(Stores, name))
    return _stores[name]


def typestore():
    """ROS 2 Humble types from rosbags (loaded once, on first use). The messages odomlearn reads and
    writes have the same definitions (and CDR) in Humble, Jazzy and later."""
    return _get("ROS2_HUMBLE")


def jazzy_typestore():
    """ROS 2 Jazzy types: what the RIHS01 type hashes of rmw_zenoh keys are computed from."""
    return _get("ROS2_JAZZY")


def msgdef(typename: str = ODOMETRY_TYPE) -> str:
    """The concatenated .msg definition text of a type and its dependencies."""
    return typestore().generate_msgdef(typename, ros_version=2)[0]


def pose_covariance(cov3: list[float] | None) -> np.ndarray:
    """The 6×6 row-major pose covariance; the planar (x, y, θ) block placed at x, y, yaw; zero elsewhere
    (z, roll and pitch are not estimated)."""
    out = np.zeros(36)
    if cov3 is not None:
        for i, a in enumerate(_COV_INDEX):
            for j, b in enumerate(_COV_INDEX):
                out[a * 6 + b] = cov3[i * 3 + j]
    return out


def odometry_msg(o: Odometry, dt: float = DT):
    """A rosbags nav_msgs/msg/Odometry: pose in frame_id (odom), twist in child_frame_id (base_link)
    from this step's increment over the 40 ms sample period."""
    T = typestore().types
    qx, qy, qz, qw = yaw_quaternion(o.pose.theta)
    return T[ODOMETRY_TYPE](
        header=T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=o.stamp // 1_000_000_000, nanosec=o.stamp % 1_000_000_000),
            frame_id=o.frame_id,
        ),
        child_frame_id=o.child_frame_id,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=o.pose.x, y=o.pose.y, z=0.0),
                orientation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
            ),
            covariance=pose_covariance(o.covariance),
        ),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](
                linear=T["geometry_msgs/msg/Vector3"](x=o.delta.x / dt, y=o.delta.y / dt, z=0.0),
                angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=o.delta.theta / dt),
            ),
            covariance=np.zeros(36),
        ),
    )


_CDR_LE = b"\x00\x01\x00\x00"  # encapsulation: CDR, little-endian
_STAMP = struct.Struct("<iI")
_ODOM_DOUBLES = struct.Struct("<85d")  # position 3, orientation 4, pose covariance 36, twist 6, its covariance 36


def _cdr_string(body: bytearray, text: str) -> None:
    """A CDR string: aligned to 4 from the body's start, uint32 length with the NUL, bytes, NUL."""
    b = text.encode() + b"\x00"
    body += b"\x00" * (-len(body) % 4)
    body += struct.pack("<I", len(b)) + b


def serialize_odometry(o: Odometry, dt: float = DT) -> bytes:
    """The CDR of odometry_msg(o), written directly: byte for byte what rosbags' serialize_cdr makes
    of it (tests/test_ros2_msgs.py), at a fraction of the cost (inference publishes four a sample)."""
    body = bytearray(_STAMP.pack(o.stamp // 1_000_000_000, o.stamp % 1_000_000_000))
    _cdr_string(body, o.frame_id)
    _cdr_string(body, o.child_frame_id)
    body += b"\x00" * (-len(body) % 8)  # the doubles align to 8
    qx, qy, qz, qw = yaw_quaternion(o.pose.theta)
    cov = pose_covariance(o.covariance)
    d = o.delta
    body += _ODOM_DOUBLES.pack(
        o.pose.x, o.pose.y, 0.0, qx, qy, qz, qw, *cov, d.x / dt, d.y / dt, 0.0, 0.0, 0.0, d.theta / dt, *([0.0] * 36)
    )
    return _CDR_LE + bytes(body)


def serialize_odometry_rosbags(o: Odometry) -> bytes:
    """The reference: rosbags' generic CDR serializer on odometry_msg(o)."""
    return bytes(typestore().serialize_cdr(odometry_msg(o), ODOMETRY_TYPE))


def tf_message(o: Odometry, parent: str | None = None, child: str | None = None):
    """A tf2_msgs/msg/TFMessage holding the transform parent (odom) → child (base_link) of a pose."""
    T = typestore().types
    qx, qy, qz, qw = yaw_quaternion(o.pose.theta)
    tf = T["geometry_msgs/msg/TransformStamped"](
        header=T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=o.stamp // 1_000_000_000, nanosec=o.stamp % 1_000_000_000),
            frame_id=parent or o.frame_id,
        ),
        child_frame_id=child or o.child_frame_id,
        transform=T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=o.pose.x, y=o.pose.y, z=0.0),
            rotation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        ),
    )
    return T[TF_TYPE](transforms=[tf])


def serialize_tf(o: Odometry) -> bytes:
    return bytes(typestore().serialize_cdr(tf_message(o), TF_TYPE))


def deserialize_odometry(data: bytes):
    return typestore().deserialize_cdr(data, ODOMETRY_TYPE)

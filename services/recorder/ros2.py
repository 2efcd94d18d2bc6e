"""ROS 2 on disk: nav_msgs/msg/Odometry as CDR with its ros2msg definition, and the MCAP writer of
`odomlearn record` (fused samples and the three odometry streams in ONE file).

What `ros2 bag record -s mcap` writes, and what Foxglove and `ros2 bag info` expect: profile
``ros2``; per ROS type one schema with encoding ``ros2msg`` whose data is the type's .msg text
followed by each dependency as ``====…\\nMSG: pkg/Type\\n<text>`` (rosbags' generate_msgdef
produces exactly this layout, without comments); channels with message encoding ``cdr`` and the
``offered_qos_profiles`` metadata the ros2 profile requires.

The fused samples use the format of common/fused_io (topic /odomlearn/fused, JSON messages, schema
odomlearn.FusedSample as JSON Schema), so read_fused() reads a recording like an imported file.
rosbags 0.11.9 cannot open an MCAP holding any JSON-Schema schema (its reader maps only ROS schema
encodings and raises KeyError 'jsonschema'), and reads ROS 2 MCAP only inside a rosbag2 folder
with metadata.yaml: a folder recording (see RecordingWriter) therefore writes the same JSON
messages without a schema record (``fused="schemaless"``), which rosbags, Foxglove and
read_fused() all accept.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

import numpy as np
import yaml
from mcap.writer import CompressionType, Writer

from common.channels import DT
from common.fused_io import METADATA_NAME, add_fused, register_fused_channel
from common.messages import FusedSample, Odometry
from common.tum import yaw_quaternion

ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
TOPICS = {"model": "/odomlearn/odom/corrected", "wheel": "/odomlearn/odom/wheel", "ekf": "/odomlearn/odom/ekf"}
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

_store = None


def typestore():
    """ROS 2 Humble types from rosbags (loaded once, on first use)."""
    global _store
    if _store is None:
        from rosbags.typesys import Stores, get_typestore

        _store = get_typestore(Stores.ROS2_HUMBLE)
    return _store


def msgdef(typename: str = ODOMETRY_TYPE) -> str:
    """The concatenated .msg definition text of a type and its dependencies."""
    return typestore().generate_msgdef(typename, ros_version=2)[0]


def quaternion_yaw(x: float, y: float, z: float, w: float) -> float:
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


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
            frame_id=o.frame_id),
        child_frame_id=o.child_frame_id,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=o.pose.x, y=o.pose.y, z=0.0),
                orientation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw)),
            covariance=pose_covariance(o.covariance)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](
                linear=T["geometry_msgs/msg/Vector3"](x=o.delta.x / dt, y=o.delta.y / dt, z=0.0),
                angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=o.delta.theta / dt)),
            covariance=np.zeros(36)))


def serialize_odometry(o: Odometry) -> bytes:
    return bytes(typestore().serialize_cdr(odometry_msg(o), ODOMETRY_TYPE))


def deserialize_odometry(data: bytes):
    return typestore().deserialize_cdr(data, ODOMETRY_TYPE)


FusedSchema = Literal["jsonschema", "schemaless", "off"]


class RecordingWriter:
    """One MCAP file: the fused stream in the fused_io format plus nav_msgs/Odometry per source.

    ``output`` ending in ``.mcap`` is that file. Any other ``output`` is a rosbag2 folder, like
    ``ros2 bag record -o NAME``: NAME/NAME_0.mcap plus NAME/metadata.yaml (written on close) listing
    the CDR topics, which `ros2 bag info/play` and rosbags' AnyReader need. The fused channel
    defaults to its JSON Schema in a single file and to schemaless in a folder (rosbags cannot read
    a folder holding a JSON-Schema schema; see the module docstring).

    Chunks of chunk_size bytes (uncompressed) are zstd-compressed; flush() after every batch hands
    each finished chunk to the OS, so a crash loses at most the chunk being filled.
    """

    def __init__(self, output: str, chunk_size: int = 256 * 1024, fused: FusedSchema | None = None,
                 metadata: dict[str, str] | None = None) -> None:
        out = Path(output)
        self.bag_dir: Path | None = None
        if out.suffix == ".mcap":
            self.path = str(out)
        else:
            out.mkdir(parents=True, exist_ok=True)
            if (out / "metadata.yaml").exists() or any(out.glob("*.mcap")):
                raise FileExistsError(f"{out} already holds a recording")
            self.bag_dir = out
            self.path = str(out / f"{out.name}_0.mcap")
        if fused is None:
            fused = "jsonschema" if self.bag_dir is None else "schemaless"
        self.fused_mode = fused
        self._f = open(self.path, "wb")
        self._w = Writer(self._f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        # Profile ros2: what ros2 bag record writes, and what rosbags requires to open the file.
        self._w.start(profile="ros2", library="odomlearn record")
        self._fused_ch = None
        if fused != "off":  # schemaless: JSON messages without a schema record (see module docstring)
            self._fused_ch = register_fused_channel(self._w, with_schema=fused == "jsonschema")
        odom_schema = self._w.register_schema(ODOMETRY_TYPE, "ros2msg", msgdef(ODOMETRY_TYPE).encode())
        self._odom_ch = {src: self._w.register_channel(topic, "cdr", odom_schema,
                                                       metadata={"offered_qos_profiles": QOS_PROFILE})
                         for src, topic in TOPICS.items()}
        if metadata:
            self._w.add_metadata(METADATA_NAME, {k: str(v) for k, v in metadata.items()})
        self.counts = {"fused": 0, **{src: 0 for src in TOPICS}}
        self._t_min, self._t_max = None, None
        self._closed = False

    def _times(self, t: int) -> None:
        self._t_min = t if self._t_min is None else min(self._t_min, t)
        self._t_max = t if self._t_max is None else max(self._t_max, t)

    def write_fused(self, s: FusedSample) -> None:
        if self._fused_ch is None:
            return
        add_fused(self._w, self._fused_ch, s)
        self.counts["fused"] += 1
        self._times(s.stamp)

    def write_odometry(self, o: Odometry) -> None:
        self._w.add_message(self._odom_ch[o.source], log_time=o.stamp, publish_time=o.stamp,
                            sequence=o.seq % 2**32, data=serialize_odometry(o))
        self.counts[o.source] += 1
        self._times(o.stamp)

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._w.finish()
        self._f.close()
        if self.bag_dir is not None:
            self._write_metadata()

    def _write_metadata(self) -> None:
        """metadata.yaml, rosbag2 version 5 (Humble's; newer ros2 bag and rosbags read it too).
        Only the CDR topics: ros2 bag cannot convert the JSON fused channel, rosbags refuses it."""
        name = Path(self.path).name
        start = self._t_min or 0
        duration = (self._t_max - self._t_min) if self._t_min is not None else 0
        n = sum(self.counts[src] for src in TOPICS)
        info = {
            "version": 5, "storage_identifier": "mcap", "relative_file_paths": [name],
            "duration": {"nanoseconds": duration}, "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": n,
            "topics_with_message_count": [
                {"topic_metadata": {"name": topic, "type": ODOMETRY_TYPE, "serialization_format": "cdr",
                                    "offered_qos_profiles": QOS_PROFILE}, "message_count": self.counts[src]}
                for src, topic in TOPICS.items()],
            "compression_format": "", "compression_mode": "",
            "files": [{"path": name, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": duration}, "message_count": n}],
        }
        tmp = self.bag_dir / "metadata.yaml.tmp"
        tmp.write_text(yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False))
        tmp.replace(self.bag_dir / "metadata.yaml")

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

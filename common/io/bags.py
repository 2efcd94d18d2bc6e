"""ROS bags in: reading every bag format, the topic map, and a proposed map when there is none.

Formats (all through the ``rosbags`` package, nothing of ROS installed):
- a ROS 2 bag folder with metadata.yaml (sqlite3 .db3 or .mcap storage): rosbags AnyReader;
- ROS 1 .bag files (one, or a folder of split bags): rosbags AnyReader;
- a single ROS 2 .mcap or .db3 file without metadata.yaml (``ros2 bag record`` crashed, or a file
  was copied on its own): read with the mcap package / sqlite3, deserialised with rosbags'
  typestore from the definitions stored in the file (ROS 2 Humble types when there are none).

The topic map (YAML or TOML, see deploy/topic_map.example.yaml and docs/bags.md) says which topic
is the IMU, the wheels and the labels, how the IMU is mounted, and which joint is which wheel.
Every problem with a bag or a map raises BagError with a one-line message that names it.
"""

from __future__ import annotations

import contextlib
import logging
import math
import re
import sqlite3
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from odomlearn.common.io.fusion import Fused, FusionConfig, FusionError, Streams, fuse, log_summary
from odomlearn.common.odometry import se2
from odomlearn.common.odometry.kinematics import wheel_speeds
from odomlearn.common.odometry.robot import RobotDescription
from odomlearn.common.odometry.rotations import Rotation, matrix_rpy, quaternion_yaw

log = logging.getLogger(__name__)

IMU_TYPE = "sensor_msgs/msg/Imu"
JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped")
LABEL_TYPES = (ODOMETRY_TYPE, *POSE_TYPES)
WHEEL_TYPES = (JOINT_STATE_TYPE, ODOMETRY_TYPE)

MAGIC_ROS1 = b"#ROSBAG V2.0"
MAGIC_MCAP = b"\x89MCAP0\r\n"
MAGIC_SQLITE = b"SQLite format 3\x00"


class BagError(Exception):
    """A bag or topic-map problem, as one line for the user (no traceback)."""


# ----------------------------------------------------------------------------------------------
# The topic map
# ----------------------------------------------------------------------------------------------


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ImuMap(_Model):
    topic: str
    rotation: Rotation = Rotation()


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


class FusionMap(_Model):
    label_gap_s: float = Field(0.2, gt=0, le=60)
    wheel_gap_s: float = Field(0.2, gt=0, le=60)


class TopicMap(_Model):
    imu: ImuMap
    wheels: WheelMap
    labels: LabelMap | None = None
    fusion: FusionMap = FusionMap()
    stamps: Literal["header", "receive"] = "header"  # header stamps unless a driver leaves them empty

    def fusion_config(self) -> FusionConfig:
        return FusionConfig(label_gap_s=self.fusion.label_gap_s, wheel_gap_s=self.fusion.wheel_gap_s)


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
# Bags
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TopicInfo:
    msgtype: str
    count: int


class Bag:
    """One recording in any supported format: topics with types and counts; deserialised messages."""

    kind = "bag"

    def __init__(self, path: Path) -> None:
        self.path = path
        self.topics: dict[str, TopicInfo] = {}

    def _iter(self, topics: list[str]) -> Iterator[tuple[str, int, Any]]:
        raise NotImplementedError

    def messages(self, topics: list[str]) -> Iterator[tuple[str, int, Any]]:
        """(topic, receive time [ns], message object) in storage order; errors become BagError."""
        try:
            yield from self._iter(topics)
        except BagError:
            raise
        except Exception as exc:  # corrupt chunks raise anything from struct.error to zstd errors
            raise BagError(f"{self.path}: corrupt or unreadable data ({self.kind}): {_one_line(exc)}") from None

    def close(self) -> None:
        pass

    def __enter__(self) -> Bag:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def describe(self) -> str:
        n = sum(t.count for t in self.topics.values())
        return f"{self.path} ({self.kind}, {len(self.topics)} topics, {n} messages)"


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text[:300]


class _AnyReaderBag(Bag):
    def __init__(self, path: Path, files: list[Path], kind: str) -> None:
        super().__init__(path)
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.kind = kind
        # ROS 2 bags from Foxy/Galactic store no message definitions: fall back to Humble's.
        self._reader = AnyReader(files, default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        self._reader.open()
        self.topics = {
            name: TopicInfo(info.msgtype or "?", info.msgcount) for name, info in self._reader.topics.items()
        }

    def _iter(self, topics):
        conns = [c for c in self._reader.connections if c.topic in topics]
        for conn, t, raw in self._reader.messages(connections=conns):
            yield conn.topic, t, self._reader.deserialize(raw, conn.msgtype)

    def close(self) -> None:
        with contextlib.suppress(Exception):  # already closed after a failed open
            self._reader.close()


def _typestore_from_defs(defs: list[tuple[str, str, str]]):
    """A typestore from (type name, encoding, definition text) triples; Humble types if none."""
    from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

    typs: dict = {}
    for name, encoding, text in defs:
        if not text:
            continue
        if encoding in ("ros2msg", "msg"):
            typs.update(get_types_from_msg(text, name))
        elif encoding in ("ros2idl", "idl", "omgidl"):
            sep = "=" * 80 + "\n"
            parts = text.split(sep)[1:] if text.startswith(sep + "IDL: ") else [text]
            for part in parts:
                typs.update(get_types_from_idl(part.split("\n", 1)[1] if part.startswith("IDL: ") else part))
    store = get_typestore(Stores.ROS2_HUMBLE if not typs else Stores.EMPTY)
    if typs:
        store.register(typs)
    return store


class _McapFileBag(Bag):
    kind = "ROS 2 MCAP file"

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        from mcap.reader import make_reader

        self._f = open(path, "rb")  # noqa: SIM115 (closed in close())
        self._reader = make_reader(self._f)
        summary = self._reader.get_summary()
        if summary is None:
            raise BagError(
                f"{path}: MCAP file has no summary (unfinished recording?); "
                "run `mcap recover` or `ros2 bag reindex` on it first"
            )
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        defs, self._types = [], {}
        for cid, ch in summary.channels.items():
            schema = summary.schemas.get(ch.schema_id)
            msgtype = schema.name if schema else "?"
            if ch.message_encoding == "cdr" and schema is not None:
                defs.append((schema.name, schema.encoding, schema.data.decode(errors="replace")))
            elif ch.message_encoding != "cdr":
                msgtype = f"{msgtype} ({ch.message_encoding})"  # not a ROS message: listed, never used
            self._types[ch.topic] = msgtype
            prev = self.topics.get(ch.topic)
            self.topics[ch.topic] = TopicInfo(msgtype, counts.get(cid, 0) + (prev.count if prev else 0))
        self._store = _typestore_from_defs(defs)

    def _iter(self, topics):
        for _schema, ch, msg in self._reader.iter_messages(topics=list(topics), log_time_order=False):
            yield ch.topic, msg.log_time, self._store.deserialize_cdr(msg.data, self._types[ch.topic])

    def close(self) -> None:
        self._f.close()


class _Db3FileBag(Bag):
    kind = "ROS 2 sqlite3 file"

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self._db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        cur = self._db.cursor()
        tables = {r[0] for r in cur.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if not {"topics", "messages"} <= tables:
            raise BagError(f"{path}: an SQLite file but not a ROS 2 bag (no topics/messages tables)")
        counts = dict(cur.execute("SELECT topic_id, COUNT(*) FROM messages GROUP BY topic_id"))
        self._ids: dict[str, tuple[int, str]] = {}
        for tid, name, typ, fmt in cur.execute("SELECT id, name, type, serialization_format FROM topics"):
            self._ids[name] = (tid, typ)
            self.topics[name] = TopicInfo(typ if fmt == "cdr" else f"{typ} ({fmt})", counts.get(tid, 0))
        defs = []
        if "message_definitions" in tables:
            defs = list(cur.execute("SELECT topic_type, encoding, encoded_message_definition FROM message_definitions"))
        self._store = _typestore_from_defs(defs)

    def _iter(self, topics):
        ids = {self._ids[t][0]: (t, self._ids[t][1]) for t in topics if t in self._ids}
        if not ids:
            return
        marks = ",".join("?" * len(ids))
        q = f"SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({marks}) ORDER BY timestamp"
        for tid, t, data in self._db.execute(q, list(ids)):
            topic, typ = ids[tid]
            yield topic, t, self._store.deserialize_cdr(data, typ)

    def close(self) -> None:
        self._db.close()


def _magic(path: Path) -> bytes:
    with open(path, "rb") as f:
        return f.read(16)


def open_bag(path: str | Path) -> Bag:
    """Any supported recording; raises BagError naming what is wrong."""
    p = Path(path)
    if not p.exists():
        raise BagError(f"{p}: no such file or directory")
    try:
        return _open(p)
    except BagError:
        raise
    except Exception as exc:
        raise BagError(f"{p}: cannot read the bag (corrupt or truncated?): {_one_line(exc)}") from None


def _open(p: Path) -> Bag:
    if p.is_dir():
        if (p / "metadata.yaml").exists():
            return _AnyReaderBag(p, [p], "ROS 2 bag")
        bags = sorted(p.glob("*.bag"))
        if bags:
            return _AnyReaderBag(p, bags, "ROS 1 bag" + ("s" if len(bags) > 1 else ""))
        files = sorted([*p.glob("*.mcap"), *p.glob("*.db3")])
        if len(files) == 1:
            log.warning("%s has no metadata.yaml: reading %s on its own", p, files[0].name)
            return _open_file(files[0])
        if files:
            raise BagError(
                f"{p}: {len(files)} storage files but no metadata.yaml; "
                "run `ros2 bag reindex` on the folder or pass one file"
            )
        raise BagError(f"{p}: not a bag folder (no metadata.yaml, .mcap, .db3 or .bag inside)")
    return _open_file(p)


def _open_file(p: Path) -> Bag:
    head = _magic(p)
    if not head:
        raise BagError(f"{p}: the file is empty")
    if head.startswith(MAGIC_ROS1):
        if p.suffix != ".bag":
            raise BagError(f"{p}: a ROS 1 bag must be named *.bag (rosbags tells formats apart by suffix)")
        return _AnyReaderBag(p, [p], "ROS 1 bag")
    if head.startswith(MAGIC_MCAP):
        if (p.parent / "metadata.yaml").exists():
            return _AnyReaderBag(p.parent, [p.parent], "ROS 2 bag")
        return _McapFileBag(p)
    if head.startswith(MAGIC_SQLITE):
        if (p.parent / "metadata.yaml").exists():
            return _AnyReaderBag(p.parent, [p.parent], "ROS 2 bag")
        return _Db3FileBag(p)
    raise BagError(f"{p}: unknown or corrupt file (not a ROS 1 .bag, MCAP or SQLite bag: it starts with {head[:8]!r})")


# ----------------------------------------------------------------------------------------------
# Streams out of a bag
# ----------------------------------------------------------------------------------------------


@dataclass
class ExtractStats:
    messages: dict[str, int] = field(default_factory=dict)
    receive_stamps: dict[str, int] = field(default_factory=dict)  # messages without a header stamp
    incomplete: int = 0  # JointState messages missing every joint of one side

    def lines(self) -> list[str]:
        out = [f"read {', '.join(f'{n} {k}' for k, n in self.messages.items())} messages"]
        for k, n in self.receive_stamps.items():
            if n:
                out.append(f"{k}: {n} messages without a header stamp used their receive time")
        if self.incomplete:
            out.append(f"wheels: {self.incomplete} JointState messages lacked one side's joints (dropped)")
        return out


def _stamp(msg, receive_ns: int, use_header: bool) -> tuple[int, bool]:
    if use_header:
        h = getattr(msg, "header", None)
        if h is not None:
            ns = int(h.stamp.sec) * 1_000_000_000 + int(h.stamp.nanosec)
            if ns > 0:
                return ns, True
    return int(receive_ns), False


def _planar(msg, msgtype: str) -> tuple[float, float, float]:
    pose = msg.pose.pose if msgtype in (ODOMETRY_TYPE, POSE_TYPES[1]) else msg.pose
    q = pose.orientation
    return float(pose.position.x), float(pose.position.y), quaternion_yaw(q.x, q.y, q.z, q.w)


def check_topics(bag: Bag, tm: TopicMap) -> None:
    want = [("imu", tm.imu.topic, (IMU_TYPE,)), ("wheels", tm.wheels.topic, WHEEL_TYPES)]
    if tm.labels is not None:
        want.append(("labels", tm.labels.topic, LABEL_TYPES))
    for role, topic, types in want:
        if topic not in bag.topics:
            have = ", ".join(f"{t} [{i.msgtype}]" for t, i in sorted(bag.topics.items())) or "nothing"
            raise BagError(f"{role} topic {topic} is not in {bag.path}; it has: {have}")
        typ = bag.topics[topic].msgtype
        if typ not in types:
            raise BagError(f"{role} topic {topic} is {typ}, expected {' or '.join(types)}")
        if bag.topics[topic].count == 0:
            raise BagError(f"{role} topic {topic} has no messages")
    if tm.wheels.type == "joint_state" and bag.topics[tm.wheels.topic].msgtype != JOINT_STATE_TYPE:
        raise BagError(f"wheels.type is joint_state but {tm.wheels.topic} is {bag.topics[tm.wheels.topic].msgtype}")
    if tm.wheels.type == "odometry" and bag.topics[tm.wheels.topic].msgtype != ODOMETRY_TYPE:
        raise BagError(f"wheels.type is odometry but {tm.wheels.topic} is {bag.topics[tm.wheels.topic].msgtype}")
    if bag.topics[tm.wheels.topic].msgtype == JOINT_STATE_TYPE and not tm.wheels.joints:
        raise BagError(f"wheels: {tm.wheels.topic} is a JointState: list the wheel joints (name, side, sign)")


def read_streams(bag: Bag, tm: TopicMap, robot: RobotDescription) -> tuple[Streams, ExtractStats]:
    """The IMU (rotated into base_link), wheel speeds and label poses of a bag, with header stamps.
    Wheel radius and controller track come from the topic map, else from the robot description."""
    check_topics(bag, tm)
    R = tm.imu.rotation.matrix()
    use_header = tm.stamps == "header"
    wheel_type = bag.topics[tm.wheels.topic].msgtype
    label_type = bag.topics[tm.labels.topic].msgtype if tm.labels else ""
    radius = tm.wheels.radius or robot.wheel_radius * robot.wheel_radius_multiplier
    track = tm.wheels.track or robot.track_eff
    joints = {j.name: (0 if j.side == "left" else 1, j.sign * radius) for j in tm.wheels.joints}
    ext = None
    if tm.labels is not None:
        ex, ey, eyaw = tm.labels.extrinsic
        ext = se2.inverse(np.array([ex, ey, math.radians(eyaw)]))

    imu_t, imu, wheel_t, wheel, lab_t, lab = [], [], [], [], [], []
    stats = ExtractStats(
        messages={"imu": 0, "wheels": 0, "labels": 0}, receive_stamps={"imu": 0, "wheels": 0, "labels": 0}
    )
    seen_joints: set[str] = set()
    no_velocity = 0
    topics = [tm.imu.topic, tm.wheels.topic] + ([tm.labels.topic] if tm.labels else [])
    for topic, recv, msg in bag.messages(topics):
        # One topic may serve two roles (rare); test each role independently.
        if topic == tm.imu.topic:
            t, hdr = _stamp(msg, recv, use_header)
            a, w = msg.linear_acceleration, msg.angular_velocity
            imu_t.append(t)
            imu.append((*(R @ (a.x, a.y, a.z)), *(R @ (w.x, w.y, w.z))))
            stats.messages["imu"] += 1
            stats.receive_stamps["imu"] += not hdr
        if topic == tm.wheels.topic:
            t, hdr = _stamp(msg, recv, use_header)
            stats.messages["wheels"] += 1
            stats.receive_stamps["wheels"] += not hdr
            if wheel_type == ODOMETRY_TYPE:
                v, om = float(msg.twist.twist.linear.x), float(msg.twist.twist.angular.z)
                wheel_t.append(t)
                wheel.append(wheel_speeds(v, om, track))
            else:
                vel = msg.velocity
                names = list(msg.name)
                seen_joints.update(names)
                if len(vel) != len(names):
                    no_velocity += 1
                    continue
                sums, ns = [0.0, 0.0], [0, 0]
                for name, v in zip(names, vel):
                    if name in joints:
                        side, k = joints[name]
                        sums[side] += float(v) * k
                        ns[side] += 1
                if ns[0] == 0 or ns[1] == 0:
                    stats.incomplete += 1
                    continue
                wheel_t.append(t)
                wheel.append((sums[0] / ns[0], sums[1] / ns[1]))
        if tm.labels is not None and topic == tm.labels.topic:
            t, hdr = _stamp(msg, recv, use_header)
            pose = np.array(_planar(msg, label_type), dtype=float)
            lab_t.append(t)
            lab.append(se2.compose(pose, ext))  # sensor pose ⊞ (sensor → base)
            stats.messages["labels"] += 1
            stats.receive_stamps["labels"] += not hdr

    if wheel_type == JOINT_STATE_TYPE:
        missing = [n for n in joints if n not in seen_joints]
        if missing:
            raise BagError(
                f"wheels: joint(s) {', '.join(missing)} never appear on {tm.wheels.topic}; "
                f"its joints are: {', '.join(sorted(seen_joints)) or 'none'}"
            )
        if no_velocity and not wheel_t:
            raise BagError(f"wheels: the JointState messages on {tm.wheels.topic} carry no velocities")
        if no_velocity:
            log.warning("wheels: %d JointState messages without velocities dropped", no_velocity)
    if not imu_t:
        raise BagError(f"imu: no messages read from {tm.imu.topic}")
    if not wheel_t:
        raise BagError(f"wheels: no usable messages on {tm.wheels.topic}")
    streams = Streams(
        imu_t=np.array(imu_t, dtype=np.int64),
        imu=np.array(imu, dtype=np.float64).reshape(-1, 6),
        wheel_t=np.array(wheel_t, dtype=np.int64),
        wheel=np.array(wheel, dtype=np.float64).reshape(-1, 2),
        label_t=np.array(lab_t, dtype=np.int64) if tm.labels else None,
        label=np.array(lab, dtype=np.float64).reshape(-1, 3) if tm.labels else None,
    )
    return streams, stats


# ----------------------------------------------------------------------------------------------
# A proposed topic map, from the message types and the first minute of data
# ----------------------------------------------------------------------------------------------

_LABEL_WORDS = (
    "vio",
    "visual",
    "vision",
    "camera",
    "t265",
    "tracking",
    "mocap",
    "vrpn",
    "vicon",
    "optitrack",
    "qualisys",
    "slam",
    "ground_truth",
    "groundtruth",
    "gt",
    "zed",
    "realsense",
    "orb",
    "okvis",
    "rovio",
    "svo",
    "mavros",
)
_NOT_LABEL_WORDS = ("filtered", "ekf", "ukf", "wheel", "velocity_controller", "diff_drive", "cmd", "odomlearn")
_WHEEL_WORDS = ("wheel", "velocity_controller", "diff_drive", "drive", "base", "encoder", "odom")


def _words(topic: str) -> set[str]:
    return set(re.split(r"[/_\-.]+", topic.lower())) | {topic.lower()}


def _has(topic: str, words) -> bool:
    low = topic.lower()
    return any(w in _words(topic) or (len(w) > 3 and w in low) for w in words)


@dataclass
class Proposal:
    source: str
    found: list[str]
    data: dict  # the proposed topic map as plain data (possibly incomplete)
    notes: dict[str, list[str]]  # section → comment lines
    missing: list[str]

    @property
    def complete(self) -> bool:
        return "imu" in self.data and "wheels" in self.data

    @property
    def blocking(self) -> list[str]:
        """Missing items without which nothing can be fused (labels are optional)."""
        return [m for m in self.missing if not m.startswith("labels")]

    def topic_map(self) -> TopicMap:
        return parse_topic_map(self.data, "proposed topic map")

    def yaml(self) -> str:
        out = [f"# odomlearn topic map proposed for {self.source}", "# Topics found:"]
        out += [f"#   {line}" for line in self.found]
        for m in self.missing:
            out.append(f"# MISSING: {m}")
        out.append("# Check every value marked 'check', save this file and pass it with --topic-map.")
        for section in ("imu", "wheels", "labels", "fusion", "stamps"):
            for note in self.notes.get(section, []):
                out.append(f"# {note}")
            if section not in self.data:
                if section == "labels":
                    out.append("# labels:  (none found: inference runs, but training and metrics need labels)")
                continue
            value = self.data[section]
            if isinstance(value, dict):
                out.append(f"{section}:")
                for k, v in value.items():
                    if k == "joints":
                        out.append("  joints:")
                        out += [f"    - {_flow(j)}" for j in v]
                    else:
                        out.append(f"  {k}: {_flow(v)}")
            else:
                out.append(f"{section}: {_flow(value)}")
        return "\n".join(out) + "\n"


def _flow(v: Any) -> str:
    return yaml.safe_dump(v, default_flow_style=True, sort_keys=False, width=1000).strip().removesuffix("...").strip()


def _read_window(bag: Bag, topics: list[str], seconds: float) -> dict[str, list[tuple[int, Any]]]:
    out: dict[str, list[tuple[int, Any]]] = {t: [] for t in topics}
    t0 = None
    for topic, recv, msg in bag.messages(topics):
        t0 = recv if t0 is None else t0
        if recv - t0 > seconds * 1e9:
            break
        stamp, _ = _stamp(msg, recv, True)
        out[topic].append((stamp, msg))
    return out


def _rate(stamps: list[int]) -> float | None:
    if len(stamps) < 3:
        return None
    d = np.diff(np.sort(np.array(stamps, dtype=np.int64))) * 1e-9
    d = d[d > 0]
    return 1.0 / float(np.median(d)) if len(d) else None


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) < 10 or np.std(a) < 1e-9 or np.std(b) < 1e-9:
        return 0.0
    return float(np.corrcoef(a, b)[0, 1])


def _side(name: str) -> str | None:
    low = name.lower()
    if "left" in low or re.search(r"(^|_)l(_|$)", low):
        return "left"
    if "right" in low or re.search(r"(^|_)r(_|$)", low):
        return "right"
    return None


def propose(bag: Bag, robot: RobotDescription, window_s: float = 60.0) -> Proposal:
    """A topic map from the message types (and the first minute of data for signs and the mount)."""
    topics = bag.topics
    found = [f"{t}  {i.msgtype}  ({i.count} messages)" for t, i in sorted(topics.items())]
    data: dict = {}
    notes: dict[str, list[str]] = {}
    missing: list[str] = []
    by_type: dict[str, list[str]] = {}
    for t, i in topics.items():
        if i.count > 0:
            by_type.setdefault(i.msgtype, []).append(t)

    imus = sorted(by_type.get(IMU_TYPE, []), key=lambda t: (-topics[t].count, "raw" in t, len(t), t))
    joint_topics = sorted(
        by_type.get(JOINT_STATE_TYPE, []), key=lambda t: ("joint_states" not in t, -topics[t].count, t)
    )
    odoms = by_type.get(ODOMETRY_TYPE, [])
    poses = [t for typ in POSE_TYPES for t in by_type.get(typ, [])]

    wheel_topic, wheel_kind = None, None
    if joint_topics:
        wheel_topic, wheel_kind = joint_topics[0], "joint_state"
    else:
        cands = [
            t
            for t in odoms
            if _has(t, _WHEEL_WORDS) and not _has(t, _LABEL_WORDS) and not _has(t, ("filtered", "ekf", "ukf"))
        ]
        if cands:
            wheel_topic, wheel_kind = (
                sorted(cands, key=lambda t: (not _has(t, ("wheel", "velocity_controller")), t))[0],
                "odometry",
            )
    # A bare .../odom without a VIO/mocap word is, by REP-105 convention, wheel odometry.
    label_cands = [
        t
        for t in odoms + poses
        if t != wheel_topic
        and not _has(t, _NOT_LABEL_WORDS)
        and not (t.rstrip("/").endswith("/odom") and not _has(t, _LABEL_WORDS))
    ]
    label_cands.sort(key=lambda t: (not _has(t, _LABEL_WORDS), topics[t].msgtype != ODOMETRY_TYPE, t))
    label_topic = label_cands[0] if label_cands else None

    win = _read_window(bag, [t for t in (imus[:1] + [wheel_topic, label_topic]) if t], window_s)

    # Labels first: their forward speed tells the wheel signs.
    label_fwd = None
    if label_topic:
        lt = label_topic
        msgs = win.get(lt, [])
        data["labels"] = {"topic": lt, "extrinsic": [0.0, 0.0, 0.0]}
        n = [f"labels: {lt} ({topics[lt].msgtype})"]
        if not _has(lt, _LABEL_WORDS):
            n.append(f"check: {lt} was guessed as the label source (its name does not say VIO/mocap)")
        if len(label_cands) > 1:
            n.append("other candidates: " + ", ".join(label_cands[1:]))
        n.append("extrinsic: pose of the label sensor in base_link, x [m], y [m], yaw [deg] (check)")
        notes["labels"] = n
        if len(msgs) > 3:
            st = np.array([s for s, _ in msgs], dtype=np.int64)
            order = np.argsort(st, kind="stable")
            P = np.array([_planar(msgs[i][1], topics[lt].msgtype) for i in order])
            st = st[order]
            dt = np.diff(st) * 1e-9
            ok = dt > 1e-4
            fwd = np.diff(P[:, 0]) * np.cos(P[:-1, 2]) + np.diff(P[:, 1]) * np.sin(P[:-1, 2])
            label_fwd = ((st[:-1] + st[1:])[ok] // 2, fwd[ok] / dt[ok])
    else:
        missing.append(
            "labels: no nav_msgs/Odometry or PoseStamped/PoseWithCovarianceStamped topic that looks "
            "like VIO, a tracking camera or mocap (inference works without; training and metrics need labels)"
        )

    wheel_fwd = None  # (stamps, forward speed) for the IMU mount check
    if wheel_topic is None:
        missing.append("wheels: no sensor_msgs/JointState, and no nav_msgs/Odometry whose name says wheel odometry")
    elif wheel_kind == "joint_state":
        msgs = win.get(wheel_topic, [])
        vel: dict[str, list[tuple[int, float]]] = {}
        for stamp, m in msgs:
            if len(m.velocity) == len(m.name):
                for name, v in zip(m.name, m.velocity):
                    vel.setdefault(name, []).append((stamp, float(v)))
        names = [n for n in vel if "wheel" in n.lower()] or list(vel)
        n = [f"wheels: {wheel_topic} (JointState, {len(names)} wheel joints)"]
        joints: list[dict[str, Any]] = []
        for name in names:
            side = _side(name)
            arr = np.array(vel[name])
            sign, how = 1, "assumed"
            if label_fwd is not None and len(arr) > 10:
                c = _corr(np.interp(label_fwd[0], arr[:, 0], arr[:, 1]), label_fwd[1])
                if abs(c) > 0.3:
                    sign, how = (1 if c > 0 else -1), f"from the label forward speed, r={c:+.2f}"
            elif len(arr) > 10 and abs(arr[:, 1].sum()) > 0:
                sign, how = (1 if arr[:, 1].sum() > 0 else -1), "assuming mostly forward driving (check)"
            if side is None:
                missing.append(f"wheels: cannot tell the side of joint {name} (set side: left or right)")
                side = "left"
            joints.append({"name": name, "side": side, "sign": sign})
            n.append(f"  {name}: side {side}, sign {sign:+d} ({how})")
        if not names:
            missing.append(f"wheels: {wheel_topic} carries no joint velocities in the first {window_s:.0f} s")
        elif {j["side"] for j in joints} != {"left", "right"}:
            missing.append("wheels: need at least one left and one right wheel joint")
        radius = robot.wheel_radius * robot.wheel_radius_multiplier
        n.append(f"radius: the nominal wheel radius (robot description {robot.name}: {radius:g} m): check")
        notes["wheels"] = n
        data["wheels"] = {"topic": wheel_topic, "type": "joint_state", "radius": radius, "joints": joints}
        if joints:
            series = []
            for j in joints:
                arr = np.array(vel[j["name"]])
                series.append((arr[:, 0], arr[:, 1] * j["sign"] * radius))
            ts = series[0][0]
            wheel_fwd = (ts, np.mean([np.interp(ts, s[0], s[1]) for s in series], axis=0))
    else:
        notes["wheels"] = [
            f"wheels: {wheel_topic} (wheel odometry twist; v_l,r = v ∓ ω·track/2)",
            "track: the effective track of the controller that published it "
            f"(robot description {robot.name}: {robot.track_eff:g} m): check",
        ]
        data["wheels"] = {"topic": wheel_topic, "type": "odometry", "track": round(robot.track_eff, 6)}
        msgs = win.get(wheel_topic, [])
        if msgs:
            wheel_fwd = (np.array([s for s, _ in msgs]), np.array([m.twist.twist.linear.x for _, m in msgs]))

    if imus:
        it = imus[0]
        data["imu"] = {"topic": it}
        rot, n = _propose_rotation(win.get(it, []), wheel_fwd)
        data["imu"]["rotation"] = rot
        notes["imu"] = [f"imu: {it}"] + (["other IMU topics: " + ", ".join(imus[1:])] if imus[1:] else []) + n
    else:
        missing.append("imu: no sensor_msgs/Imu topic")

    fusion = {"label_gap_s": 0.2, "wheel_gap_s": 0.2}
    fnotes = ["fusion: gaps longer than these invalidate labels / skip samples (docs/bags.md)"]
    for key, topic in (("label_gap_s", label_topic), ("wheel_gap_s", wheel_topic)):
        rate = _rate([s for s, _ in win.get(topic, [])]) if topic else None
        if rate and 3.0 / rate > 0.2:
            fusion[key] = round(3.0 / rate, 2)
            fnotes.append(f"{key} raised to 3 periods of the {rate:.1f} Hz {topic}")
    data["fusion"] = fusion
    notes["fusion"] = fnotes
    data["stamps"] = "header"
    notes["stamps"] = ["stamps: header (sensor time) or receive (bag time, when drivers leave header stamps empty)"]
    return Proposal(source=bag.describe(), found=found, data=data, notes=notes, missing=missing)


def _propose_rotation(msgs: list[tuple[int, Any]], wheel_fwd) -> tuple[dict, list[str]]:
    """An axis-aligned IMU mount: 'up' from the mean specific force (gravity reads +9.81 on the up
    axis), 'forward' from the horizontal axis that correlates best with the wheels' acceleration."""
    if len(msgs) < 20:
        return {"rpy_deg": [0, 0, 0]}, ["rotation: too few IMU messages to check the mount: check"]
    st = np.array([s for s, _ in msgs], dtype=np.int64)
    acc = np.array([(m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z) for _, m in msgs])
    mean = acc.mean(axis=0)
    g = float(np.linalg.norm(mean))
    notes = [
        f"rotation: IMU frame -> base_link (v_base = R v_imu); mean specific force in the IMU frame "
        f"({mean[0]:+.2f}, {mean[1]:+.2f}, {mean[2]:+.2f}) m/s²"
    ]
    if not 8.0 < g < 11.5:
        notes.append(f"check: |mean specific force| is {g:.2f} m/s², not gravity (does the IMU report m/s²?)")
    up = int(np.argmax(np.abs(mean)))
    z_row = np.zeros(3)
    z_row[up] = math.copysign(1.0, mean[up])
    tilt = math.degrees(math.acos(min(1.0, abs(mean[up]) / max(g, 1e-9))))
    if tilt > 5:
        notes.append(f"check: gravity is {tilt:.0f}° off the IMU's {'xyz'[up]} axis: the mount is not axis-aligned")
    others = [a for a in range(3) if a != up]
    best, best_c = None, 0.0
    if wheel_fwd is not None and len(wheel_fwd[0]) > 20:
        wt, wv = (np.asarray(x, dtype=np.float64) for x in wheel_fwd)
        order = np.argsort(wt)
        wt, wv = wt[order], wv[order]
        lo, hi = max(wt[0], st.min()), min(wt[-1], st.max())
        if hi - lo > 2e9:
            grid = np.arange(lo, hi, 4e7)  # 25 Hz
            dv = np.gradient(np.interp(grid, wt, wv), 0.04)
            k = np.ones(5) / 5
            dv = np.convolve(dv, k, "same")
            for a in others:
                ai = np.convolve(np.interp(grid, st.astype(np.float64), acc[:, a]), k, "same")
                c = _corr(ai, dv)
                if abs(c) > abs(best_c):
                    best, best_c = a, c
    x_row = np.zeros(3)
    if best is not None and abs(best_c) > 0.3:
        x_row[best] = math.copysign(1.0, best_c)
        notes.append(
            f"forward = IMU {'+' if best_c > 0 else '-'}{'xyz'[best]} (correlation with the wheel "
            f"acceleration r={best_c:+.2f})"
        )
    else:
        a = others[0]
        x_row[a] = 1.0
        notes.append(f"check: forward axis not identifiable (no clear acceleration); assumed IMU +{'xyz'[a]}")
    R = np.stack([x_row, np.cross(z_row, x_row), z_row])
    roll, pitch, yaw = (round(math.degrees(v)) for v in matrix_rpy(R))
    return {"rpy_deg": [roll, pitch, yaw]}, notes


def resolve_topic_map(bag: Bag, topic_map: str | None, out, prog: str, robot: RobotDescription) -> TopicMap:
    """The given topic map, or the proposed one (printed to out as YAML) when it is complete."""
    if topic_map:
        return load_topic_map(topic_map)
    prop = propose(bag, robot)
    out.write(prop.yaml())
    out.flush()
    if prop.blocking or not prop.complete:
        raise BagError(
            "no topic map given and the proposal is incomplete: "
            + "; ".join(prop.blocking[:3])
            + " (save the proposal above, fix it and pass --topic-map FILE)"
        )
    for m in prop.missing:
        log.warning("%s: missing %s", prog, m)
    log.warning(
        "%s: no --topic-map given: using the proposed map printed above (save it and pass "
        "--topic-map FILE to make the mapping explicit)",
        prog,
    )
    return prop.topic_map()


def import_bag(path: str | Path, topic_map: TopicMap, robot: RobotDescription) -> tuple[Fused, ExtractStats, str]:
    """Reads and fuses a bag; returns the samples, the extraction counts and the bag description."""
    with open_bag(path) as bag:
        streams, stats = read_streams(bag, topic_map, robot)
        desc = bag.describe()
    try:
        fused = fuse(streams, topic_map.fusion_config())
    except FusionError as exc:
        raise BagError(f"{path}: {exc}") from None
    return fused, stats, desc


def fuse_bag(
    path: str | Path, topic_map: str | None, robot: RobotDescription, out, prog: str, logger: logging.Logger = log
) -> tuple[Fused, TopicMap, str]:
    """What `odomlearn import` and `bridge --source bag` share: the topic map (given, or the proposal
    printed to out and used when complete), the fused samples with their summary logged, and the
    bag's description. Raises BagError when nothing could be fused."""
    with open_bag(path) as bag:
        tm = resolve_topic_map(bag, topic_map, out, prog, robot)
    fused, stats, desc = import_bag(path, tm, robot)
    for line in stats.lines():
        logger.info("%s", line)
    log_summary(fused.summary, logger)
    if len(fused) == 0:
        raise BagError(f"{path}: no sample could be fused (see the gaps above)")
    return fused, tm, desc

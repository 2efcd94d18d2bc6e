"""ROS bags in: reading every bag format, and the streams, fusion and checks of one recording.

Formats (all through the ``rosbags`` package, nothing of ROS installed):
- a ROS 2 bag folder with metadata.yaml (sqlite3 .db3 or .mcap storage): rosbags AnyReader;
- ROS 1 .bag files (one, or a folder of split bags): rosbags AnyReader;
- a single ROS 2 .mcap or .db3 file without metadata.yaml (``ros2 bag record`` crashed, or a file
  was copied on its own): read with the mcap package / sqlite3, deserialised with rosbags'
  typestore from the definitions stored in the file (ROS 2 Humble types when there are none).

The topic map and the message conversion are in common/io/topic_map.py (shared with live ROS 2
topics), the proposal of a map in common/io/proposal.py, the physical checks in
common/io/consistency.py. Every problem with a bag or a map raises BagError with a one-line message.
"""

from __future__ import annotations

import contextlib
import logging
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from odomlearn.common.io import consistency
from odomlearn.common.io.fusion import Fused, FusionError, Streams, fuse, log_summary
from odomlearn.common.io.proposal import Proposal, propose
from odomlearn.common.io.topic_map import (  # noqa: F401 (the names bag users import from here)
    IMU_TYPE,
    JOINT_STATE_TYPE,
    LABEL_TYPES,
    ODOMETRY_TYPE,
    POSE_TYPES,
    RECORDING_LABEL_TYPES,
    WHEEL_TYPES,
    BagError,
    ExtractStats,
    MessageDecoder,
    TopicMap,
    load_topic_map,
    parse_topic_map,
    streams_from_rows,
)
from odomlearn.common.io.urdf import read_robot_model
from odomlearn.common.odometry.robot import RobotDescription

log = logging.getLogger(__name__)

MAGIC_ROS1 = b"#ROSBAG V2.0"
MAGIC_MCAP = b"\x89MCAP0\r\n"
MAGIC_SQLITE = b"SQLite format 3\x00"
__all__ = ["BagError", "Proposal", "TopicMap", "propose", "open_bag", "import_bag", "fuse_bag", "read_streams"]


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


def check_topics(bag: Bag, tm: TopicMap) -> None:
    want = [("imu", tm.imu.topic, (IMU_TYPE,)), ("wheels", tm.wheels.topic, WHEEL_TYPES)]
    if tm.labels is not None:
        want.append(("labels", tm.labels.topic, RECORDING_LABEL_TYPES))
    for role, topic, types in want:
        if topic not in bag.topics:
            have = ", ".join(f"{t} [{i.msgtype}]" for t, i in sorted(bag.topics.items())) or "nothing"
            raise BagError(f"{role} topic {topic} is not in {bag.path}; it has: {have}")
        typ = bag.topics[topic].msgtype
        if typ not in types:
            raise BagError(f"{role} topic {topic} is {typ}, expected {' or '.join(types)}")
        if bag.topics[topic].count == 0:
            raise BagError(f"{role} topic {topic} has no messages")
    check_wheel_type(tm, bag.topics[tm.wheels.topic].msgtype)


def check_wheel_type(tm: TopicMap, msgtype: str) -> None:
    """The map's wheels.type against the topic's message type (bags and live topics)."""
    if tm.wheels.type == "joint_state" and msgtype != JOINT_STATE_TYPE:
        raise BagError(f"wheels.type is joint_state but {tm.wheels.topic} is {msgtype}")
    if tm.wheels.type == "odometry" and msgtype != ODOMETRY_TYPE:
        raise BagError(f"wheels.type is odometry but {tm.wheels.topic} is {msgtype}")
    if msgtype == JOINT_STATE_TYPE and not tm.wheels.joints:
        raise BagError(f"wheels: {tm.wheels.topic} is a JointState: list the wheel joints (name, side, sign)")


def check_joints(tm: TopicMap, stats: ExtractStats, got_wheels: bool, wheel_type: str) -> None:
    """After reading: every mapped joint was seen, and JointStates carried velocities."""
    if wheel_type != JOINT_STATE_TYPE:
        return
    missing = [j.name for j in tm.wheels.joints if j.name not in stats.seen_joints]
    if missing:
        raise BagError(
            f"wheels: joint(s) {', '.join(missing)} never appear on {tm.wheels.topic}; "
            f"its joints are: {', '.join(sorted(stats.seen_joints)) or 'none'}"
        )
    if not got_wheels and tm.wheels.field == "velocity" and stats.no_velocity:
        has_positions = stats.no_position < stats.no_velocity
        fix = "; fix: wheels.field: position (its positions are differentiated)" if has_positions else ""
        raise BagError(f"wheels: the JointState messages on {tm.wheels.topic} carry no velocities{fix}")
    if not got_wheels and tm.wheels.field == "position" and stats.no_position:
        fix = "; fix: wheels.field: velocity" if stats.no_velocity < stats.no_position else ""
        raise BagError(f"wheels: the JointState messages on {tm.wheels.topic} carry no positions{fix}")


def read_streams(bag: Bag, tm: TopicMap, robot: RobotDescription) -> tuple[Streams, ExtractStats]:
    """The IMU (rotated into base_link), wheel speeds and label poses of a bag, with header stamps
    (MessageDecoder: the same conversion as for live ROS 2 topics)."""
    check_topics(bag, tm)
    dec = MessageDecoder(
        tm,
        robot,
        bag.topics[tm.wheels.topic].msgtype,
        bag.topics[tm.labels.topic].msgtype if tm.labels else None,
        keep_label_poses=True,
    )
    dec.stats.robot_model = read_robot_model(bag)
    rows: dict[str, tuple[list[int], list[np.ndarray]]] = {k: ([], []) for k in ("imu", "wheels", "labels")}
    roles = tm.topics()
    for topic, recv, msg in bag.messages(list(dict.fromkeys(roles.values()))):
        for role, t_ in roles.items():  # one topic may serve two roles (rare): test each role
            if topic == t_:
                r = dec.decode(role, msg, recv)
                if r is not None:
                    rows[role][0].append(r[0])
                    rows[role][1].append(r[1])
    check_joints(tm, dec.stats, bool(rows["wheels"][0]), dec.wheel_type)
    if not rows["imu"][0]:
        raise BagError(f"imu: no messages read from {tm.imu.topic}")
    if not rows["wheels"][0]:
        raise BagError(f"wheels: no usable messages on {tm.wheels.topic}")
    return streams_from_rows(rows, tm.labels is not None), dec.stats


def resolve_topic_map(bag: Bag, topic_map: str | None, out, prog: str, robot: RobotDescription) -> TopicMap:
    """The given topic map, or the proposed one (printed to out as YAML) when it is complete."""
    if topic_map:
        return load_topic_map(topic_map)
    return use_proposal(propose(bag, robot), out, prog)


def use_proposal(prop: Proposal, out, prog: str) -> TopicMap:
    """Prints a proposal (YAML) and returns its map when it is complete (bags and the ROS graph)."""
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


def check_fused(
    fused,
    tm: TopicMap | None,
    robot: RobotDescription,
    where: str,
    logger: logging.Logger = log,
    stats: ExtractStats | None = None,
) -> consistency.Analysis:
    """The physical consistency checks on a fused stream (bags, fused files, live ROS 2): warnings
    logged loudly, a refusal raised as BagError (one line, exit 2). fused: anything with seq, u,
    label, valid (Fused, FusedArrays); stats: a bag's extraction (what it says beyond the fused
    stream: the JointState's other field, the 3D label poses, the URDF)."""
    from odomlearn.common.io.calibration import analyze_fused

    a = analyze_fused(fused, robot, tm, stats)
    try:
        consistency.enforce(a, where, logger)
    except consistency.ConsistencyError as exc:
        raise BagError(str(exc)) from None
    return a


def import_bag(
    path: str | Path, topic_map: TopicMap, robot: RobotDescription, check: bool = True
) -> tuple[Fused, ExtractStats, str]:
    """Reads, fuses and (check) checks a bag; returns the samples, the extraction counts and the bag
    description."""
    with open_bag(path) as bag:
        streams, stats = read_streams(bag, topic_map, robot)
        desc = bag.describe()
    try:
        fused = fuse(streams, topic_map.fusion_config())
    except FusionError as exc:
        raise BagError(f"{path}: {exc}") from None
    if check and len(fused):
        check_fused(fused, topic_map, robot, str(path), stats=stats)
    return fused, stats, desc


def fuse_bag(
    path: str | Path,
    topic_map: str | None,
    robot: RobotDescription,
    out,
    prog: str,
    logger: logging.Logger = log,
    check: bool = True,
) -> tuple[Fused, TopicMap, str]:
    """What `odomlearn import` and `bridge --source bag` share: the topic map (given, or the proposal
    printed to out and used when complete), the fused samples with their summary logged, the
    consistency checks, and the bag's description. Raises BagError when nothing could be fused or
    the data is physically inconsistent."""
    with open_bag(path) as bag:
        tm = resolve_topic_map(bag, topic_map, out, prog, robot)
    fused, stats, desc = import_bag(path, tm, robot, check=False)
    for line in stats.lines():
        logger.info("%s", line)
    log_summary(fused.summary, logger)
    if len(fused) == 0:
        raise BagError(f"{path}: no sample could be fused (see the gaps above)")
    if stats.gnss is not None and stats.gnss.labelled == 0:
        logger.warning(
            "labels: no GNSS fix gave a heading (above: why); training and metrics need labels: a receiver "
            "this coarse for the robot's speeds gives none (labels.gnss.half_window_s, min_chord_m: docs/bags.md)"
        )
    if check:
        check_fused(fused, tm, robot, str(path), logger, stats)
    return fused, tm, desc

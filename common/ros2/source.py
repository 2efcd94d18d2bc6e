"""ROS 2 topics in: live IMU, wheels and labels → FusedSamples, by the same code path as a bag.

`odomlearn bridge --source ros2 --topic-map FILE` subscribes to the map's topics (rmw_zenoh keys
with any type hash, Humble's or a later distribution's, or zenoh-bridge-ros2dds keys), and every
message goes the way a bag's does: validated (size, attachment, CDR header, type against the role),
deserialised with rosbags, converted by the topic map's MessageDecoder (common/io/topic_map.py),
resampled by LiveFusion — fuse() on a sliding window (common/io/fusion.py) — and checked for
physical consistency (common/io/consistency.py) once enough motion has been seen. Nothing in a Zenoh
callback but a copy into a queue; the bridge's loop does the rest.

Without a map, Ros2Capture records the graph's IMU / JointState / Odometry / Pose topics for a few
seconds and acts as a bag for the proposal (common/io/proposal.py) and for `odomlearn calibrate ros2`.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import zenoh

from odomlearn.common.io.fusion import LiveFusion
from odomlearn.common.io.topic_map import (
    IMU_TYPE,
    JOINT_STATE_TYPE,
    LABEL_TYPES,
    ODOMETRY_TYPE,
    ROLE_TYPES,
    WHEEL_TYPES,
    BagError,
    MessageDecoder,
    TopicMap,
)
from odomlearn.common.odometry import se2
from odomlearn.common.odometry.robot import RobotDescription
from odomlearn.common.ros2 import rmw
from odomlearn.common.ros2.msgs import typestore
from odomlearn.common.ros2.node import DEFAULT_LAYOUT, Layout, Ros2Node, graph, topics
from odomlearn.common.runtime.node import Counters

log = logging.getLogger(__name__)
MAX_PAYLOAD = 1 << 20  # bytes: a JointState of a few dozen joints is a few KB
MAX_JUMP_NS = 5 * 10**9  # a stamp this far from its stream's last one is a jump, not a sample
RESTART_AFTER = 10  # consecutive jumps that mean the clock was reset (a bag restarted, sim time)
CHECK_AFTER_S, CHECK_EVERY_S, CHECK_WINDOW_S = 20.0, 300.0, 180.0
INPUT_TYPES = (IMU_TYPE, *WHEEL_TYPES, *LABEL_TYPES)


@dataclass
class _Raw:
    topic: str
    key: str
    payload: bytes
    attachment: bytes | None
    recv_ns: int


def detect_type(payload: bytes, candidates) -> str | None:
    """The one candidate type whose CDR round-trips to exactly these bytes (zenoh-bridge-ros2dds keys
    carry no type); None if none or several do."""
    ts = typestore()
    found = []
    for typ in candidates:
        try:
            if bytes(ts.serialize_cdr(ts.deserialize_cdr(payload, typ), typ)) == bytes(payload):
                found.append(typ)
        except Exception:  # any decoding failure: not this type
            continue
    return found[0] if len(found) == 1 else None


class _Inputs:
    """Subscriptions to a set of topics in one layout; callbacks only queue a copy of the sample."""

    def __init__(
        self,
        session: zenoh.Session,
        layout: Layout,
        topic_types: dict[str, str | tuple[str, ...] | None],
        node_name: str,
    ):
        self.layout = layout
        self.queue: queue.Queue[_Raw] = queue.Queue(maxsize=200_000)
        self.counters = Counters()
        self.node = (
            Ros2Node(session, node_name, "/", layout.domain, layout.distro) if layout.kind == "rmw_zenoh" else None
        )
        self.subs: list = []
        for topic, typ in topic_types.items():
            cb = self._callback(topic)
            if self.node is not None:
                self.subs.append(self.node.subscription(topic, typ, cb))
            else:  # the plain topic key, whatever the type
                self.subs.append(session.declare_subscriber(layout.subscribe_key(topic, None), cb))

    def _callback(self, topic: str):
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                if sample.kind != zenoh.SampleKind.PUT:
                    return
                att = sample.attachment.to_bytes() if sample.attachment is not None else None
                self.queue.put_nowait(_Raw(topic, str(sample.key_expr), sample.payload.to_bytes(), att, time.time_ns()))
            except queue.Full:
                self.counters.add(f"{topic}:rejected:queue_full")
            except Exception:  # never let an exception die silently in Zenoh's thread
                self.counters.add(f"{topic}:rejected:error")

        return on_sample

    def drain(self, timeout: float, limit: int = 50_000) -> list[_Raw]:
        out: list[_Raw] = []
        try:
            out.append(self.queue.get(timeout=timeout))
        except queue.Empty:
            return out
        while len(out) < limit:
            try:
                out.append(self.queue.get_nowait())
            except queue.Empty:
                break
        return out

    def message_type(self, raw: _Raw, allowed, known: str | None) -> str:
        """The ROS type of a sample (from its key, the map/graph, or its bytes); raises Ros2FormatError."""
        if len(raw.payload) > MAX_PAYLOAD:
            raise rmw.Ros2FormatError(f"payload of {len(raw.payload)} bytes")
        rmw.check_cdr(raw.payload)
        if self.layout.kind == "rmw_zenoh":
            rmw.parse_attachment(raw.attachment)
            _, _, typ, _ = rmw.parse_topic_key(raw.key, self.layout.domain)
        else:
            found = known or detect_type(raw.payload, allowed)
            if found is None:
                raise rmw.Ros2FormatError("message type not recognised (give it in the topic map's wheels.type)")
            typ = found
        if typ not in allowed:
            raise rmw.Ros2FormatError(f"type {typ} is not one of {', '.join(allowed)}")
        return typ

    def close(self) -> None:
        if self.node is not None:
            self.node.close()
        else:
            for s in self.subs:
                s.undeclare()


class _StampGuard:
    """Drops stamps that jump more than 5 s away from the stream's last one; many in a row in the
    same direction are a clock reset (a replayed bag restarting, simulated time), reported."""

    def __init__(self) -> None:
        self.last: int | None = None
        self.jumps = 0

    def accept(self, t: int) -> str:
        if self.last is None or abs(t - self.last) <= MAX_JUMP_NS:
            self.last = t if self.last is None else max(self.last, t)
            self.jumps = 0
            return "ok"
        self.jumps += 1
        if self.jumps >= RESTART_AFTER:
            self.last, self.jumps = t, 0
            return "restart"
        return "jump"


class Ros2Source:
    """Live ROS 2 topics of a topic map → (seq, stamp [ns], u, label) rows for the bridge."""

    def __init__(
        self,
        session: zenoh.Session,
        tm: TopicMap,
        robot: RobotDescription,
        layout: Layout = DEFAULT_LAYOUT,
        check: bool = True,
        known_types: dict[str, str] | None = None,
    ) -> None:
        self.tm, self.robot, self.layout, self.check = tm, robot, layout, check
        self.roles = tm.topics()
        self.allowed = {role: ROLE_TYPES[role] for role in self.roles}
        if tm.wheels.type is not None:
            self.allowed["wheels"] = (JOINT_STATE_TYPE if tm.wheels.type == "joint_state" else ODOMETRY_TYPE,)
        self.types: dict[str, str] = {}  # role → type, fixed by the first valid message
        self.known = dict(known_types or {})  # topic → type (the graph's, for ros2dds)
        # Each topic's possible types, spelled out in its keys (a secured router's policy names them).
        per_topic: dict[str, str | tuple[str, ...] | None] = {}
        for role, topic in self.roles.items():
            before = per_topic.get(topic) or ()
            per_topic[topic] = tuple(dict.fromkeys((*before, *self.allowed[role])))
        self.inputs = _Inputs(session, layout, per_topic, "odomlearn_bridge")
        self.counters = self.inputs.counters
        self.decoder: MessageDecoder | None = None
        self.pending: list[tuple[str, _Raw, object]] = []  # decoded before every role's type was known
        self.guards = {role: _StampGuard() for role in self.roles}
        self.restarted = False
        self._new_fusion()
        self.description = (
            f"live ROS 2 topics ({layout.kind}, "
            + (
                f"{layout.distro}, domain {layout.domain}"
                if layout.kind == "rmw_zenoh"
                else f"namespace {layout.namespace}"
            )
            + "): "
            + ", ".join(f"{r} {t}" for r, t in self.roles.items())
        )

    def _new_fusion(self) -> None:
        self.fusion = LiveFusion(self.tm.fusion_config(), has_labels=self.tm.labels is not None)
        self.window: deque = deque(maxlen=int(CHECK_WINDOW_S * 25))
        self.seen_s, self.next_check_s, self.checked = 0.0, CHECK_AFTER_S, False

    # -- messages ----------------------------------------------------------------------------
    def _roles_of(self, topic: str) -> list[str]:
        return [r for r, t in self.roles.items() if t == topic]

    def _accept(self, raw: _Raw) -> None:
        for role in self._roles_of(raw.topic):
            try:
                typ = self.inputs.message_type(
                    raw, self.allowed[role], self.types.get(role) or self.known.get(raw.topic)
                )
                msg = typestore().deserialize_cdr(raw.payload, typ)
            except rmw.Ros2FormatError as exc:
                self.counters.add(f"{role}:rejected:{_reason(exc)}")
                log.debug("rejected a %s message on %s: %s", role, raw.topic, exc)
                continue
            except Exception as exc:  # rosbags raises anything on malformed CDR
                self.counters.add(f"{role}:rejected:malformed")
                log.debug("malformed %s message on %s: %s", role, raw.topic, exc)
                continue
            if role not in self.types:
                self._fix_type(role, raw.topic, typ)
            elif typ != self.types[role]:
                self.counters.add(f"{role}:rejected:other_type")
                continue
            if self.decoder is None:
                self.pending.append((role, raw, msg))
                if len(self.pending) > 20_000:
                    self.pending = self.pending[-10_000:]
                continue
            self._add(role, raw, msg)

    def _fix_type(self, role: str, topic: str, typ: str) -> None:
        if role == "wheels":
            from odomlearn.common.io.bags import check_wheel_type

            check_wheel_type(self.tm, typ)  # BagError: the map does not fit the live topic
        self.types[role] = typ
        log.info("%s: %s is %s", role, topic, typ)
        for sub in self.inputs.subs:
            if getattr(sub, "topic", None) == topic and hasattr(sub, "announce"):
                sub.announce(typ)
        if self.decoder is not None and role == "labels":
            self.decoder.label_type = typ
        elif self.decoder is None and {"imu", "wheels"} <= set(self.types):
            self._make_decoder()  # labels may start later (or never: inference runs without)

    def _make_decoder(self) -> None:
        self.decoder = MessageDecoder(self.tm, self.robot, self.types["wheels"], self.types.get("labels"))
        for role, raw, msg in self.pending:
            self._add(role, raw, msg)
        self.pending = []

    def _add(self, role: str, raw: _Raw, msg) -> None:
        assert self.decoder is not None
        if role == "labels" and self.decoder.label_type is None:
            self.decoder.label_type = self.types["labels"]
        r = self.decoder.decode(role, msg, raw.recv_ns)
        if r is None:
            self.counters.add(f"{role}:rejected:incomplete")
            return
        t, row = r
        if not np.all(np.isfinite(row)):
            self.counters.add(f"{role}:rejected:non_finite")
            return
        verdict = self.guards[role].accept(t)
        if verdict == "jump":
            self.counters.add(f"{role}:rejected:stamp_jump")
            return
        if verdict == "restart":
            log.warning(
                "%s stamps jumped by more than %d s %d times: the clock was reset; new stream",
                role,
                MAX_JUMP_NS // 10**9,
                RESTART_AFTER,
            )
            self.counters.add("stream_restarts")
            self.restarted = True
            self.guards = {k: _StampGuard() for k in self.roles}
            self.guards[role].accept(t)
            self._new_fusion()
        self.fusion.add("labels" if role == "labels" else role, t, row)
        self.counters.add(f"{role}:accepted")

    # -- samples -----------------------------------------------------------------------------
    def poll(self, timeout: float = 0.05) -> list[tuple[int, int, np.ndarray, se2.Pose | None]]:
        """New fused samples (possibly none) from the messages received so far."""
        for raw in self.inputs.drain(timeout):
            self._accept(raw)
        if self.decoder is None:
            return []
        fused = self.fusion.step()
        if fused is None or len(fused) == 0:
            return []
        rows: list[tuple[int, int, np.ndarray, se2.Pose | None]] = []
        for i in range(len(fused)):
            lab = se2.as_tuple(fused.label[i]) if fused.valid[i] else None
            rows.append((int(fused.seq[i]), int(fused.stamp_ns[i]), fused.u[i], lab))
            self.window.append((int(fused.seq[i]), fused.u[i], fused.label[i], bool(fused.valid[i])))
        self.seen_s += len(fused) * 0.04
        if self.check and self.seen_s >= self.next_check_s:
            self._check()
        return rows

    def _check(self) -> None:
        """The consistency checks of import, on the last minutes of live data; a refusal raises BagError."""
        from odomlearn.common.io.bags import check_fused
        from odomlearn.common.io.fusion import Fused, FusionSummary

        seq, u, lab, valid = zip(*self.window)
        fused = Fused(
            np.zeros(len(seq), np.int64), np.array(seq), np.array(u), np.array(lab), np.array(valid), FusionSummary()
        )
        stats = self.decoder.stats if self.decoder is not None else None  # the JointState/odometry field check
        a = check_fused(fused, self.tm, self.robot, "ros2", log, stats)
        complete = "r_gyro_wheels" in a.estimates and (self.tm.labels is None or "r_gyro_labels" in a.estimates)
        if complete and not self.checked:
            log.info("consistency checks passed on %.0f s of live data", len(seq) * 0.04)
        self.checked = self.checked or complete
        self.next_check_s = self.seen_s + (CHECK_EVERY_S if self.checked else CHECK_AFTER_S)

    def status_line(self) -> str:
        return f"{self.fusion.counts.line()} | {self.counters}"

    def close(self) -> None:
        self.inputs.close()


def _reason(exc: Exception) -> str:
    text = str(exc)
    for key, reason in (
        ("not recognised", "unknown_type"),
        ("attachment", "attachment"),
        ("CDR", "not_cdr"),
        ("payload of", "too_large"),
        ("domain", "wrong_domain"),
        ("type ", "wrong_type"),
    ):
        if key in text:
            return reason
    return "invalid"


# ----------------------------------------------------------------------------------------------
# Captures of the graph: a bag of live messages, for the proposal and for calibrate
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TopicInfo:
    msgtype: str
    count: int


class Ros2Capture:
    """Live messages of the graph's input-like topics recorded for `duration_s`, usable as a bag
    (topics, messages(), describe()) by propose() and calibrate."""

    kind = "live ROS 2 capture"

    def __init__(self, session: zenoh.Session, layout: Layout, duration_s: float, stop: threading.Event | None = None):
        self.layout = layout
        self.path = f"ros2 ({layout.kind}, domain {layout.domain})"
        found = topics(graph(session, layout))
        self.types = {t: sorted(ts & set(INPUT_TYPES))[0] for t, ts in found.items() if ts & set(INPUT_TYPES)}
        if not self.types:
            have = ", ".join(f"{t} [{'/'.join(sorted(ts))}]" for t, ts in sorted(found.items())) or "no topics at all"
            raise BagError(
                f"{self.path}: no IMU, JointState, Odometry or Pose publisher in the ROS graph ({have}); "
                "is the robot running with RMW_IMPLEMENTATION=rmw_zenoh_cpp and connected to this router?"
            )
        inputs = _Inputs(session, layout, dict(self.types), "odomlearn_capture")
        self.raw: list[_Raw] = []
        self.duration_s = duration_s
        self._record(inputs, duration_s, stop or threading.Event())
        inputs.close()
        self.topics = {t: TopicInfo(typ, sum(1 for r in self.raw if r.topic == t)) for t, typ in self.types.items()}
        if not self.raw:
            raise BagError(
                f"{self.path}: the graph has {', '.join(sorted(self.types))} but none of them published a message "
                "in 30 s: is the robot running?"
            )

    def _record(self, inputs: _Inputs, duration_s: float, stop: threading.Event, wait_s: float = 30.0) -> None:
        """duration_s from the first message on (waiting at most wait_s for it), with progress."""
        deadline = time.monotonic() + wait_s
        log.info("waiting for messages on %s", ", ".join(sorted(self.types)))
        while not self.raw and not stop.is_set() and time.monotonic() < deadline:
            self.raw += inputs.drain(0.2)
        if not self.raw:
            return
        end = time.monotonic() + duration_s
        bar = _progress(round(duration_s))
        while not stop.is_set() and (left := end - time.monotonic()) > 0:
            self.raw += inputs.drain(min(0.2, left))
            bar(round(duration_s - max(left, 0.0)), len(self.raw))
        self.raw += inputs.drain(0.0)
        bar(round(duration_s), len(self.raw), done=True)

    def messages(self, topics: list[str]) -> Iterator[tuple[str, int, object]]:
        """(topic, receive time, message) in receive order; invalid samples are skipped."""
        ts = typestore()
        want = set(topics)
        for raw in self.raw:
            if raw.topic not in want:
                continue
            try:
                typ = self.types[raw.topic]
                rmw.check_cdr(raw.payload)
                if self.layout.kind == "rmw_zenoh":
                    rmw.parse_attachment(raw.attachment)
                yield raw.topic, raw.recv_ns, ts.deserialize_cdr(raw.payload, typ)
            except Exception:
                continue

    def describe(self) -> str:
        n = sum(i.count for i in self.topics.values())
        return f"{self.path} ({len(self.topics)} topics, {n} messages in {self.duration_s:.0f} s)"

    def close(self) -> None:
        pass

    def __enter__(self) -> Ros2Capture:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _progress(total_s: int):
    """A tqdm bar on stderr when tqdm is installed (the full set), else a log line every 10 s (the
    robot set has no tqdm)."""
    try:
        from tqdm import tqdm
    except ImportError:
        last = [-10]

        def log_only(done_s: int, n: int, done: bool = False) -> None:
            if done or done_s - last[0] >= 10:
                last[0] = done_s
                log.info("captured %d messages in %d of %d s", n, done_s, total_s)

        return log_only
    bar = tqdm(total=total_s, desc="capturing ROS 2 topics", unit="s", file=sys.stderr)

    def update(done_s: int, n: int, done: bool = False) -> None:
        bar.update(max(0, done_s - bar.n))
        bar.set_postfix(messages=n, refresh=False)
        if done:
            bar.close()

    return update


@contextlib.contextmanager
def capture_from_args(args, duration_s: float) -> Iterator[Ros2Capture]:
    """A capture of the graph with a command's Zenoh flags and ROS 2 input flags."""
    from odomlearn.common.ros2.cli import layout
    from odomlearn.common.runtime import zconf

    with zenoh.open(zconf.make_config(args)) as session:
        yield Ros2Capture(session, layout(args), duration_s)

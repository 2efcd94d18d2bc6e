"""A ROS 2 node over rmw_zenoh on a plain Zenoh session: publishers, subscriptions, the graph.

A Ros2Node declares its node token (NN); each publisher its MP token and a Zenoh publisher on the
topic's data key, and stamps every sample with the 33-byte attachment (sequence number, source
time, GID); each subscription its MS token and a Zenoh subscriber on the topic with any type hash.
The node's distribution (``distro``: humble, jazzy, …) decides the type-hash chunk of its keys and
tokens (rmw.type_hash): Humble's literal TypeHashNotSupported, or the RIHS01 hash of Jazzy and later.
Undeclaring removes the tokens, so the graph (`ros2 node list`, `ros2 topic list`) is always what
runs. Formats: common/ros2/rmw.py.

zenoh-bridge-ros2dds robots (DDS bridged to Zenoh) have no tokens of this kind and no attachment:
``Layout.ros2dds`` subscribes to the bridge's plain topic keys instead.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from odomlearn.common.ros2 import rmw

log = logging.getLogger(__name__)
_ids: dict[str, itertools.count] = {}
_ids_lock = threading.Lock()


def _next_id(zid: str) -> int:
    """Entity ids are unique per session (rmw_zenoh's context counter), nodes and endpoints alike."""
    with _ids_lock:
        return next(_ids.setdefault(zid, itertools.count()))


@dataclass(frozen=True)
class Layout:
    """How ROS 2 topics appear on Zenoh: rmw_zenoh (typed keys, tokens, attachments) or
    zenoh-bridge-ros2dds (the topic as key, raw CDR)."""

    kind: str = "rmw_zenoh"  # or "ros2dds"
    domain: int = 0  # rmw_zenoh: ROS_DOMAIN_ID
    namespace: str = "/"  # ros2dds: the bridge's namespace
    distro: str = rmw.DEFAULT_DISTRO  # rmw_zenoh: the hash chunk of our subscription tokens

    def __post_init__(self) -> None:
        if self.kind not in ("rmw_zenoh", "ros2dds"):
            raise ValueError(f"unknown ROS 2 layout {self.kind!r} (rmw_zenoh or ros2dds)")
        if self.distro not in rmw.DISTRO_HASH_RULES:
            raise ValueError(f"unknown ROS 2 distribution {self.distro!r} ({', '.join(rmw.DISTROS)})")
        if not 0 <= self.domain <= 232:
            raise ValueError(f"ROS_DOMAIN_ID {self.domain} is outside 0–232")

    def subscribe_key(self, topic: str, msgtype: str | None) -> str:
        if self.kind == "ros2dds":
            return rmw.ros2dds_key(topic, self.namespace)
        return rmw.topic_key_any_hash(self.domain, topic, msgtype)


DEFAULT_LAYOUT = Layout()


class Ros2Node:
    """A ROS 2 node: its liveliness token lives as long as this object (close() or session end)."""

    def __init__(
        self,
        session: zenoh.Session,
        name: str,
        namespace: str = "/",
        domain: int = 0,
        distro: str = rmw.DEFAULT_DISTRO,
    ) -> None:
        self.session, self.name, self.namespace, self.domain = session, name, namespace, domain
        self.distro = rmw.check_distro(distro)
        self.zid = str(session.zid())
        self.node_id = _next_id(self.zid)
        self.entity = rmw.Entity(domain, self.zid, self.node_id, self.node_id, "NN", "/", namespace, name)
        self.token = session.liveliness().declare_token(self.entity.token())
        self.endpoints: list[Ros2Publisher | Ros2Subscription] = []

    def _endpoint(self, kind: str, topic: str, msgtype: str, qos: rmw.Qos) -> rmw.Entity:
        return rmw.Entity(
            self.domain,
            self.zid,
            self.node_id,
            _next_id(self.zid),
            kind,
            "/",
            self.namespace,
            self.name,
            topic=topic,
            msgtype=msgtype,
            type_hash=rmw.type_hash(msgtype, self.distro),
            qos=qos,
        )

    def publisher(self, topic: str, msgtype: str, qos: rmw.Qos = rmw.PUBLISHER_QOS) -> Ros2Publisher:
        pub = Ros2Publisher(self.session, self._endpoint("MP", topic, msgtype, qos))
        self.endpoints.append(pub)
        return pub

    def subscription(
        self,
        topic: str,
        msgtype: str | tuple[str, ...] | None,
        callback: Callable[[zenoh.Sample], None],
        qos: rmw.Qos = rmw.SENSOR_QOS,
    ) -> Ros2Subscription:
        """msgtype None: any type on this topic; several types: any of them (one Zenoh subscriber per
        type, each a key an access policy can name). The type of each sample is read from its key; the
        MS token is then declared once the first sample told the type."""
        sub = Ros2Subscription(self, topic, msgtype, callback, qos)
        self.endpoints.append(sub)
        return sub

    def close(self) -> None:
        for e in self.endpoints:
            e.undeclare()
        self.endpoints.clear()
        self.token.undeclare()


class Ros2Publisher:
    """One topic: CDR payloads with rmw_zenoh's attachment; reliable, congestion control DROP (as
    rmw_zenoh declares its publishers), so a stalled subscriber never blocks the service."""

    def __init__(self, session: zenoh.Session, entity: rmw.Entity) -> None:
        self.entity = entity
        self.key = rmw.topic_key(entity.domain, entity.topic or "", entity.msgtype or "", entity.type_hash)
        self.gid = entity.gid()
        self.seq = 0
        self._pub = session.declare_publisher(
            self.key,
            reliability=zenoh.Reliability.RELIABLE
            if (entity.qos or rmw.PUBLISHER_QOS).reliability == rmw.RELIABLE
            else zenoh.Reliability.BEST_EFFORT,
            congestion_control=zenoh.CongestionControl.DROP,
        )
        self.token = session.liveliness().declare_token(entity.token())

    def put(self, cdr: bytes, stamp_ns: int | None = None) -> None:
        """stamp_ns: the source timestamp of the attachment (wall clock now if None, like rmw)."""
        self.seq += 1
        self._pub.put(
            cdr, attachment=rmw.attachment(self.seq, time.time_ns() if stamp_ns is None else stamp_ns, self.gid)
        )

    def undeclare(self) -> None:
        self.token.undeclare()
        self._pub.undeclare()


class Ros2Subscription:
    """A Zenoh subscriber on a topic's data key with any type hash (so a Humble publisher is heard by
    a node configured for Jazzy and the other way round), and its MS token with the node's hash."""

    def __init__(
        self,
        node: Ros2Node,
        topic: str,
        msgtype: str | tuple[str, ...] | None,
        callback: Callable[[zenoh.Sample], None],
        qos: rmw.Qos,
    ) -> None:
        types = (msgtype,) if isinstance(msgtype, str) else tuple(msgtype or ())
        self.node, self.topic, self.qos = node, topic, qos
        self.msgtype = types[0] if len(types) == 1 else None
        self.keys = [rmw.topic_key_any_hash(node.domain, topic, t) for t in types] or [
            rmw.topic_key_any_hash(node.domain, topic)
        ]
        self.tokens: dict[str, object] = {}
        self._lock = threading.Lock()
        if self.msgtype is not None:
            self.announce(self.msgtype)
        self._subs = [node.session.declare_subscriber(k, callback) for k in self.keys]

    def announce(self, msgtype: str) -> None:
        """Declares the MS token for a type (safe to call from the service loop, once per type)."""
        with self._lock:
            if msgtype in self.tokens:
                return
            entity = self.node._endpoint("MS", self.topic, msgtype, self.qos)
            self.tokens[msgtype] = self.node.session.liveliness().declare_token(entity.token())

    def undeclare(self) -> None:
        for s in self._subs:
            s.undeclare()
        for t in self.tokens.values():
            t.undeclare()  # type: ignore[attr-defined]
        self.tokens.clear()


def graph(session: zenoh.Session, layout: Layout = DEFAULT_LAYOUT, timeout: float = 2.0) -> list[rmw.Entity]:
    """Every entity the ROS graph announces (liveliness tokens), publishers of zenoh-bridge-ros2dds
    included (as MP entities with node '@bridge'); malformed tokens are skipped and logged."""
    out: list[rmw.Entity] = []
    if layout.kind == "rmw_zenoh":
        for reply in session.liveliness().get(rmw.graph_key(layout.domain), timeout=timeout):
            if reply.ok is None:
                continue
            try:
                out.append(rmw.parse_token(str(reply.ok.key_expr)))
            except rmw.Ros2FormatError as exc:
                log.debug("skipped a liveliness token: %s", exc)
        return out
    prefix = rmw.strip_slashes(layout.namespace)
    for reply in session.liveliness().get(rmw.ROS2DDS_GRAPH_KEY, timeout=timeout):
        if reply.ok is None:
            continue
        parsed = rmw.parse_ros2dds_token(str(reply.ok.key_expr))
        if parsed is None:
            continue
        ke, typ = parsed
        if prefix and not ke.startswith(prefix + "/"):
            continue
        topic = "/" + (ke[len(prefix) + 1 :] if prefix else ke)
        out.append(rmw.Entity(0, "bridge", 0, 0, "MP", "/", "/", "@bridge", topic, typ, "", rmw.Qos()))
    return out


def topics(entities: list[rmw.Entity]) -> dict[str, set[str]]:
    """topic → the message types published on it (what `ros2 topic list -t` prints)."""
    out: dict[str, set[str]] = {}
    for e in entities:
        if e.kind == "MP" and e.topic and e.msgtype:
            out.setdefault(e.topic, set()).add(e.msgtype)
    return out

"""rmw_zenoh's wire format, so that a plain Zenoh session is a ROS 2 node (Humble, Jazzy and later).

Everything a ROS 2 node sees of another over rmw_zenoh_cpp, written from its design
(rmw_zenoh's docs/design.md; rmw_zenoh_cpp/src/detail/liveliness_utils.cpp, qos.cpp,
attachment_helpers.cpp), and tested byte for byte in tests/test_ros2_rmw.py:

- data key ``<domain>/<topic without the outer '/'>/<pkg>::msg::dds_::<Name>_/<type hash>``, the
  hash being ``RIHS01_<hex>`` on Jazzy and later and the literal ``TypeHashNotSupported`` on Humble
  (rmw_zenoh's humble branch, rmw_publisher_data.cpp and rmw_subscription_data.cpp: Humble has no
  type hashes); ``DISTRO_HASH_RULES`` is the one place that says which distribution does what.
  Nothing else differs between the branches on the wire: the same token layout, QoS field and
  33-byte attachment;
- liveliness tokens ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/
  <node>[/<topic>/<type>/<hash>/<qos>]`` with every '/' inside a field written '%' (kinds NN node,
  MP publisher, MS subscription, SS service, SC client) — what `ros2 node list` and
  `ros2 topic list` read;
- the QoS field ``<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:
  <liveliness>,<lease s>,<ns>``, each value left empty when it equals rmw_zenoh's default
  (reliable, volatile, keep-last 42, infinite durations, automatic liveliness);
- the 33-byte attachment every sample carries: int64 LE sequence number (from 1), int64 LE source
  timestamp [ns], the GID's length 16 as one byte, the 16-byte GID (xxh3-128 of the entity's
  liveliness key, low half first, as rmw_zenoh derives it). Subscribers drop samples without it.
- the payload: plain CDR (little endian) with its 4-byte encapsulation header ``00 01 00 00``.

zenoh-bridge-ros2dds (DDS robots bridged to Zenoh) uses the plain topic name as key (prefixed by the
bridge's namespace), raw CDR and no attachment: ``ros2dds_key``.
"""

from __future__ import annotations

import functools
import re
import struct
from dataclasses import dataclass

ADMIN_SPACE = "@ros2_lv"
KINDS = {"NN": "node", "MP": "publisher", "MS": "subscription", "SS": "service", "SC": "client"}
CDR_HEADER = b"\x00\x01\x00\x00"  # CDR_LE encapsulation, options 0
ATTACHMENT_SIZE = 33
GID_SIZE = 16
_ATTACHMENT = struct.Struct("<qqB")
HUMBLE_HASH = "TypeHashNotSupported"  # what Humble's rmw_zenoh puts in the hash field

#: ROS 2 distribution → what rmw_zenoh writes in the type-hash chunk of keys and tokens: "none" (the
#: literal HUMBLE_HASH) or "rihs01" (the RIHS01 hash of the type, compiled into every node). These are
#: the distributions rmw_zenoh_cpp is released for.
DISTRO_HASH_RULES = {"humble": "none", "jazzy": "rihs01", "kilted": "rihs01", "lyrical": "rihs01", "rolling": "rihs01"}
DISTROS = tuple(DISTRO_HASH_RULES)
DEFAULT_DISTRO = "jazzy"

# rmw's enums (rmw/types.h)
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
AUTOMATIC, MANUAL_BY_TOPIC = 1, 3
INFINITE = (9223372036, 854775807)  # RMW_DURATION_INFINITE (s, ns)
_VALID = {"reliability": (RELIABLE, BEST_EFFORT), "durability": (TRANSIENT_LOCAL, VOLATILE)}


class Ros2FormatError(ValueError):
    """A key, token, QoS string or attachment that does not follow rmw_zenoh's format."""


# ----------------------------------------------------------------------------------------------
# Names, types, hashes
# ----------------------------------------------------------------------------------------------


def mangle(name: str) -> str:
    """A name inside one liveliness-token chunk: every '/' becomes '%'."""
    return name.replace("/", "%")


def demangle(chunk: str) -> str:
    return chunk.replace("%", "/")


def strip_slashes(topic: str) -> str:
    """The topic in a data key: one leading and one trailing '/' removed (rmw's strip_slashes)."""
    if topic.startswith("/"):
        topic = topic[1:]
    if topic.endswith("/"):
        topic = topic[:-1]
    return topic


_TYPE = re.compile(r"^([A-Za-z0-9_]+)/(msg|srv|action)/([A-Za-z0-9_]+)$")
_DDS_TYPE = re.compile(r"^([A-Za-z0-9_]+)::(msg|srv|action)::dds_::([A-Za-z0-9_]+)_$")


def dds_type_name(msgtype: str) -> str:
    """'nav_msgs/msg/Odometry' → 'nav_msgs::msg::dds_::Odometry_' (the type chunk of keys and tokens)."""
    m = _TYPE.match(msgtype)
    if not m:
        raise Ros2FormatError(f"not a ROS 2 type name: {msgtype!r} (expected pkg/msg/Name)")
    return f"{m.group(1)}::{m.group(2)}::dds_::{m.group(3)}_"


def ros_type_name(dds: str) -> str:
    """'nav_msgs::msg::dds_::Odometry_' → 'nav_msgs/msg/Odometry'."""
    m = _DDS_TYPE.match(dds)
    if not m:
        raise Ros2FormatError(f"not a DDS type name: {dds!r} (expected pkg::msg::dds_::Name_)")
    return f"{m.group(1)}/{m.group(2)}/{m.group(3)}"


def check_distro(distro: str) -> str:
    """The distribution's name if rmw_zenoh has it; Ros2FormatError otherwise."""
    if distro not in DISTRO_HASH_RULES:
        raise Ros2FormatError(f"ROS 2 distribution {distro!r}: rmw_zenoh has {', '.join(DISTROS)}")
    return distro


@functools.lru_cache(maxsize=64)
def _rihs01(msgtype: str) -> str:
    from odomlearn.common.ros2.msgs import jazzy_typestore

    return jazzy_typestore().hash_rihs01(msgtype)


def type_hash(msgtype: str, distro: str = DEFAULT_DISTRO) -> str:
    """The type-hash chunk a node of this distribution puts in its keys and tokens: the RIHS01 hash it
    compiled in (Jazzy and later; the types odomlearn uses have the same definition, hence the same
    hash, in every one of them), or Humble's literal TypeHashNotSupported."""
    if DISTRO_HASH_RULES[check_distro(distro)] == "none":
        dds_type_name(msgtype)  # still a type name
        return HUMBLE_HASH
    return _rihs01(msgtype)


def topic_key(domain: int, topic: str, msgtype: str, hash_: str | None = None, distro: str = DEFAULT_DISTRO) -> str:
    """The Zenoh key a message of this topic is published on (hash_: this chunk as given)."""
    return f"{int(domain)}/{strip_slashes(topic)}/{dds_type_name(msgtype)}/{hash_ or type_hash(msgtype, distro)}"


def topic_key_any_hash(domain: int, topic: str, msgtype: str | None = None) -> str:
    """What our subscriptions declare: any type hash (Humble's or another distro's), any type if None.
    rmw_zenoh's own subscribers declare their exact key (topic_key) and so hear their distro only."""
    return f"{int(domain)}/{strip_slashes(topic)}/{dds_type_name(msgtype) if msgtype else '*'}/*"


def ros2dds_key(topic: str, namespace: str = "/") -> str:
    """zenoh-bridge-ros2dds: the topic without its leading '/', under the bridge's namespace."""
    topic = topic[1:] if topic.startswith("/") else topic
    if namespace in ("", "/"):
        return topic
    return f"{strip_slashes(namespace)}/{topic}"


def parse_topic_key(key: str, domain: int | None = None) -> tuple[int, str, str, str]:
    """(domain, '/topic', 'pkg/msg/Name', hash) of a data key."""
    parts = str(key).split("/")
    if len(parts) < 4:
        raise Ros2FormatError(f"not an rmw_zenoh data key: {key!r}")
    try:
        dom = int(parts[0])
    except ValueError:
        raise Ros2FormatError(f"not an rmw_zenoh data key (domain {parts[0]!r}): {key!r}") from None
    if domain is not None and dom != domain:
        raise Ros2FormatError(f"data key of domain {dom}, not {domain}: {key!r}")
    return dom, "/" + "/".join(parts[1:-2]), ros_type_name(parts[-2]), parts[-1]


# ----------------------------------------------------------------------------------------------
# QoS
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Qos:
    """A ROS 2 QoS profile (rmw values); the defaults are rmw_zenoh's."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 42
    deadline: tuple[int, int] = INFINITE
    lifespan: tuple[int, int] = INFINITE
    liveliness: int = AUTOMATIC
    lease: tuple[int, int] = INFINITE

    def keyexpr(self) -> str:
        """The QoS field of a liveliness token (rmw_zenoh's qos_to_keyexpr)."""
        d = Qos()

        def v(x, default) -> str:
            return "" if x == default else str(x)

        return (
            f"{v(self.reliability, d.reliability)}:{v(self.durability, d.durability)}:"
            f"{v(self.history, d.history)},{v(self.depth, d.depth)}:"
            f"{v(self.deadline[0], d.deadline[0])},{v(self.deadline[1], d.deadline[1])}:"
            f"{v(self.lifespan[0], d.lifespan[0])},{v(self.lifespan[1], d.lifespan[1])}:"
            f"{v(self.liveliness, d.liveliness)},{v(self.lease[0], d.lease[0])},{v(self.lease[1], d.lease[1])}"
        )

    @classmethod
    def parse(cls, text: str) -> Qos:
        """keyexpr_to_qos: empty fields are defaults; values rmw_zenoh rejects raise Ros2FormatError."""
        parts = text.split(":")
        if len(parts) != 6:
            raise Ros2FormatError(f"QoS {text!r}: expected 6 ':'-separated fields")
        hist, dl, ls, lv = (p.split(",") for p in parts[2:])
        if len(hist) != 2 or len(dl) != 2 or len(ls) != 2 or len(lv) != 3:
            raise Ros2FormatError(f"QoS {text!r}: wrong number of ','-separated values")
        d = cls()

        def num(s: str, default: int) -> int:
            if s == "":
                return default
            if not s.isdigit():
                raise Ros2FormatError(f"QoS {text!r}: {s!r} is not a number")
            return int(s)

        q = cls(
            reliability=num(parts[0], d.reliability),
            durability=num(parts[1], d.durability),
            history=num(hist[0], d.history),
            depth=num(hist[1], d.depth),
            deadline=(num(dl[0], d.deadline[0]), num(dl[1], d.deadline[1])),
            lifespan=(num(ls[0], d.lifespan[0]), num(ls[1], d.lifespan[1])),
            liveliness=num(lv[0], d.liveliness),
            lease=(num(lv[1], d.lease[0]), num(lv[2], d.lease[1])),
        )
        for name, ok in _VALID.items():
            if getattr(q, name) not in ok:
                raise Ros2FormatError(f"QoS {text!r}: {name} {getattr(q, name)} is not one rmw_zenoh accepts")
        if q.history not in (KEEP_LAST, KEEP_ALL):
            raise Ros2FormatError(f"QoS {text!r}: history {q.history} is not one rmw_zenoh accepts")
        return q


#: What our publishers offer: reliable, volatile, keep-last 10 (rclcpp's default profile).
PUBLISHER_QOS = Qos(depth=10)
#: What our sensor subscriptions ask for: rclcpp's SensorDataQoS (best effort, keep-last 5).
SENSOR_QOS = Qos(reliability=BEST_EFFORT, depth=5)
#: /tf: reliable, keep-last 100 (tf2_ros's TransformBroadcaster).
TF_QOS = Qos(depth=100)


# ----------------------------------------------------------------------------------------------
# Liveliness tokens
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Entity:
    """One entity of the ROS graph, as its liveliness token says."""

    domain: int
    zid: str
    node_id: int
    entity_id: int
    kind: str  # NN, MP, MS, SS, SC
    enclave: str
    namespace: str
    node: str
    topic: str | None = None
    msgtype: str | None = None  # pkg/msg/Name
    type_hash: str | None = None
    qos: Qos | None = None

    def token(self) -> str:
        """The liveliness key expression (rmw_zenoh's Entity constructor)."""
        parts = [
            ADMIN_SPACE,
            str(self.domain),
            self.zid,
            str(self.node_id),
            str(self.entity_id),
            self.kind,
            mangle(self.enclave),
            mangle(self.namespace),
            mangle(self.node),
        ]
        if self.kind != "NN":
            if self.topic is None or self.msgtype is None or self.qos is None:
                raise Ros2FormatError(f"a {KINDS[self.kind]} token needs topic, type and QoS")
            parts += [mangle(self.topic), dds_type_name(self.msgtype), self.type_hash or type_hash(self.msgtype)]
            parts.append(self.qos.keyexpr())
        if any(p == "" for p in parts):
            raise Ros2FormatError(f"empty field in liveliness token {'/'.join(parts)!r}")
        return "/".join(parts)

    def gid(self) -> bytes:
        """rmw_zenoh's GID: xxh3-128 of the token, its low 64 bits then its high 64 bits (little endian)."""
        import xxhash

        return xxhash.xxh3_128_intdigest(self.token().encode()).to_bytes(GID_SIZE, "little")

    @property
    def fqn(self) -> str:
        """The node's fully qualified name, as `ros2 node list` prints it."""
        return (self.namespace.rstrip("/") + "/" + self.node) if self.namespace != "/" else "/" + self.node


def parse_token(key: str) -> Entity:
    """An Entity from a liveliness key expression (rmw_zenoh's Entity::make); Ros2FormatError if it
    is not one rmw_zenoh would accept."""
    parts = str(key).split("/")
    if len(parts) < 9 or parts[0] != ADMIN_SPACE:
        raise Ros2FormatError(f"not an rmw_zenoh liveliness token: {key!r}")
    if any(p == "" for p in parts):
        raise Ros2FormatError(f"liveliness token with an empty field: {key!r}")
    kind = parts[5]
    if kind not in KINDS:
        raise Ros2FormatError(f"liveliness token of unknown kind {kind!r}: {key!r}")
    try:
        domain, nid, eid = int(parts[1]), int(parts[3]), int(parts[4])
    except ValueError:
        raise Ros2FormatError(f"liveliness token with a non-numeric id: {key!r}") from None
    node = (domain, parts[2], nid, eid, kind, demangle(parts[6]), demangle(parts[7]), demangle(parts[8]))
    if kind == "NN":
        if len(parts) != 9:
            raise Ros2FormatError(f"node token with extra fields: {key!r}")
        return Entity(*node)
    if len(parts) != 13:
        raise Ros2FormatError(f"{KINDS[kind]} token needs 13 fields, has {len(parts)}: {key!r}")
    return Entity(
        *node,
        topic=demangle(parts[9]),
        msgtype=ros_type_name(parts[10]),
        type_hash=parts[11],
        qos=Qos.parse(parts[12]),
    )


def graph_key(domain: int) -> str:
    """Every liveliness token of a domain (what rmw_zenoh's graph cache subscribes to)."""
    return f"{ADMIN_SPACE}/{int(domain)}/**"


# zenoh-bridge-ros2dds announces the DDS entities it routes as "@/<zid>/@ros2_lv/MP/<key>/<type>/<qos>"
# with '/' inside a field written '§' (zenoh-plugin-ros2dds liveliness_mgt.rs).
ROS2DDS_GRAPH_KEY = "@/*/@ros2_lv/MP/**"


def parse_ros2dds_token(key: str) -> tuple[str, str] | None:
    """(zenoh key, 'pkg/msg/Name') of a zenoh-bridge-ros2dds publisher token, or None."""
    parts = str(key).split("/")
    if len(parts) < 7 or parts[0] != "@" or parts[2] != "@ros2_lv" or parts[3] != "MP":
        return None
    ke, typ = parts[4].replace("§", "/"), parts[5].replace("§", "/")
    return (ke, typ) if _TYPE.match(typ) else None


# ----------------------------------------------------------------------------------------------
# Attachment
# ----------------------------------------------------------------------------------------------


def attachment(seq: int, stamp_ns: int, gid: bytes) -> bytes:
    """The 33 bytes rmw_zenoh puts on every sample."""
    if len(gid) != GID_SIZE:
        raise Ros2FormatError(f"GID must be {GID_SIZE} bytes, got {len(gid)}")
    return _ATTACHMENT.pack(seq, stamp_ns, GID_SIZE) + gid


@dataclass(frozen=True)
class Attachment:
    seq: int
    stamp_ns: int
    gid: bytes


def parse_attachment(data: bytes | None) -> Attachment:
    """The attachment of a received sample; Ros2FormatError when missing or malformed (a ROS
    subscriber drops such samples: 'Unable to obtain attachment')."""
    if data is None:
        raise Ros2FormatError("sample without attachment")
    if len(data) != ATTACHMENT_SIZE:
        raise Ros2FormatError(f"attachment of {len(data)} bytes, expected {ATTACHMENT_SIZE}")
    seq, stamp, n = _ATTACHMENT.unpack_from(data)
    if n != GID_SIZE:
        raise Ros2FormatError(f"attachment GID length {n}, expected {GID_SIZE}")
    if seq < 1:
        raise Ros2FormatError(f"attachment sequence number {seq} (they start at 1)")
    return Attachment(seq, stamp, bytes(data[_ATTACHMENT.size :]))


def check_cdr(payload: bytes) -> None:
    if len(payload) < 4 or payload[:2] not in (b"\x00\x01", b"\x00\x00") or payload[2:4] != b"\x00\x00":
        raise Ros2FormatError(f"not a CDR payload (header {bytes(payload[:4]).hex() or 'empty'})")

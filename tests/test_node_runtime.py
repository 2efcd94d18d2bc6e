"""Unit tests of the node runtime every service shares (common/runtime/node.py): the order check
(SequenceGuard) and the validating subscriber callback (Inbox). No router: an in-process peer session
delivers real Zenoh samples to its own subscribers."""

from __future__ import annotations

import math

import msgpack
import pytest
import zenoh

from odomlearn.common.runtime.node import Counters, Inbox, SequenceGuard
from odomlearn.common.wire import codec
from odomlearn.common.wire.messages import FusedSample, Odometry
from tests.conftest import make_fused, make_odom, wait_for

# ---------------------------------------------------------------------------------------------
# SequenceGuard: one stream's order check
# ---------------------------------------------------------------------------------------------

S = 7  # the stream id of the cases below unless a case says otherwise
MS = 1_000_000


def feed(guard: SequenceGuard, msgs: list[tuple]) -> list[bool]:
    """accept() for each (stream, seq, stamp[, arrival s]) in turn; a message without an arrival time
    arrives at its stamp (a stream received in real time)."""
    return [guard.accept(m[0], m[1], m[2], m[3] if len(m) > 3 else m[2] * 1e-9) for m in msgs]


# (case, messages as (stream, seq, stamp[, arrival]), accepted?, counters afterwards). One row per
# rule, so a change of the rules changes or adds rows, not code. Jumps are judged against the time
# between arrivals (SequenceGuard docstring); without liveliness a new stream needs the old one silent.
CASES = [
    ("first message", [(S, 5, 200 * MS)], [True], {}),
    ("in order", [(S, 0, 0), (S, 1, 40 * MS), (S, 2, 80 * MS)], [True, True, True], {}),
    (
        "duplicate",
        [(S, 0, 0), (S, 1, 40 * MS), (S, 1, 40 * MS)],
        [True, True, False],
        {"rejected:out_of_order": 1},
    ),
    (
        "older seq, newer stamp",
        [(S, 0, 0), (S, 2, 80 * MS), (S, 1, 120 * MS)],
        [True, True, False],
        {"rejected:out_of_order": 1, "gaps": 1, "missing": 1},
    ),
    (
        "newer seq, same stamp",
        [(S, 0, 0), (S, 1, 40 * MS), (S, 2, 40 * MS)],
        [True, True, False],
        {"rejected:out_of_order": 1},
    ),
    (
        "newer seq, older stamp",
        [(S, 0, 0), (S, 1, 40 * MS), (S, 2, 39 * MS)],
        [True, True, False],
        {"rejected:out_of_order": 1},
    ),
    (
        "a rejected message does not move the sequence on",
        [(S, 0, 40 * MS), (S, 5, 40 * MS), (S, 1, 80 * MS), (S, 2, 120 * MS)],
        [True, False, True, True],
        {"rejected:out_of_order": 1},
    ),
    ("one gap", [(S, 0, 0), (S, 4, 160 * MS)], [True, True], {"gaps": 1, "missing": 3}),
    (
        "gaps add up",
        [(S, 0, 0), (S, 2, 80 * MS), (S, 3, 120 * MS), (S, 10, 400 * MS)],
        [True, True, True, True],
        {"gaps": 2, "missing": 1 + 6},
    ),
    (
        "a new stream id starts a new sequence once the old one is silent",
        [(S, 100, 4000 * MS, 0.0), (S + 1, 0, 0, 1.5), (S + 1, 1, 40 * MS, 1.54), (S + 1, 1, 40 * MS, 1.58)],
        [True, True, True, False],
        {"stream_restarts": 1, "rejected:out_of_order": 1},
    ),
    (
        "no gap is counted across streams",
        [(S, 0, 0, 0.0), (S + 1, 50, 2000 * MS, 1.5), (S + 1, 51, 2040 * MS, 1.54)],
        [True, True, True],
        {"stream_restarts": 1},
    ),
    (
        "a new stream id while the current one talks is foreign",
        [(S, 0, 0, 0.0), (S + 1, 0, 0, 0.04), (S, 1, 40 * MS, 0.04)],
        [True, False, True],
        {"rejected:foreign_stream": 1},
    ),
    (
        "hijack: seq + 10⁹ does not freeze the stream",
        [(S, 0, 0, 0.0), (S, 10**9, 10**9 * 40 * MS, 0.04), (S, 1, 40 * MS, 0.04)],
        [True, False, True],
        {"rejected:jump": 1},
    ),
    (
        "hijack: stamp 2⁶³−1 does not freeze the stream",
        [(S, 0, 0, 0.0), (S, 1, 2**63 - 1, 0.04), (S, 1, 40 * MS, 0.04)],
        [True, False, True],
        {"rejected:jump": 1},
    ),
    (
        "a gap larger than the time since the last sample allows",
        [(S, 0, 0, 0.0), (S, 100, 4000 * MS, 0.04)],
        [True, False],
        {"rejected:jump": 1},
    ),
    (
        "a long outage allows a long gap",
        [(S, 0, 0, 0.0), (S, 100, 4000 * MS, 4.0)],
        [True, True],
        {"gaps": 1, "missing": 99},
    ),
    (
        "stamp and seq disagree",
        [(S, 0, 0, 0.0), (S, 2, 800 * MS, 0.8)],
        [True, False],
        {"rejected:jump": 1},
    ),
]


@pytest.mark.parametrize(("msgs", "accepted", "counts"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_sequence_guard(msgs, accepted, counts):
    counters = Counters()
    guard = SequenceGuard(counters)
    assert feed(guard, msgs) == accepted
    assert counters.snapshot() == counts


def test_sequence_guard_remembers_the_last_accepted_message():
    guard = SequenceGuard(Counters())
    assert (guard.stream, guard.seq) == (None, -1)  # what the metrics status reports before any sample
    feed(guard, [(S, 0, 0), (S, 3, 120 * MS), (S, 2, 200 * MS)])
    assert (guard.stream, guard.seq, guard.stamp) == (S, 3, 120 * MS)


def test_sequence_guard_counter_names_carry_the_prefix():
    counters = Counters()
    guard = SequenceGuard(counters, "fused:")
    feed(guard, [(S, 0, 0), (S, 0, 0), (S, 2, 80 * MS), (S + 1, 0, 0, 2.0)])
    assert counters.snapshot() == {
        "fused:rejected:out_of_order": 1,
        "fused:gaps": 1,
        "fused:missing": 1,
        "fused:stream_restarts": 1,
    }


# ---------------------------------------------------------------------------------------------
# Inbox: real Zenoh samples, put on a peer session, arrive at its own subscriber
# ---------------------------------------------------------------------------------------------

KEY = "odomlearn/jackal/sensors/fused"
ENC = codec.encoding_for(FusedSample)


class Wire:
    """An Inbox subscribed on a peer session, and puts that reach it as real zenoh Samples."""

    def __init__(self, session: zenoh.Session, inbox: Inbox) -> None:
        self.session, self.inbox = session, inbox
        self.sub = session.declare_subscriber(KEY, inbox)
        self.sent = 0

    def put(self, payload: bytes, encoding: str | None = ENC) -> None:
        self.session.put(KEY, payload, encoding=None if encoding is None else zenoh.Encoding(encoding))
        self.sent += 1

    def counted(self) -> dict[str, int]:
        """The inbox's counters once every sample put so far has been counted (PUT samples count once each)."""
        return wait_for(
            lambda: (c := self.inbox.counters.snapshot()) and sum(c.values()) == self.sent and c,
            5,
            what=f"{self.sent} samples counted",
        )


def test_inbox_accepts_a_valid_sample_as_the_same_message(peer):
    wire = Wire(peer, Inbox(FusedSample, Counters(), robot="jackal"))
    msg = make_fused(seq=11)
    wire.put(codec.encode(msg))
    assert wire.counted() == {"FusedSample:accepted": 1}  # the name defaults to the schema
    assert wire.inbox.drain() == [msg]
    assert wire.inbox.get(timeout=0.01) is None and wire.inbox.drain() == []


def pack(d: dict) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


GOOD = make_fused().model_dump()
# (case, payload, encoding put with, reason counted)
BAD = [
    ("not msgpack", b"\xc1\xc1 not msgpack", ENC, "not_msgpack"),
    ("msgpack ext type", msgpack.packb(msgpack.ExtType(1, b"x")), ENC, "not_msgpack"),
    ("an array, not a map", pack([1.0] * 14), ENC, "not_a_map"),
    ("NaN", pack({**GOOD, "wz": math.nan}), ENC, "invalid"),
    ("infinity", pack({**GOOD, "v_l": math.inf}), ENC, "invalid"),
    ("beyond physical bounds", pack({**GOOD, "ax": 1e6}), ENC, "invalid"),
    ("missing field", pack({k: v for k, v in GOOD.items() if k != "seq"}), ENC, "invalid"),
    ("unknown field", pack({**GOOD, "extra": 1}), ENC, "invalid"),
    ("robot is not a key chunk", pack({**GOOD, "robot": "a/*"}), ENC, "invalid"),
    ("another schema", codec.encode(make_fused()), codec.encoding_for(Odometry), "wrong_schema"),
    ("another version", codec.encode(make_fused()), "application/msgpack;FusedSample/v2", "wrong_schema"),
    ("no encoding", codec.encode(make_fused()), None, "wrong_schema"),
    ("too large", b"\x00" * (FusedSample.MAX_BYTES + 1), ENC, "too_large"),
]


@pytest.mark.parametrize(("payload", "encoding", "reason"), [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_inbox_rejects_and_counts_by_reason(peer, payload, encoding, reason):
    wire = Wire(peer, Inbox(FusedSample, Counters(), name="fused", robot="jackal"))
    wire.put(payload, encoding)
    wire.put(codec.encode(make_fused()))  # the stream goes on after a bad sample
    assert wire.counted() == {f"fused:rejected:{reason}": 1, "fused:accepted": 1}
    assert wire.inbox.drain() == [make_fused()]


def test_inbox_rejects_another_robot_unless_it_takes_any(peer):
    strict = Wire(peer, Inbox(FusedSample, Counters(), name="fused", robot="jackal"))
    anyone = Inbox(FusedSample, Counters(), name="fused", robot=None)
    peer.declare_subscriber(KEY, anyone)
    strict.put(codec.encode(make_fused(robot="husky")))
    strict.put(codec.encode(make_fused(robot="jackal")))
    assert strict.counted() == {"fused:rejected:wrong_robot": 1, "fused:accepted": 1}
    assert [m.robot for m in strict.inbox.drain()] == ["jackal"]
    wait_for(lambda: anyone.counters.snapshot() == {"fused:accepted": 2}, 5, what="both accepted")
    assert [m.robot for m in anyone.drain()] == ["husky", "jackal"]


def test_inbox_full_queue_counts_and_keeps_the_oldest(peer):
    """The default policy (fifo, the trainer's): past maxsize the arriving message is shed, counted."""
    wire = Wire(peer, Inbox(FusedSample, Counters(), name="fused", maxsize=2))
    for seq in range(5):
        wire.put(codec.encode(make_fused(seq=seq, stamp=seq + 1)))
    wait_for(lambda: wire.inbox.counters.snapshot().get("fused:accepted") == 5, 5, what="5 counted")
    assert wire.inbox.counters.snapshot() == {"fused:accepted": 5, "fused:shed": 3}
    assert [m.seq for m in wire.inbox.drain()] == [0, 1]
    wire.put(codec.encode(make_fused(seq=9, stamp=10)))  # room again once drained
    wait_for(lambda: wire.inbox.counters.snapshot()["fused:accepted"] == 6, 5, what="accepted again")
    assert [m.seq for m in wire.inbox.drain()] == [9]


def test_inbox_ignores_deletes(peer):
    inbox = Inbox(FusedSample, Counters())
    peer.declare_subscriber(KEY, inbox)
    peer.delete(KEY)
    peer.put(KEY, codec.encode(make_fused()), encoding=zenoh.Encoding(ENC))  # a sentinel after the delete
    wait_for(lambda: inbox.counters.snapshot(), 5, what="the sentinel")
    assert inbox.counters.snapshot() == {"FusedSample:accepted": 1}
    assert len(inbox.drain()) == 1


def test_inbox_drain_respects_its_limit(peer):
    wire = Wire(peer, Inbox(Odometry, Counters(), name="odom"))
    for seq in range(5):
        wire.put(codec.encode(make_odom(seq=seq)), codec.encoding_for(Odometry))
    wire.counted()
    assert [m.seq for m in wire.inbox.drain(limit=3)] == [0, 1, 2]
    assert [m.seq for m in wire.inbox.drain()] == [3, 4]


class _Broken:
    """A sample whose payload raises: the callback must count it, never let it escape into Zenoh."""

    kind = zenoh.SampleKind.PUT
    encoding = ENC

    class payload:  # noqa: N801 (mimics zenoh.Sample.payload)
        @staticmethod
        def to_bytes() -> bytes:
            raise RuntimeError("boom")


def test_inbox_counts_unexpected_errors_instead_of_raising():
    inbox = Inbox(FusedSample, Counters(), name="fused")
    inbox(_Broken())  # type: ignore[arg-type]
    assert inbox.counters.snapshot() == {"fused:rejected:error": 1}
    assert inbox.drain() == []


# ---------------------------------------------------------------------------------------------
# Queries (common/runtime/client.py): a queryable that never answers costs nothing
# ---------------------------------------------------------------------------------------------


def test_queries_take_the_first_answer_past_silent_and_complete_queryables(peer):
    """100 queryables that keep every query and never answer, declared complete (with Zenoh's default
    target they would take the query alone, with its default consolidation hold every reply until
    they finish): the real service's answer still comes, and the query is cancelled once it has."""
    from odomlearn.common.runtime.client import query_status, replies
    from odomlearn.common.wire.keys import Keys

    keys = Keys(robot="q")
    held: list = []
    silent = [peer.declare_queryable(keys.status("*"), held.append, complete=True) for _ in range(100)]
    real = peer.declare_queryable(
        keys.status("trainer"), lambda q: q.reply(keys.status("trainer"), msgpack.packb({"counters": {"a": 1}}))
    )
    assert query_status(peer, keys, "trainer", timeout=30.0) == {"counters": {"a": 1}}
    wait_for(lambda: len(held) == 100, 10, what="every silent one asked too (none answered)")
    first = next(replies(peer, keys.status("trainer"), timeout=30.0))
    assert msgpack.unpackb(first.payload.to_bytes()) == {"counters": {"a": 1}}
    for q in (*silent, real):
        q.undeclare()

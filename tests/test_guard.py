"""SequenceGuard beyond the table of tests/test_node_runtime.py: allowances that follow the observed
rate, admission by liveliness, adopting a real jump; and the Inbox's bounded buffers (fifo for the
trainer, newest-first for inference) with the guard applied in the loop."""

from __future__ import annotations

import time

import zenoh

from odomlearn.common.runtime import zconf
from odomlearn.common.runtime.node import Counters, Inbox, SequenceGuard, StreamLiveness, new_stream_id
from odomlearn.common.wire import codec
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import FusedSample
from tests.conftest import wait_for

P = 40_000_000  # ns per sample


class FakeLiveness:
    """StreamLiveness with the set of stream ids whose token is alive set by the test."""

    def __init__(self, *alive: int) -> None:
        self.ids = set(alive)

    def alive(self, stream: int) -> bool:
        return stream in self.ids

    def streams(self) -> set[int]:
        return set(self.ids)


def feed(guard: SequenceGuard, stream: int, seqs, t0: float = 0.0, dt: float = 0.04, stamp0: int = 0) -> list[bool]:
    """Samples of one stream at the nominal rate: seq s has stamp stamp0 + s·P and arrives at t0 + i·dt."""
    return [guard.accept(stream, s, stamp0 + s * P, t0 + i * dt) for i, s in enumerate(seqs)]


def test_gap_allowed_by_elapsed_wall_time():
    """A router outage: 2 s without samples at 1×, then the stream continues ~50 samples later."""
    g = SequenceGuard(Counters())
    feed(g, 1, range(100))
    assert g.accept(1, 150, 150 * P, 3.96 + 2.0)
    # At 50× the observed rate scales the allowance: a 0.5 s outage loses ~625 samples.
    g = SequenceGuard(Counters())
    assert all(feed(g, 2, range(5000), dt=0.04 / 50))
    assert g.accept(2, 5000 + 625, (5000 + 625) * P, 5000 * 0.04 / 50 + 0.5)


def test_new_stream_needs_the_old_one_gone():
    c = Counters()
    live = FakeLiveness(1)
    g = SequenceGuard(c, "f:", liveness=live)
    assert not g.accept(9, 0, 0, 0.0)  # no token: not even a first stream
    assert all(feed(g, 1, range(50)))
    # A stranger's new stream ids (with or without a token) while the real bridge is alive.
    live.ids.add(2)
    assert not any(g.accept(s, 0, 0, 2.0) for s in (2, 3, 4))
    assert c.snapshot()["f:rejected:foreign_stream"] == 3 and g.stream == 1
    assert all(feed(g, 1, range(50, 60), t0=2.0))
    # The real bridge restarts: its old token is gone, the new one exists.
    live.ids = {5}
    assert g.accept(5, 0, 10**18, 3.0) and c.snapshot()["f:stream_restarts"] == 1


def test_without_a_key_no_stream_is_adopted_while_another_has_a_token():
    """No stream key: nothing on the wire tells the bridge's stream from an attacker's own one with its
    own token. A restarted service (a fresh guard) adopts neither while both have a token, instead of
    whichever it saw first; once the attacker's token is gone the bridge's stream is adopted. A bridge
    restarting while a stranger's token is alive waits the same way (fail closed, counted, warned)."""
    c = Counters()
    live = FakeLiveness(1, 2)  # 1: the bridge's stream, 2: the attacker's, with its own token
    g = SequenceGuard(c, "f:", liveness=live)
    assert not any(g.accept(s, i, i * P, 0.04 * i) for i in range(5) for s in (2, 1))
    assert c.snapshot()["f:rejected:ambiguous_stream"] == 10 and g.stream is None
    live.ids = {1}
    assert all(feed(g, 1, range(5, 50), t0=0.2)) and g.stream == 1
    # A running guard keeps its stream: the attacker's token changes nothing for it.
    live.ids = {1, 2}
    assert not g.accept(2, 60, 60 * P, 2.0) and c.snapshot()["f:rejected:foreign_stream"] == 1
    assert all(feed(g, 1, range(50, 60), t0=2.0))
    # The bridge restarts (1 gone, 3 new) while the attacker's token is alive: neither is adopted...
    live.ids = {2, 3}
    assert not g.accept(3, 0, 0, 3.0) and not g.accept(2, 61, 61 * P, 3.0) and g.stream == 1
    # ...until only the bridge's is left.
    live.ids = {3}
    assert g.accept(3, 1, P, 3.1) and c.snapshot()["f:stream_restarts"] == 1


def test_with_a_key_only_order_is_judged():
    """Authenticated messages (their MAC verified) were made by the run's own publisher: a forward jump
    far beyond the wall-time allowance is a gap, accepted at once, and a replay of older samples of the
    stream trailing behind it is out of order, however long it goes on."""
    c = Counters()
    g = SequenceGuard(c, "f:", liveness=FakeLiveness(10), authenticated=True)
    assert all(feed(g, 10, range(100)))
    assert g.accept(10, 10_000, 10_000 * P, 4.0) and c.snapshot()["f:missing"] == 10_000 - 99 - 1
    assert not any(g.accept(10, 100 + i, (100 + i) * P, 4.0 + 0.04 * i) for i in range(50))
    assert c.snapshot()["f:rejected:out_of_order"] == 50
    assert not g.accept(10, 10_001, 10_001 * P + 10**9, 6.0)  # a stamp that does not fit its seq: still refused
    assert c.snapshot()["f:rejected:jump"] == 1


def test_with_a_key_the_newest_stream_wins():
    """A restarted service that first sees an old stream of the run replayed (its token re-declared by
    someone) moves to the live bridge's stream as soon as it sees it: stream ids grow with the bridge's
    start time. The old stream never comes back while the newer one has a token."""
    old = new_stream_id()
    time.sleep(0.002)  # a later start, a higher id
    new = new_stream_id()
    assert new > old
    c = Counters()
    live = FakeLiveness(old, new)
    g = SequenceGuard(c, "f:", liveness=live, authenticated=True)
    assert g.accept(old, 0, 0, 0.0)  # the replay came first
    assert g.accept(new, 500, 500 * P, 0.01) and g.stream == new
    for i in range(1, 50):  # both go on: the replay is refused, the bridge's stream accepted
        assert not g.accept(old, i, i * P, 0.04 * i) and g.accept(new, 500 + i, (500 + i) * P, 0.04 * i + 0.01)
    assert c.snapshot()["f:rejected:foreign_stream"] == 49 and c.snapshot()["f:stream_restarts"] == 1
    # A restarted bridge whose clock went back (an older id) still takes over once the current is gone.
    live.ids = {old}
    assert g.accept(old, 60, 60 * P, 2.5) and g.stream == old


def test_new_stream_without_liveliness_needs_silence():
    g = SequenceGuard(Counters(), takeover_after=1.0)
    feed(g, 1, range(50))
    assert not g.accept(2, 0, 0, 50 * 0.04)  # the old one is talking
    assert g.accept(2, 0, 0, 49 * 0.04 + 1.5)  # silent for more than a second


def test_a_real_jump_is_adopted_once_the_old_line_is_silent():
    """A recording gap replayed as fast as possible: the new line is consistent and the old one is gone."""
    c = Counters()
    g = SequenceGuard(c, "f:", resync_after=25, resync_quiet=0.5)
    feed(g, 1, range(100), dt=0.001)
    jumped = [g.accept(1, 10**6 + i, (10**6 + i) * P, 0.1 + 0.001 * i) for i in range(30)]
    assert not any(jumped)  # too soon: could be a hijack burst
    later = [g.accept(1, 10**6 + 30 + i, (10**6 + 30 + i) * P, 0.7 + 0.001 * i) for i in range(30)]
    assert any(later) and c.snapshot()["f:resyncs"] == 1
    # ...but a burst while the real line keeps talking never takes over.
    g = SequenceGuard(Counters())
    for i in range(200):
        g.accept(1, i, i * P, i * 0.04)
        g.accept(1, 10**6 + i, (10**6 + i) * P, i * 0.04 + 0.001)
    assert g.seq == 199


def sample(seq: int, stream: int = 1) -> FusedSample:
    return FusedSample.from_row("r", stream, seq, seq * P, [0.1] * 4 + [9.8, 0, 0, 0], None)


class Put:
    """A stand-in for a zenoh.Sample (the callback reads kind, payload, encoding)."""

    def __init__(self, msg) -> None:
        self.kind = zenoh.SampleKind.PUT
        self.payload = zenoh.ZBytes(codec.encode(msg))
        self.encoding = codec.encoding_for(type(msg))


def test_inbox_fifo_sheds_the_newest_and_counts():
    c = Counters()
    box = Inbox(FusedSample, c, "fused", maxsize=5)
    for i in range(8):
        box(Put(sample(i)))
    assert [m.seq for m in box.drain()] == [0, 1, 2, 3, 4]
    assert c.snapshot()["fused:shed"] == 3 and c.snapshot()["fused:accepted"] == 8


def test_inbox_newest_sheds_the_oldest_and_the_stale():
    c = Counters()
    box = Inbox(FusedSample, c, "fused", maxsize=5, policy="newest", max_age=60.0)
    for i in range(8):
        box(Put(sample(i)))
    assert [m.seq for m in box.drain()] == [3, 4, 5, 6, 7]
    box = Inbox(FusedSample, c, "late", maxsize=100, policy="newest", max_age=0.0)
    box(Put(sample(0)))
    assert box.drain() == [] and c.snapshot()["late:shed"] == 1


def test_inbox_guard_and_size_check():
    c = Counters()
    box = Inbox(FusedSample, c, "fused", guard=SequenceGuard(c, "fused:"))
    for i in (0, 1, 1, 2, 10**9):
        box(Put(sample(i)))
    assert [m.seq for m in box.drain()] == [0, 1, 2]

    class Big:
        kind = zenoh.SampleKind.PUT
        payload = zenoh.ZBytes(b"\0" * (FusedSample.MAX_BYTES + 1))
        encoding = codec.encoding_for(FusedSample)

    box(Big())
    assert c.snapshot()["fused:rejected:too_large"] == 1


def test_stream_liveness_through_a_router(router):
    """The bridge's stream token makes a stream admissible; its undeclare makes room for the next."""
    keys = Keys(robot="live")
    with (
        zenoh.open(zconf.config("client", connect=[router])) as a,
        zenoh.open(zconf.config("client", connect=[router])) as b,
    ):
        live = StreamLiveness(b, keys, refresh=0.0)
        assert not live.alive(11)
        tok = a.liveliness().declare_token(keys.stream_alive(11))
        wait_for(lambda: live.alive(11), 5, what="the stream token")
        tok.undeclare()
        wait_for(lambda: not live.alive(11), 5, what="the token gone")


def test_a_gap_below_the_ceiling_is_not_a_jump():
    """Odometry computed from samples: when its producer sheds 300 samples under load, the next
    odometry arrives a few ms after the last one; the sample stream (the ceiling) says those seqs
    exist, so it is a gap. A seq above the ceiling is still a jump."""
    c = Counters()
    g = SequenceGuard(c, "o:", ceiling=lambda: 450)
    assert all(feed(g, 1, range(100), dt=0.001))
    assert g.accept(1, 400, 400 * P, 0.1) and c.snapshot()["o:missing"] == 300
    assert not g.accept(1, 10**6, 10**6 * P, 0.101) and c.snapshot()["o:rejected:jump"] == 1
    # Without a ceiling, the same gap that soon after the last message is judged by wall time: a jump.
    g = SequenceGuard(Counters())
    feed(g, 1, range(100), dt=0.001)
    assert not g.accept(1, 400, 400 * P, 0.1)


def test_shed_messages_advance_the_guard():
    """Samples the inbox sheds for waiting too long still pass the order check, so the next delivered
    sample continues the line: no gap, no jump, only the shed count."""
    c = Counters()
    box = Inbox(FusedSample, c, "fused", maxsize=1000, policy="newest", max_age=0.5, guard=SequenceGuard(c, "fused:"))
    for i in range(10):
        box.put(sample(i))
    assert [m.seq for m in box.drain()] == list(range(10))
    now = time.monotonic()
    for i in range(10, 210):
        box.put(sample(i), at=now - 10.0 + 0.001 * i)  # a backlog that waited far more than max_age
    for i in range(210, 220):
        box.put(sample(i), at=now - 10.0 + 0.001 * i + 9.9)  # fresh: the last 0.1 s
    assert [m.seq for m in box.drain()] == list(range(210, 220))
    counts = c.snapshot()
    assert counts["fused:shed"] == 200 and "fused:gaps" not in counts and "fused:rejected:jump" not in counts

"""Building blocks every service loop uses: stop handling, rejection counters, validated inboxes.

Zenoh callbacks run on Zenoh's threads: they only decode, validate and enqueue (no Zenoh calls,
no training, no exceptions escaping). Each service's own loop drains its inboxes.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import secrets
import threading
import time
from collections.abc import Callable
from typing import Generic, Protocol, TypeVar

import pydantic
import zenoh

from odomlearn.common.wire import codec
from odomlearn.common.wire.channels import RATE_HZ
from odomlearn.common.wire.keys import QOS
from odomlearn.common.wire.messages import Message
from odomlearn.common.wire.streamkey import StreamKey

log = logging.getLogger(__name__)
M = TypeVar("M", bound=Message)


class Counters:
    """Thread-safe named counters (accepted, rejected:<reason>, gaps, ...)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._c: collections.Counter[str] = collections.Counter()

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._c[name] += n

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._c)

    def rejected(self) -> int:
        with self._lock:
            return sum(v for k, v in self._c.items() if k.startswith("rejected"))

    def __str__(self) -> str:
        return " ".join(f"{k}={v}" for k, v in sorted(self.snapshot().items()))


class StreamLiveness:
    """Which FusedSample streams have a live publisher: the bridge declares a liveliness token
    <base>/alive/streams/<id> for its stream (keys.stream_alive). One wildcard liveliness `get`
    answers for every stream. It is asked again when its answer is older than ``refresh`` seconds, or
    for a stream id it has not been asked about within that time, at most ``max_rate`` times a second
    on average (bursts of ``burst``): a flood of invented stream ids costs a bounded number of queries.
    Called from the service loop only (a Zenoh query must never run inside a Zenoh callback)."""

    def __init__(
        self,
        session: zenoh.Session,
        keys,
        refresh: float = 0.1,
        timeout: float = 0.5,
        max_rate: float = 20.0,
        burst: float = 5.0,
    ) -> None:
        self.session, self.key, self.refresh, self.timeout = session, keys.stream_alive("*"), refresh, timeout
        self.max_rate, self.burst = max_rate, burst
        self._budget, self._budget_at = burst, time.monotonic()
        self._alive: set[int] = set()
        self._at = -math.inf  # when the router was last asked
        self._asked: dict[int, float] = {}  # stream id → when it was last asked about

    def alive(self, stream: int) -> bool:
        self._refresh(stream)
        return stream in self._alive

    def streams(self) -> set[int]:
        """Every stream id with a live token, as of the last answer."""
        return set(self._alive)

    def _refresh(self, stream: int) -> None:
        now = time.monotonic()
        new_question = stream not in self._alive and now - self._asked.get(stream, -math.inf) >= self.refresh
        self._budget = min(self.burst, self._budget + (now - self._budget_at) * self.max_rate)
        self._budget_at = now
        if (now - self._at >= self.refresh or new_question) and self._budget >= 1.0:
            self._budget -= 1.0
            self._at = now
            alive = set()
            for r in self.session.liveliness().get(self.key, timeout=self.timeout):
                if r.ok is not None:
                    with contextlib.suppress(ValueError):
                        alive.add(int(str(r.ok.key_expr).rsplit("/", 1)[-1]))
            self._alive = alive
        if len(self._asked) > 1000:  # invented ids: forget them rather than grow
            self._asked.clear()
        self._asked[stream] = now


def new_stream_id() -> int:
    """A bridge's stream id: its start time (ms since the epoch) × 2²⁰ plus 20 random bits, so that a
    later bridge has a higher id. Authenticated guards let a newer stream take over (SequenceGuard)."""
    return (time.time_ns() // 1_000_000) << 20 | secrets.randbits(20)


OVERTAKE = 50  # samples a computed stream (odometry) may run ahead of the stream it comes from


class SequenceGuard:
    """Per-stream order check that a stranger can neither reset nor freeze.

    Within the current stream a message is accepted when its seq and stamp both advance, the stamp
    by about seq × the sample period, and the seq by no more than the publisher can have produced
    since the last accepted message (``slack`` + ``factor`` × its observed rate, at least the nominal
    rate_hz, at most rate_hz × max_speed, × the wall time between their arrivals). Anything else is
    rejected and counted (out_of_order, jump) and changes nothing, so one sample with seq + 10⁹ or
    stamp 2⁶³−1 cannot make every later real sample look old.

    A different stream id is admitted only when its publisher is alive and the current stream's is
    gone (or has been silent for ``takeover_after`` s): with ``liveness`` (StreamLiveness) by
    liveliness token, without it by silence alone. Otherwise it is rejected as foreign_stream. If the
    real publisher really did jump (a recording gap replayed as fast as possible), the new line is
    adopted once ``resync_after`` consecutive samples continue it while the old line stays silent for
    ``resync_quiet`` s (counted as resyncs).

    Times are arrival times (Inbox records them), so a backlog drained in one go is judged by when
    its messages arrived, not when the loop got to them.

    Without authentication (``authenticated`` False: any client of the router may put on the key) a new
    stream id is also refused while any *other* stream has a live token (``ambiguous_stream``): one of
    them is not a bridge of this robot and nothing on the wire tells which, so a restarted service
    adopts neither (and warns) until only one is left, rather than the first one it happens to see.

    ``ceiling`` (optional) bounds a stream computed from another one, e.g. odometry from samples:
    it returns the highest seq that can exist now (the newest sample seq seen, plus slack). With it, a
    forward jump is plausible whenever its stamp fits and its seq is not above the ceiling, however
    little wall time passed: the gap is samples the producer shed, not samples from the future.

    ``authenticated``: every message the guard sees carries a verified MAC (the Inbox checks it:
    common/wire/streamkey.py), so it was made by the run's bridge or inference, never invented. What is
    left to judge is order, not plausibility: any forward step whose stamp fits its seq is accepted
    (a gap is counted, nothing waits for a resync), so a replayed older line of the stream can never
    hold the guard while the real one runs ahead. A new stream id is admitted when its token is alive
    and it is newer than the current one (stream ids grow with the bridge's start time:
    new_stream_id) or the current one is gone; a replayed old stream is older than the live one.
    """

    def __init__(
        self,
        counters: Counters,
        prefix: str = "",
        *,
        liveness: StreamLiveness | None = None,
        rate_hz: float = RATE_HZ,
        max_speed: float = 200.0,
        factor: float = 3.0,
        slack: int = 3,
        takeover_after: float = 1.0,
        resync_after: int = 25,
        resync_quiet: float = 0.5,
        ceiling: Callable[[], int] | None = None,
        authenticated: bool = False,
    ) -> None:
        self.counters, self.prefix, self.liveness, self._bound = counters, prefix, liveness, ceiling
        self.authenticated = authenticated
        self._warn = Every(10.0, lambda: None)
        self.rate_hz, self.max_rate, self.factor, self.slack = rate_hz, rate_hz * max_speed, factor, slack
        self.period_ns = 1e9 / rate_hz
        self.takeover_after, self.resync_after, self.resync_quiet = takeover_after, resync_after, resync_quiet
        self.stream: int | None = None
        self.seq = -1
        self.stamp = -1
        self.at = -math.inf  # arrival time of the last accepted message
        self._rate_ref: tuple[float, int] = (0.0, 0)  # (arrival, seq) the observed rate is measured from
        self.rate = rate_hz  # observed seq rate of the current stream [1/s]
        self._cand: tuple[int, int, int] | None = None  # (seq, stamp, count) of a rejected jump's line

    def _count(self, name: str, n: int = 1) -> None:
        self.counters.add(self.prefix + name, n)

    def _start(self, stream: int, seq: int, stamp: int, at: float) -> None:
        self.stream, self.seq, self.stamp, self.at = stream, seq, stamp, at
        self._rate_ref, self.rate, self._cand = (at, seq), self.rate_hz, None

    def _stamp_fits(self, dseq: int, dstamp: int) -> bool:
        expected = dseq * self.period_ns
        return abs(dstamp - expected) <= 0.5 * self.period_ns + 0.02 * expected

    def _admit(self, stream: int, at: float) -> str | None:
        """None if a message of a stream other than the current one starts a new stream, else why not."""
        refused = "foreign_stream" if self.stream is not None else "unverified_stream"
        old_gone = self.stream is None or at - self.at >= self.takeover_after
        live = self.liveness
        if live is None:
            return None if old_gone else refused
        if not live.alive(stream):
            return refused
        if self.authenticated:
            newer = self.stream is not None and stream > self.stream
            return None if old_gone or newer or not live.alive(self.stream) else refused  # type: ignore[arg-type]
        others = live.streams() - {stream, self.stream}
        if others:
            if self._warn.due():
                log.warning(
                    "%sstreams %s and %s all have a live token: adopting none until one is gone (without a "
                    "stream key nothing tells which is the bridge's: docs/reliability.md)",
                    self.prefix,
                    stream,
                    ", ".join(map(str, sorted(others))),
                )
            return "ambiguous_stream"
        return None if old_gone or not live.alive(self.stream) else refused  # type: ignore[arg-type]

    def accept(self, stream: int, seq: int, stamp: int, at: float | None = None) -> bool:
        at = time.monotonic() if at is None else at
        if stream != self.stream:
            if (why := self._admit(stream, at)) is not None:
                self._count(f"rejected:{why}")
                return False
            if self.stream is not None:
                self._count("stream_restarts")
            self._start(stream, seq, stamp, at)
            return True
        dseq, dstamp = seq - self.seq, stamp - self.stamp
        if dseq <= 0 or dstamp <= 0:
            self._count("rejected:out_of_order")
            return False
        rate = min(max(self.rate, self.rate_hz), self.max_rate)
        if self.authenticated:  # made by the run's own publisher: a gap is samples lost, not a forgery
            in_time = True
        elif self._bound is not None:
            in_time = seq <= self._bound()
        else:
            in_time = dseq <= self.slack + self.factor * rate * max(0.0, at - self.at)
        plausible = self._stamp_fits(dseq, dstamp) and (dseq == 1 or in_time)
        if not plausible and not self._resync(seq, stamp, at):
            self._count("rejected:jump")
            return False
        if plausible and dseq != 1:
            self._count("gaps")
            self._count("missing", dseq - 1)
        self.seq, self.stamp, self.at, self._cand = seq, stamp, at, None
        t0, s0 = self._rate_ref
        if at - t0 >= 2.0:  # the observed rate over the last ≥ 2 s of arrivals
            self.rate, self._rate_ref = (seq - s0) / (at - t0), (at, seq)
        return True

    def ceiling(self) -> int:
        """For the guard of a stream computed from this one (odometry from samples): the highest seq
        that can exist there now. A little above this stream's newest, since a computed message may
        overtake its sample on another path."""
        return self.seq + OVERTAKE

    def _resync(self, seq: int, stamp: int, at: float) -> bool:
        c = self._cand
        if c is not None and seq - c[0] == 1 and self._stamp_fits(1, stamp - c[1]):
            c = (seq, stamp, c[2] + 1)
        else:
            c = (seq, stamp, 1)
        self._cand = c
        if c[2] >= self.resync_after and at - self.at >= self.resync_quiet:
            self._count("resyncs")
            self._rate_ref, self.rate = (at, seq), self.rate_hz
            return True
        return False


class Inbox(Generic[M]):
    """A subscriber callback that validates payloads into a bounded buffer of messages of one type.

    ``policy`` says what happens past ``maxsize`` (and, for "newest", past ``max_age`` seconds of
    waiting): "fifo" keeps arrival order and sheds the arriving message (the trainer: every sample
    it keeps is learned in order); "newest" sheds the oldest (inference: a fresh estimate matters
    more than an old one). Either way the shed messages are counted (``<name>:shed``), memory is
    bounded, and the loop reads them with get()/drain(), which apply ``guard`` (a SequenceGuard) in
    the loop's thread with each message's arrival time. drain_marked() sheds nothing for age: it
    hands over the messages older than ``max_age`` marked late (counted ``<name>:late``), for a
    loop that must still account for each of them cheaply (inference integrates a late sample's
    motion without the model and without publishing it: motion is never dropped). Messages that
    pass the guard are counted ``<name>:admitted``. ``check`` (message → rejection reason or
    None) adds a service's own rule, applied in the callback like the robot check.

    ``auth`` (the run's StreamKey): a payload is decoded only if its attachment is its MAC; one without
    is rejected as ``no_mac``, one with a wrong tag as ``bad_mac``, before decoding and before the guard,
    so a message nobody of the run made can neither be used nor move the order check.
    """

    def __init__(
        self,
        cls: type[M],
        counters: Counters,
        name: str | None = None,
        maxsize: int = 20_000,
        robot: str | None = None,
        *,
        policy: str = "fifo",
        max_age: float | None = None,
        guard: SequenceGuard | None = None,
        check: Callable[[M], str | None] | None = None,
        auth: StreamKey | None = None,
    ) -> None:
        if policy not in ("fifo", "newest"):
            raise ValueError(f"unknown inbox policy {policy!r}")
        self.cls, self.counters, self.name, self.robot = cls, counters, name or cls.SCHEMA, robot
        self.maxsize, self.policy, self.max_age, self.guard, self.check = maxsize, policy, max_age, guard, check
        self.auth = auth
        self._q: collections.deque[tuple[float, M]] = collections.deque()
        self._cv = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            n = len(sample.payload)
            if n > self.cls.MAX_BYTES:  # before copying it out of Zenoh's buffer
                raise codec.DecodeError("too_large", f"{n} bytes > {self.cls.MAX_BYTES} for {self.cls.SCHEMA}")
            payload = sample.payload.to_bytes()
            if self.auth is not None:
                tag = sample.attachment
                if tag is None:
                    raise codec.DecodeError("no_mac")
                if not self.auth.verify(str(sample.key_expr), payload, tag.to_bytes()):
                    raise codec.DecodeError("bad_mac")
            msg = codec.decode(payload, str(sample.encoding), self.cls)
            robot = getattr(msg, "robot", self.robot)
            if self.robot is not None and robot != self.robot:
                raise codec.DecodeError("wrong_robot", str(robot))
            if self.check is not None and (reason := self.check(msg)) is not None:
                raise codec.DecodeError(reason)
            self.counters.add(f"{self.name}:accepted")
            with self._cv:
                if len(self._q) >= self.maxsize:
                    self.counters.add(f"{self.name}:shed")
                    if self.policy == "fifo":
                        return
                    self._q.popleft()
                self._q.append((time.monotonic(), msg))
                self._cv.notify()
        except codec.DecodeError as exc:
            self.counters.add(f"{self.name}:rejected:{exc.reason}")
            log.debug("rejected %s: %s", self.name, exc)
        except Exception:  # never let an exception die silently in Zenoh's thread
            self.counters.add(f"{self.name}:rejected:error")
            log.exception("unexpected error in %s callback", self.name)

    def __len__(self) -> int:
        return len(self._q)

    def put(self, msg: M, at: float | None = None) -> None:
        """Enqueue a message that is already validated (a test, or a service feeding itself), as if it
        had arrived at monotonic time ``at`` (default: now)."""
        with self._cv:
            self._q.append((time.monotonic() if at is None else at, msg))
            self._cv.notify()

    def wait(self, timeout: float) -> bool:
        """Waits until something is queued (at most timeout seconds)."""
        with self._cv:
            return bool(self._q) or self._cv.wait_for(lambda: bool(self._q), timeout)

    def _pop_marked(self, limit: int) -> list[tuple[M, bool]]:
        """Up to limit messages in arrival order, order-checked, each with whether it waited more than
        max_age (late). Late ones advance the guard like the others, so skipping a backlog never looks
        like a jump to it. (Past maxsize the oldest are shed before the guard sees them: at such rates
        the guard adopts the new line after its resync run.)"""
        with self._cv:
            items = [self._q.popleft() for _ in range(min(limit, len(self._q)))]
        g = self.guard
        now = time.monotonic()
        out = []
        for at, m in items:
            if g is not None and not g.accept(m.stream, m.seq, m.stamp, at):  # type: ignore[attr-defined]
                continue
            out.append((m, self.max_age is not None and now - at > self.max_age))
        if out:
            self.counters.add(f"{self.name}:admitted", len(out))
        return out

    def _pop(self, limit: int) -> list[M]:
        """_pop_marked() with the late messages shed (counted)."""
        items = self._pop_marked(limit)
        out = [m for m, late in items if not late]
        if len(out) < len(items):
            self.counters.add(f"{self.name}:shed", len(items) - len(out))
        return out

    def drain_marked(self, limit: int = 10_000) -> list[tuple[M, bool]]:
        """Like drain(), but late messages come too, marked (counted ``<name>:late``), never shed."""
        items = self._pop_marked(limit)
        if late := sum(1 for _, is_late in items if is_late):
            self.counters.add(f"{self.name}:late", late)
        return items

    def get(self, timeout: float) -> M | None:
        deadline = time.monotonic() + timeout
        while self.wait(max(0.0, deadline - time.monotonic())):
            out = self._pop(1)
            if out:
                return out[0]
            if time.monotonic() >= deadline:
                break
        return None

    def drain(self, limit: int = 10_000) -> list[M]:
        return self._pop(limit)


def source_is(source: str) -> Callable[[Message], str | None]:
    """An Inbox check: an Odometry of another source on this key is rejected (wrong_source)."""
    return lambda m: None if getattr(m, "source", source) == source else "wrong_source"


class Publisher:
    """A declared Zenoh publisher for one message type, with the type's QoS and encoding.

    publish(**fields) builds and validates the message first: a value that fails the outgoing schema
    (a pose beyond the bounds, a NaN) is counted as ``<name>:dropped:invalid`` and not sent, never an
    exception out of the service loop. With ``auth`` (the run's StreamKey) every payload leaves with
    its MAC as the attachment (common/wire/streamkey.py)."""

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        cls: type[Message],
        counters: Counters | None = None,
        name: str = "",
        auth: StreamKey | None = None,
    ) -> None:
        self.cls, self.counters, self.name, self.key, self.auth = cls, counters, name or cls.SCHEMA, key, auth
        self._pub = session.declare_publisher(
            key, encoding=zenoh.Encoding(codec.MIME).with_schema(cls.schema_id()), **QOS[cls.SCHEMA]
        )
        self._warn = Every(10.0, lambda: None)

    def put(self, msg: Message) -> None:
        assert isinstance(msg, self.cls)
        self.put_encoded(codec.encode(msg))

    def publish(self, **fields) -> bool:
        try:
            msg = self.cls(**fields)
        except pydantic.ValidationError as exc:
            if self.counters is not None:
                self.counters.add(f"{self.name}:dropped:invalid")
            if self._warn.due():
                first = exc.errors()[0]
                where = ".".join(str(p) for p in first.get("loc", ()))
                log.warning("not publishing an invalid %s (%s: %s)", self.cls.SCHEMA, where, first.get("msg"))
            return False
        self.put_encoded(codec.encode(msg))
        return True

    def put_encoded(self, payload: bytes) -> None:
        """A payload already made by codec.encode (the trainer keeps its snapshot's bytes for queries)."""
        if self.auth is None:
            self._pub.put(payload)
        else:
            self._pub.put(payload, attachment=self.auth.tag(self.key, payload))

    def undeclare(self) -> None:
        self._pub.undeclare()


class Declared(Protocol):
    """A Zenoh entity (subscriber, queryable, liveliness token, publisher) or a wrapper of one."""

    def undeclare(self) -> None: ...


def undeclare(*entities: Declared) -> None:
    """Undeclare each entity in turn (a service's close())."""
    for entity in entities:
        entity.undeclare()


class Every:
    """Calls fn at most once per period (seconds, monotonic): periodic logs in service loops."""

    def __init__(self, period: float, fn: Callable[[], None]) -> None:
        self.period, self.fn, self.next = period, fn, time.monotonic() + period
        self._last_due = -math.inf

    def due(self) -> bool:
        """True at most once per period (the first call included): rate-limited warnings."""
        now = time.monotonic()
        if now - self._last_due >= self.period:
            self._last_due = now
            return True
        return False

    def __call__(self) -> None:
        now = time.monotonic()
        if now >= self.next:
            self.next = now + self.period
            self.fn()


class StatusResponder:
    """Answers `get` on <base>/status/<service> with the service's counters, from the service loop."""

    def __init__(
        self, session: zenoh.Session, key: str, counters: Counters, extra: Callable[[], dict] | None = None
    ) -> None:
        import msgpack

        self._pack = msgpack.packb
        self.key, self.counters, self.extra = key, counters, extra
        self.queryable = session.declare_queryable(key)

    def poll(self) -> None:
        while (q := self.queryable.try_recv()) is not None:
            with q:
                body = {"counters": self.counters.snapshot(), **(self.extra() if self.extra else {})}
                q.reply(self.key, self._pack(body), encoding=zenoh.Encoding(codec.MIME).with_schema("Status/v1"))

    def undeclare(self) -> None:
        self.queryable.undeclare()


class Served:
    """A queryable that answers every `get` on its key with ``payload()`` (nothing while that is None),
    from the service loop: the trainer serves its latest snapshot, inference the newest one it loaded
    (what a restarted trainer asks for, to continue above it)."""

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        cls: type[Message],
        payload: Callable[[], bytes | None],
        counters: Counters,
        name: str,
    ) -> None:
        self.key, self.payload, self.counters, self.name = key, payload, counters, name
        self.encoding = zenoh.Encoding(codec.MIME).with_schema(cls.schema_id())
        self.queryable = session.declare_queryable(key)

    def poll(self) -> None:
        while (q := self.queryable.try_recv()) is not None:
            with q:  # dropping the query ends the caller's get at once
                if (payload := self.payload()) is not None:
                    q.reply(self.key, payload, encoding=self.encoding)
                self.counters.add(self.name)

    def undeclare(self) -> None:
        self.queryable.undeclare()

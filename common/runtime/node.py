"""Building blocks every service loop uses: stop handling, rejection counters, validated inboxes.

Zenoh callbacks run on Zenoh's threads: they only decode, validate and enqueue (no Zenoh calls,
no training, no exceptions escaping). Each service's own loop drains its inboxes.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Generic, Protocol, TypeVar

import zenoh

from odomlearn.common.wire import codec
from odomlearn.common.wire.keys import QOS
from odomlearn.common.wire.messages import Message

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


class SequenceGuard:
    """Rejects duplicate and out-of-order messages of one stream; counts gaps.

    A message is in order when its seq and stamp both exceed the last accepted ones. A different
    ``stream`` id (a restarted publisher) starts a new sequence.
    """

    def __init__(self, counters: Counters, prefix: str = "") -> None:
        self.counters = counters
        self.prefix = prefix
        self.stream: int | None = None
        self.seq = -1
        self.stamp = -1

    def accept(self, stream: int, seq: int, stamp: int) -> bool:
        if stream != self.stream:
            if self.stream is not None:
                self.counters.add(self.prefix + "stream_restarts")
            self.stream, self.seq, self.stamp = stream, seq, stamp
            return True
        if seq <= self.seq or stamp <= self.stamp:
            self.counters.add(self.prefix + "rejected:out_of_order")
            return False
        if seq != self.seq + 1:
            self.counters.add(self.prefix + "gaps")
            self.counters.add(self.prefix + "missing", seq - self.seq - 1)
        self.seq, self.stamp = seq, stamp
        return True


class Inbox(Generic[M]):
    """A subscriber callback that validates payloads into a queue of messages of one type."""

    def __init__(
        self,
        cls: type[M],
        counters: Counters,
        name: str | None = None,
        maxsize: int = 200_000,
        robot: str | None = None,
    ) -> None:
        self.cls = cls
        self.counters = counters
        self.name = name or cls.SCHEMA
        self.robot = robot
        self.queue: queue.Queue[M] = queue.Queue(maxsize=maxsize)

    def __call__(self, sample: zenoh.Sample) -> None:
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            msg = codec.decode(sample.payload.to_bytes(), str(sample.encoding), self.cls)
            robot = getattr(msg, "robot", self.robot)
            if self.robot is not None and robot != self.robot:
                raise codec.DecodeError("wrong_robot", str(robot))
            self.queue.put_nowait(msg)
            self.counters.add(f"{self.name}:accepted")
        except codec.DecodeError as exc:
            self.counters.add(f"{self.name}:rejected:{exc.reason}")
            log.debug("rejected %s: %s", self.name, exc)
        except queue.Full:
            self.counters.add(f"{self.name}:rejected:queue_full")
        except Exception:  # never let an exception die silently in Zenoh's thread
            self.counters.add(f"{self.name}:rejected:error")
            log.exception("unexpected error in %s callback", self.name)

    def get(self, timeout: float) -> M | None:
        try:
            return self.queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def drain(self, limit: int = 10_000) -> list[M]:
        out: list[M] = []
        while len(out) < limit:
            try:
                out.append(self.queue.get_nowait())
            except queue.Empty:
                break
        return out


class Publisher:
    """A declared Zenoh publisher for one message type, with the type's QoS and encoding."""

    def __init__(self, session: zenoh.Session, key: str, cls: type[Message]) -> None:
        self.cls = cls
        self._pub = session.declare_publisher(
            key, encoding=zenoh.Encoding(codec.MIME).with_schema(cls.schema_id()), **QOS[cls.SCHEMA]
        )

    def put(self, msg: Message) -> None:
        assert isinstance(msg, self.cls)
        self._pub.put(codec.encode(msg))

    def put_encoded(self, payload: bytes) -> None:
        """A payload already made by codec.encode (the trainer keeps its snapshot's bytes for queries)."""
        self._pub.put(payload)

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

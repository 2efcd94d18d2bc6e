"""Back-pressure for replays: a simulated or recorded source keeps no clock but its own, so instead of
running ahead of a machine that cannot keep up, it waits for inference.

The bridge follows inference's fused odometry (validated and MAC-checked like any input) and holds a
sample back while publishing it would put the stream more than --max-lead seconds of data ahead of
the newest estimate inference has published for it. Then a loaded machine replays more slowly
instead of making inference skip publications or shed samples, so what a replay computes does not
depend on the machine's load. It never waits on an inference that is not there: before the first
estimate of this stream arrives, and once none has arrived for --pace-stall seconds, the replay runs
at --speed. A live source (ROS 2) is never held: the robot does not wait.
"""

from __future__ import annotations

import time

import zenoh

from odomlearn.common.runtime.node import Counters, Inbox, source_is
from odomlearn.common.wire.channels import RATE_HZ
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import Odometry
from odomlearn.common.wire.streamkey import StreamKey


class Pacer:
    """Is the bridge ahead of inference? ahead(seq) says whether sample seq must wait."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        stream: int,
        max_lead: float = 1.0,
        stall: float = 5.0,
        stream_key: StreamKey | None = None,
    ) -> None:
        self.stream, self.lead, self.stall = stream, max(1, int(round(max_lead * RATE_HZ))), stall
        self.counters = Counters()
        self.inbox = Inbox(
            Odometry,
            self.counters,
            "odom/fused",
            maxsize=256,
            robot=keys.robot,
            policy="newest",  # only the newest seq matters
            check=source_is("fused"),
            auth=stream_key,
        )
        self.sub = session.declare_subscriber(keys.odom("fused"), self.inbox)
        self.done: int | None = None  # the newest seq of this stream inference has published
        self.heard = 0.0  # when it arrived (monotonic)
        self.held = 0.0  # seconds the replay has waited, in all

    def _poll(self) -> None:
        for o in self.inbox.drain():
            if o.stream == self.stream and (self.done is None or o.seq > self.done):
                self.done, self.heard = o.seq, time.monotonic()

    def ahead(self, seq: int) -> bool:
        """True if publishing seq now would lead inference's newest estimate by more than max_lead,
        while inference is there (it has published for this stream within the last `stall` seconds)."""
        self._poll()
        if self.done is None or time.monotonic() - self.heard > self.stall:
            return False
        return seq - self.done > self.lead

    def hold(self, timeout: float) -> float:
        """Waits (at most timeout) for inference's next estimate; returns the seconds waited."""
        t0 = time.monotonic()
        self.inbox.wait(timeout)
        waited = time.monotonic() - t0
        self.held += waited
        return waited

    def undeclare(self) -> None:
        self.sub.undeclare()

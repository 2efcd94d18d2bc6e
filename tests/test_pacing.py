"""A replay waits for inference (services/sensor_bridge/pacing.py): driven on one in-process peer
session, a stand-in inference answers each sample with its fused odometry until it stops."""

from __future__ import annotations

import threading
import time

import numpy as np

from odomlearn.common.runtime.node import Counters, Inbox, Publisher
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import FusedSample, Odometry
from odomlearn.services.sensor_bridge.node import Bridge
from tests.conftest import Collector, make_odom, wait_for

KEYS = Keys(robot="jackal")
N = 400


def rows(n: int):
    u = np.zeros(8)
    return [(i, (i * 0.04, u, None)) for i in range(n)]


class StandIn:
    """Answers every sample up to `until` (seq) with an Odometry of source fused, `delay` s later."""

    def __init__(self, session, until: int, delay: float = 0.002) -> None:
        self.inbox = Inbox(FusedSample, Counters(), "fused", robot="jackal")
        self.sub = session.declare_subscriber(KEYS.fused, self.inbox)
        self.pub = Publisher(session, KEYS.odom("fused"), Odometry)
        self.until, self.delay, self.stop = until, delay, threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            s = self.inbox.get(0.05)
            if s is None or s.seq > self.until:
                continue
            time.sleep(self.delay)
            o = make_odom(source="fused", stream=s.stream, seq=s.seq, stamp=s.stamp)
            self.pub.put(o)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        self.sub.undeclare()
        self.pub.undeclare()


def test_a_replay_never_leads_inference_by_more_than_max_lead_and_goes_on_when_it_stops(peer):
    samples = Collector(peer, KEYS.fused, FusedSample)
    inference = StandIn(peer, until=200, delay=0.01)  # 100 samples/s: slower than the replay's 250
    bridge = Bridge(peer, KEYS, rows(N), speed=10.0, max_lead=1.0, pace_stall=1.0)  # 25 samples' lead
    lead = []
    t0 = time.monotonic()
    try:
        while bridge.spin_once(max_wait=0.01):
            p = bridge.pacer
            if p is not None and p.done is not None and time.monotonic() - p.heard < 0.5:  # while it answers
                lead.append(bridge.published - 1 - p.done)
            assert time.monotonic() - t0 < 20, "the replay never finished"
    finally:
        inference.close()
        bridge.close()
    wait_for(lambda: len(samples.all()) == N, 5, what="every sample")
    assert [s.seq for s in samples.all()] == list(range(N))  # held back, never dropped
    assert lead and max(lead) <= 25 + 1  # at most max_lead ahead (+ the one in flight)
    # After its last answer (seq 200) the bridge waited pace_stall, then ran on at --speed.
    assert bridge.pacer is not None and bridge.pacer.done == 200 and bridge.pacer.held >= 1.0


def test_without_inference_a_replay_is_never_held(peer):
    bridge = Bridge(peer, KEYS, rows(100), speed=0.0, max_lead=1.0)
    while bridge.spin_once(max_wait=0.01):
        pass
    bridge.close()
    assert bridge.published == 100 and bridge.pacer is not None and bridge.pacer.held == 0.0

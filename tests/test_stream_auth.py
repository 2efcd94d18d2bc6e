"""The attacks a stream key and the query changes answer, against real services on one default router
(no access control: the attacker is a plain zenoh + msgpack client in this process and may put,
serve and declare anything):

- the live stream copied and kept 3 seqs ahead at 20 m/s (once accepted by every service, the fused
  pose moved 36 m): with the run's stream key, every forged sample is rejected (no_mac, bad_mac),
  none reaches the order check, no real sample is lost; the same for forged odometry at metrics;
- an attacker's own stream with its own liveliness token while inference restarts (a restarted
  service could adopt it first and lock the bridge out);
- 1,000 queryables on the weights and status keys that never answer and are declared complete (a
  default `get` asks no one else): status queries, `odomlearn status` and a restarted inference's
  snapshot query are still answered by the real services.

Without a key (tests/test_hardening.py runs that way) the restart case is checked here too: the
restarted service adopts neither stream while both have a token. Times are measured by
benchmarks/reliability.py, not asserted here."""

from __future__ import annotations

import math
import threading
import time

import pytest
import zenoh

from odomlearn.common.runtime.client import query_status
from odomlearn.common.wire import codec
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import FusedSample, Odometry
from odomlearn.tools import status as status_tool
from tests.conftest import alive, start_core, status, wait_for
from tests.test_hardening import Tap

pytestmark = pytest.mark.integration
ENC = {cls: zenoh.Encoding(codec.encoding_for(cls)) for cls in (FusedSample, Odometry)}
P = 40_000_000  # ns per sample
ATTACKER = 2**62  # the attacker's own stream id: higher than any bridge's (ids grow with start time)


def counters(client, keys, service: str) -> dict[str, int]:
    """A service's counters, {} if it did not answer (yet: wait_for asks again)."""
    st = query_status(client, keys, service, timeout=5.0)
    return {} if st is None else st["counters"]


def largest_step(odoms: list[Odometry]) -> float:
    return max((math.hypot(b.pose.x - a.pose.x, b.pose.y - a.pose.y) for a, b in zip(odoms, odoms[1:])), default=0.0)


class OwnStream:
    """The attacker's own FusedSample stream at 100 samples/s and 20 m/s, with its own liveliness token,
    until stopped."""

    def __init__(self, session: zenoh.Session, keys: Keys, template: FusedSample) -> None:
        self.token = session.liveliness().declare_token(keys.stream_alive(ATTACKER))
        self.stop = threading.Event()

        def run() -> None:
            k = 0
            while not self.stop.is_set():
                m = template.model_copy(update={"stream": ATTACKER, "seq": k, "stamp": template.stamp + k * P})
                session.put(
                    keys.fused, codec.encode(m.model_copy(update={"v_l": 20.0, "v_r": 20.0})), encoding=ENC[FusedSample]
                )
                k += 1
                time.sleep(0.01)  # 100/s: a restarted service most likely sees one of these first

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.token.undeclare()


def restart_inference(services, client, keys) -> None:
    services.procs["inference"].kill()  # SIGKILL
    services.procs["inference"].wait(10)
    wait_for(lambda: "inference" not in alive(client, keys), 10, what="inference gone")
    services.start("inference")
    wait_for(lambda: "inference" in alive(client, keys), 60, what="inference back")


def test_a_keyed_run_against_an_attacker(services, client, stream_key):
    keys = Keys(robot=services.robot)
    fused = Tap(client, keys.fused, FusedSample)
    corrected = Tap(client, keys.corrected, Odometry)
    fused_odom = Tap(client, keys.odom("fused"), Odometry)
    start_core(services)
    wait_for(lambda: {"trainer", "inference", "metrics"} <= alive(client, keys), 60, what="services up")
    services.start("sensor_bridge", "--duration", "600", "--speed", "2", "--seed", "6")
    wait_for(lambda: sum(not o.fallback for o in corrected.all()) > 20, 90, what="a model")

    # 1. The live stream copied, 3 seqs ahead with matching stamps, at 20 m/s; one with a made-up tag.
    before = {
        n: wait_for(lambda n=n: counters(client, keys, n), 30, what=n) for n in ("inference", "trainer", "metrics")
    }
    n_out = len(fused_odom.all())

    def real() -> list[FusedSample]:
        return [m for m in fused.all() if m.v_l != 20.0]

    for _ in range(50):
        n = len(real())
        wait_for(lambda n=n: len(real()) > n, 5, what="the next sample")
        r = real()[-1]
        ahead = r.model_copy(update={"seq": r.seq + 3, "stamp": r.stamp + 3 * P, "v_l": 20.0, "v_r": 20.0})
        client.put(keys.fused, codec.encode(ahead), encoding=ENC[FusedSample])
    client.put(keys.fused, codec.encode(ahead), encoding=ENC[FusedSample], attachment=bytes(16))
    # ...and the fused odometry forged the same way, for metrics (what a robot drives on).
    o = fused_odom.all()[-1]
    forged = o.model_copy(
        update={"seq": o.seq + 3, "stamp": o.stamp + 3 * P, "pose": o.pose.model_copy(update={"x": 99.0})}
    )
    client.put(keys.odom("fused"), codec.encode(forged), encoding=ENC[Odometry])
    for n in ("inference", "trainer", "metrics"):
        c = wait_for(
            lambda n=n: (
                (c := counters(client, keys, n)).get("fused:rejected:no_mac", 0) >= 50
                and c.get("fused:rejected:bad_mac", 0) >= 1
                and c
            ),
            20,
            what=f"{n}'s MAC rejections",
        )
        lost = c.get("fused:rejected:out_of_order", 0) - before[n].get("fused:rejected:out_of_order", 0)
        assert lost == 0, (n, c)  # no real sample was pushed aside
    wait_for(lambda: counters(client, keys, "metrics").get("odom/fused:rejected:no_mac"), 10, what="forged odometry")
    wait_for(lambda: len(fused_odom.all()) > n_out + 60, 30, what="the fused odometry going on")
    published = [o for o in fused_odom.all()[n_out:] if o.pose.x != 99.0]  # not this session's own forgery
    assert largest_step(published) < 0.5 and largest_step(corrected.all()) < 0.5

    # 2. The attacker's own stream, with its own token and the highest stream id there is, while
    #    inference restarts: its samples do not verify, so the restarted inference takes the bridge's.
    own = OwnStream(client, keys, real()[-1])
    try:
        time.sleep(0.5)  # the attacker's stream runs before the restart
        restart_inference(services, client, keys)
        n0 = len(corrected.all())
        wait_for(lambda: len(corrected.all()) > n0 + 100, 60, what="the restarted inference's output")
        assert {o.stream for o in corrected.all()[n0:]} == {real()[-1].stream}
        c = wait_for(lambda: counters(client, keys, "inference"), 30, what="inference's counters")
        assert c["fused:rejected:no_mac"] > 0 and "fused:rejected:ambiguous_stream" not in c, c
    finally:
        own.close()

    # 3. 1,000 complete queryables that never answer, on the weights and the status keys.
    held: list = []  # every query they take is kept: none is ever finished
    flood = [client.declare_queryable(keys.weights, held.append, complete=True) for _ in range(1000)]
    flood += [client.declare_queryable(keys.status("*"), held.append, complete=True) for _ in range(1000)]
    try:
        assert status(client, keys, "trainer")["steps"] > 0  # answered, not held (conftest.status fails on None)
        assert held  # the flood was asked too
        state = status_tool.gather(client, keys.prefix, keys.robot, timeout=5.0)[keys.robot]
        assert {n for n, e in state.items() if e.get("status")} >= {"trainer", "inference", "metrics"}, state
        # A restarted inference fetches the latest snapshot by query through the flood.
        restart_inference(services, client, keys)
        n0 = len(corrected.all())
        wait_for(lambda: len(corrected.all()) > n0, 60, what="the restarted inference's first output")
        assert corrected.all()[n0].model_version >= 1  # its very first output: the snapshot from the query
        wait_for(lambda: counters(client, keys, "inference").get("weights:from_query"), 30, what="a snapshot by query")
    finally:
        for q in flood:
            q.undeclare()
    codes = services.stop_all()
    assert all(c == 0 for c in codes.values()), codes


def test_without_a_key_a_restarted_service_adopts_no_contested_stream(services, client):
    """No stream key: the attacker's own stream with its own token is indistinguishable from the
    bridge's. The restarted inference adopts neither while both have a token (counted, warned), so it
    never drives on the attacker's samples; once the attacker's token is gone it takes the bridge's."""
    keys = Keys(robot=services.robot)
    fused = Tap(client, keys.fused, FusedSample)
    corrected = Tap(client, keys.corrected, Odometry)
    services.start("inference")
    wait_for(lambda: "inference" in alive(client, keys), 60, what="inference up")
    services.start("sensor_bridge", "--duration", "600", "--speed", "2", "--seed", "7")
    wait_for(lambda: len(corrected.all()) > 20, 30, what="odometry")
    bridge = fused.all()[0].stream
    own = OwnStream(client, keys, fused.all()[-1])
    try:
        time.sleep(0.5)
        restart_inference(services, client, keys)
        n0 = len(corrected.all())
        c = wait_for(
            lambda: (c := counters(client, keys, "inference")).get("fused:rejected:ambiguous_stream", 0) > 100 and c,
            60,
            what="the restarted inference refusing both streams",
        )
        assert len(corrected.all()) == n0, "it published odometry from a contested stream"
        assert "fused:stream_restarts" not in c, c
    finally:
        own.close()
    wait_for(lambda: len(corrected.all()) > n0 + 25, 30, what="the bridge's stream adopted")
    assert {o.stream for o in corrected.all()[n0:]} == {bridge}
    assert "all have a live token: adopting none" in services.log("inference")
    codes = services.stop_all()
    assert all(c == 0 for c in codes.values()), codes

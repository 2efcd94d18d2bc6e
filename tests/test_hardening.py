"""The attacks and faults of the hardening round, against the real services on one router (default config: no
authentication, so an attacker can put anything anywhere): forged and replayed snapshots, a hijacked
stream, strangers' stream ids, an absurd model, and a recorder killed with SIGKILL. Outside
subscribers count what arrives."""

from __future__ import annotations

import math
import signal
import threading

import numpy as np
import pytest
import zenoh

from odomlearn.common.learning.config import ModelConfig
from odomlearn.common.learning.model import build_model
from odomlearn.common.learning.normalization import Normalizer
from odomlearn.common.learning.snapshot import checksum, to_snapshot, unsigned_fields
from odomlearn.common.odometry.robot import default_robot
from odomlearn.common.wire import codec
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import FusedSample, Odometry, WeightSnapshot
from odomlearn.common.wire.signing import new_lineage
from odomlearn.services.recorder import node as recorder
from odomlearn.tools import status as status_tool
from tests.conftest import alive, signed, start_core, status, wait_for

pytestmark = pytest.mark.integration
ENC = {cls: zenoh.Encoding(codec.encoding_for(cls)) for cls in (FusedSample, WeightSnapshot)}


class Tap:
    """Every message of one type on one key, decoded, with its arrival order (thread-safe)."""

    def __init__(self, session: zenoh.Session, key: str, cls) -> None:
        self.cls, self.lock, self.msgs = cls, threading.Lock(), []
        self.sub = session.declare_subscriber(key, self)

    def __call__(self, sample: zenoh.Sample) -> None:
        try:
            msg = codec.decode(sample.payload.to_bytes(), str(sample.encoding), self.cls)
        except codec.DecodeError:
            return
        with self.lock:
            self.msgs.append(msg)

    def all(self) -> list:
        with self.lock:
            return list(self.msgs)


def counters(client, keys, service: str) -> dict[str, int]:
    return status(client, keys, service)["counters"]


def model_outputs(corrected: Tap) -> int:
    return sum(not o.fallback for o in corrected.all())


def test_attacks_and_faults(services, client, tmp_path, capsys):
    keys = Keys(robot=services.robot)
    corrected = Tap(client, keys.corrected, Odometry)
    fused = Tap(client, keys.fused, FusedSample)
    snaps = Tap(client, keys.weights, WeightSnapshot)
    start_core(services)
    bag = tmp_path / "rec"
    services.start("recorder", "-o", str(bag))
    wait_for(lambda: {"trainer", "inference", "metrics", "recorder"} <= alive(client, keys), 60, what="services up")
    services.start("sensor_bridge", "--duration", "600", "--speed", "4", "--seed", "4")
    wait_for(lambda: len({s.version for s in snaps.all()}) >= 2 and model_outputs(corrected) > 20, 90, what="a model")

    # 1. A forged snapshot: a real one off the wire, weights changed, checksum recomputed with the public
    #    code, version 2⁶³−1. Refused as not signed by the trainer; the real ones keep loading.
    real = snaps.all()[-1]
    t0 = real.tensors[0]
    forged = real.model_copy(
        update={
            "version": 2**63 - 1,
            "tensors": [t0.model_copy(update={"data": bytes(len(t0.data))})] + real.tensors[1:],
        }
    )
    forged = forged.model_copy(update={"checksum": checksum(unsigned_fields(forged))})
    client.put(keys.weights, codec.encode(forged), encoding=ENC[WeightSnapshot])
    # 2. A replayed snapshot: an old real one, signed and intact, but older than the loaded one.
    client.put(keys.weights, codec.encode(snaps.all()[0]), encoding=ENC[WeightSnapshot])
    wait_for(lambda: counters(client, keys, "inference").get("weights:rejected:bad_signature"), 20, what="forgery")
    wait_for(lambda: counters(client, keys, "inference").get("weights:stale"), 20, what="the replay refused")
    loaded = counters(client, keys, "inference")["weights:loaded"]
    wait_for(
        lambda: counters(client, keys, "inference")["weights:loaded"] > loaded, 60, what="real snapshots still load"
    )
    assert status(client, keys, "inference")["snapshot"]["version"] < 2**63 - 1

    # 3. A hijack of the live stream: seq + 10⁹ and stamp 2⁶³−1; strangers' stream ids at 20 m/s.
    live = fused.all()[-1]
    for hijack in (
        live.model_copy(update={"seq": live.seq + 10**9, "stamp": 2**63 - 1}),
        live.model_copy(update={"seq": live.seq + 1, "stamp": 2**63 - 1}),
        *[live.model_copy(update={"stream": 1000 + k, "v_l": 20.0, "v_r": 20.0}) for k in range(5)],
    ):
        client.put(keys.fused, codec.encode(hijack), encoding=ENC[FusedSample])
    n = len(corrected.all())
    wait_for(lambda: len(corrected.all()) > n + 100, 30, what="the pipeline carries on after the hijack")
    for service in ("trainer", "inference", "metrics"):
        # seq + 10⁹ is a jump; seq + 1 with stamp 2⁶³−1 a jump too, or out of order if the real seq + 1
        # got there first
        c = wait_for(
            lambda service=service: (
                (c := counters(client, keys, service)).get("fused:rejected:jump", 0) >= 1
                and c.get("fused:rejected:jump", 0) + c.get("fused:rejected:out_of_order", 0) >= 2
                and c
            ),
            20,
            what=f"{service}'s jump rejections",
        )
        assert c.get("fused:rejected:foreign_stream", 0) >= 5 and "fused:stream_restarts" not in c, (service, c)
    # One sample's step (consecutive seqs: across a gap the odometries restart or hold by rule).
    out = corrected.all()
    steps = [(math.hypot(b.pose.x - a.pose.x, b.pose.y - a.pose.y), b.seq) for a, b in zip(out, out[1:])]
    steps = [st for st, (a, b) in zip(steps, zip(out, out[1:])) if b.seq == a.seq + 1]
    assert max(st for st, _ in steps) < 0.5, sorted(steps)[-5:]  # no 20 m/s sample reached the corrected pose

    # 4. An absurd model, signed by the trusted key (a real trainer gone mad): every step turns 11 rad.
    robot = default_robot()
    cfg = ModelConfig.for_robot(robot)
    mad = Normalizer(
        np.zeros(cfg.C, np.float32),
        np.ones(cfg.C, np.float32),
        np.array([0, 0, 11], np.float32),
        np.ones(3, np.float32),
    )
    absurd = signed(
        to_snapshot(
            build_model(cfg), cfg, mad, robot=keys.robot, version=1, step=1, samples_seen=1, lineage=new_lineage()
        )
    )
    # The trainer paused meanwhile: its next real snapshot (every 5 steps here) would otherwise replace the
    # absurd one before its tenth impossible step on a loaded machine, and nothing would be unloaded.
    services.procs["trainer"].send_signal(signal.SIGSTOP)
    try:
        client.put(keys.weights, codec.encode(absurd), encoding=ENC[WeightSnapshot])
        inf = wait_for(
            lambda: (st := status(client, keys, "inference")) and st.get("model_unloaded") and st, 30, what="unloaded"
        )
    finally:
        services.procs["trainer"].send_signal(signal.SIGCONT)
    assert inf["model_unloaded"]["version"] == 1 and inf["counters"]["model:implausible"] >= 10
    assert services.alive("inference")
    loaded = inf["counters"]["weights:loaded"]
    wait_for(
        lambda: counters(client, keys, "inference")["weights:loaded"] > loaded, 60, what="the trainer's next model"
    )
    assert all(abs(o.pose.theta) <= math.pi for o in corrected.all())

    # The operator's view: every service alive, its counters (the rejections above among them),
    # the snapshot inference runs and the stream rates.
    assert status_tool.main(["--connect", services.endpoint, "--robot", services.robot, "--window", "1"]) == 0
    screen = capsys.readouterr().out
    for service in ("trainer", "inference", "metrics", "recorder", "sensor_bridge"):
        assert f"  {service} " in screen, screen
    assert "fused.jump=" in screen and "sensors/fused" in screen and "odom/corrected" in screen, screen
    # … and the fleet's, one line per robot (this one): all four services, the model, its SE_xy.
    wait_for(lambda: status(client, keys, "metrics").get("se_xy", {}).get("model") is not None, 30, what="SE_xy")
    assert status_tool.main(["--connect", services.endpoint, "--robot", "*", "--window", "0"]) == 0
    fleet = capsys.readouterr().out.splitlines()
    assert fleet[0].split()[:3] == ["robot", "alive", "model"], fleet
    (line,) = [x for x in fleet[1:] if x.split()[0] == services.robot]
    cells = line.split()
    assert cells[1] == "4/4" and cells[2].startswith("v"), line
    col = fleet[0].index("SE_xy corrected")  # the column, whatever the widths before it
    assert float(line[col:].split()[0]) >= 0, line

    # 5. The recorder killed with SIGKILL: its folder is recovered for rosbags.
    services.procs["recorder"].send_signal(signal.SIGKILL)
    services.procs["recorder"].wait(10)
    assert recorder.main(["--recover", str(bag)]) == 0
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        assert sum(1 for _ in reader.messages()) > 100

    del services.procs["recorder"]
    codes = services.stop_all()
    assert all(c == 0 for c in codes.values()), codes


def test_the_fleet_view_puts_the_worst_robot_first():
    """status --robot '*': a robot missing a service before one that sheds, before one with a higher
    SE_xy; a robot whose metrics have not reported shows "-"."""

    def robot(missing=(), shed=0, se=None):
        services = {
            n: {"alive": True, "status": {"counters": {f"{n}:shed": shed} if n == "inference" else {}}}
            for n in status_tool.SERVICES
            if n not in missing
        }
        if "metrics" in services and se is not None:
            services["metrics"]["status"].update(se_xy={"model": se, "fused": se / 2}, outage_s=12.5)
        return services

    state = {
        "ok": robot(se=0.01),
        "worse": robot(se=0.05),
        "shedding": robot(shed=7, se=0.01),
        "down": robot(("trainer",)),
    }
    assert [r["robot"] for r in status_tool.fleet_rows(state)] == ["down", "shedding", "worse", "ok"]
    lines = status_tool.render_fleet(state).splitlines()
    assert "3/4 (no trainer)" in lines[1] and lines[1].rstrip().endswith("-")
    assert lines[2].split()[3] == "7" and lines[4].split()[-2:] == ["12.5", "s"]

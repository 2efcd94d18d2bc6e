"""Restart safety: kill -9 the inference service in the middle of a VIO outage; the restarted one
continues the fused odometry (no re-anchoring at the origin or at a VIO pose) from its state file."""

from __future__ import annotations

import json
import math
import threading
import time

import pytest

from odomlearn.common.runtime.node import Publisher
from odomlearn.common.sim.simulator import JackalParams, JackalSimulator
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import FusedSample, Odometry
from tests.conftest import Collector, alive, status, wait_for

pytestmark = pytest.mark.integration

SPEED = 5.0  # × real time
OUTAGE = (12.0, 16.0)  # dark room from 12 s of data, for 16 s
V_MAX = 0.4  # the drive never exceeds this [m/s]
STREAM = 77
T0 = 1_700_000_000 * 10**9  # sensor time of sample 0 [ns]


class Drive(threading.Thread):
    """Publishes a simulated drive with a dark room as a bridge would, paced at SPEED × real time,
    whether anybody listens or not (samples published while inference is down are lost to it).
    Clearing `go` pauses the drive (robot time stands still): the test does so once enough samples
    have been lost, so that the outage outlasts a restart however slow the machine is."""

    def __init__(self, session, keys: Keys, seconds: float) -> None:
        super().__init__(daemon=True)
        self.tr = JackalSimulator("teleop", 2, JackalParams(vio_outages=(OUTAGE,))).run(seconds)
        self.pub = Publisher(session, keys.fused, FusedSample)
        self.token = session.liveliness().declare_token(keys.stream_alive(STREAM))  # as a bridge does
        self.keys, self.stop, self.go, self.sent = keys, threading.Event(), threading.Event(), 0
        self.go.set()

    def run(self) -> None:
        t0, tr = time.monotonic(), self.tr
        for i in range(len(tr)):
            delay = t0 + tr.t[i] / SPEED - time.monotonic()
            if self.stop.wait(max(delay, 0.0)):
                return
            if not self.go.is_set():
                paused = time.monotonic()
                while not self.go.wait(0.05):
                    if self.stop.is_set():
                        return
                t0 += time.monotonic() - paused
            lab = tuple(float(v) for v in tr.label[i]) if tr.label_valid[i] else None
            self.pub.put(FusedSample.from_row(self.keys.robot, STREAM, i, T0 + i * 40_000_000, tr.u[i], lab))
            self.sent = i + 1


def test_kill_9_mid_outage_the_restarted_inference_continues_the_fused_odometry(services, client, tmp_path):
    keys = Keys(robot=services.robot)
    state = tmp_path / "inference.json"
    args = ("--state", str(state), "--query-timeout", "0.2", "--state-every", "0.2")
    fused = Collector(client, keys.odom("fused"), Odometry)
    first = services.start("inference", *args)
    wait_for(lambda: "inference" in alive(client, keys), 60, what="inference up")
    drive = Drive(client, keys, 34.0)
    drive.start()
    try:
        # Well into the outage (8 s of it) and saved there: kill -9.
        kill_at = int((OUTAGE[0] + 8.0) / 0.04)
        wait_for(lambda: fused.all() and fused.all()[-1].seq >= kill_at, 30, what="fused odometry into the outage")
        wait_for(
            lambda: (
                state.with_suffix(".json.recent").exists()
                and json.loads(state.with_suffix(".json.recent").read_text())["seq"] >= kill_at - 10
            ),
            10,
            what="the state saved in the outage",
        )
        first.kill()  # SIGKILL: no clean shutdown, no last save
        first.wait()
        lost_until = drive.sent + 25  # the robot drives on for a second that nobody processes …
        wait_for(lambda: drive.sent >= lost_until, 10, what="samples lost while inference is down")
        drive.go.clear()  # … then waits for the restart (the dark room must outlast it)
        # What the killed process published, including what was still in flight at the kill.
        before = fused.all()
        last = before[-1]
        assert last.driven_by == "wheel" and last.vio_age > 7.0  # no model here: the flagged wheel fallback
        services.start("inference", *args)
        wait_for(lambda: "inference" in alive(client, keys), 60, what="inference up again")
        drive.go.set()
        wait_for(lambda: len(fused.all()) > len(before) + 25, 30, what="the restarted inference's output")
        after = [o for o in fused.all()[len(before) :] if o.seq > last.seq]
        resumed = after[0]
        # Same outage, continued: still dead-reckoning, its age counting on from the last good VIO pose.
        assert resumed.driven_by == "wheel" and resumed.vio_age is not None
        assert resumed.vio_age >= last.vio_age + (resumed.seq - last.seq) * 0.04 - 1e-6
        # Continuous: it moved no farther than the robot can in the time between the two messages
        # (plus what the saved state was behind the last message before the kill).
        assert resumed.seq > lost_until - 2  # it missed the samples sent while it was down
        gap_s = (resumed.stamp - last.stamp) * 1e-9 + 0.5
        moved = math.hypot(resumed.pose.x - last.pose.x, resumed.pose.y - last.pose.y)
        assert moved <= V_MAX * gap_s, (moved, gap_s)
        # Its covariance knows about the samples it never saw.
        assert resumed.covariance[0] > last.covariance[0] and resumed.covariance[8] > last.covariance[8]
        st = status(client, keys, "inference")
        assert st["counters"].get("state:continued") == 1, st["counters"]
        assert st["odometry"]["restored"] and st["odometry"]["lost_samples"] > 0
        print(
            f"kill -9 at seq {last.seq} (vio_age {last.vio_age:.2f} s, σx {math.sqrt(last.covariance[0]):.3f} m); "
            f"resumed at seq {resumed.seq} (vio_age {resumed.vio_age:.2f} s, "
            f"σx {math.sqrt(resumed.covariance[0]):.3f} m), "
            f"{moved:.3f} m from the last pose before the kill, {st['odometry']['lost_samples']} samples lost"
        )
        # VIO comes back: followed again, without a jump.
        wait_for(lambda: fused.all()[-1].driven_by == "vio", 30, what="VIO followed again")
        seq = [o for o in fused.all() if o.seq > resumed.seq]
        steps = [
            math.hypot(b.pose.x - a.pose.x, b.pose.y - a.pose.y) for a, b in zip(seq, seq[1:]) if b.seq == a.seq + 1
        ]
        assert max(steps) <= (V_MAX + 0.1) * 0.04 + 1e-9
    finally:
        drive.stop.set()
        drive.join(5)
        drive.token.undeclare()
    codes = services.stop_all()
    assert codes["inference"] == 0, services.log("inference")[-3000:]

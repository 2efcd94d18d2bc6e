"""Integration: a lying VIO (scaled, then frozen) through the real bridge, trainer and inference. The
trainer learns nothing from it and the fused odometry does not follow it; both count why."""

from __future__ import annotations

import numpy as np
import pytest

from odomlearn.common.wire.channels import DT
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import FusedSample, Odometry
from tests.conftest import Collector, alive, start_core, status, wait_for

pytestmark = pytest.mark.integration

SCALE, FREEZE = (40.0, 30.0), (85.0, 20.0)  # (start, duration) [s of data]


def test_a_scaled_then_frozen_vio_is_refused_by_trainer_and_fused_odometry(services, client):
    keys = Keys(robot=services.robot)
    fused_in = Collector(client, keys.fused, FusedSample)
    fused_out = Collector(client, keys.odom("fused"), Odometry)
    start_core(services)
    wait_for(lambda: {"trainer", "inference", "metrics"} <= alive(client, keys), 60, what="services up")
    bridge = services.start(
        "sensor_bridge",
        "--duration",
        "120",
        "--speed",
        "4",
        "--seed",
        "5",
        "--vio-fault",
        f"{SCALE[0]:g}:{SCALE[1]:g}:scale=1.6",
        "--vio-fault",
        f"{FREEZE[0]:g}:{FREEZE[1]:g}:freeze",
    )
    wait_for(lambda: bridge.poll() is not None, 120, what="the bridge to finish")
    n = int(120 / DT)

    def integrated() -> dict | None:  # every admitted sample's motion is in the odometry, every one published
        st = status(client, keys, "inference")
        smp = st["samples"]
        return smp if st["backlog"] == 0 and smp["integrated"] == smp["admitted"] >= n - smp["shed"] else None

    smp = wait_for(integrated, 60, what="inference to integrate every sample")
    assert len(fused_out.all()) == smp["integrated"]

    tr = status(client, keys, "trainer")
    verdicts = tr["labels"]["verdicts"]
    assert verdicts.get("scale", 0) > 0.3 * SCALE[1] / DT, verdicts
    assert verdicts.get("frozen", 0) + verdicts.get("yaw", 0) > 0.3 * FREEZE[1] / DT, verdicts
    assert tr["pairs_rejected"] > 0.5 * (SCALE[1] + FREEZE[1]) / DT
    rejected = status(client, keys, "inference")["odometry"]["fused"]["rejected"]
    assert rejected.get("scale", 0) > 0 and rejected.get("frozen", 0) + rejected.get("yaw", 0) > 0, rejected

    # While the robot moved inside a fault, the fused odometry dead-reckoned instead of following VIO.
    moving = {m.seq: abs(m.v_l + m.v_r) > 0.1 for m in fused_in.all()}
    t0 = fused_in.all()[0].seq
    for start, dur in (SCALE, FREEZE):
        lo, hi = t0 + int((start + 1.0) / DT), t0 + int((start + dur) / DT)  # 1 s for the check to see it
        inside = [o for o in fused_out.all() if lo <= o.seq < hi and moving.get(o.seq)]
        assert inside and np.mean([o.driven_by == "vio" for o in inside]) < 0.1
    # Healthy before the first fault: followed.
    before = [o for o in fused_out.all() if t0 + int(5 / DT) <= o.seq < t0 + int(SCALE[0] / DT)]
    assert np.mean([o.driven_by == "vio" for o in before]) > 0.97

"""Integration: router in-process, the four services as real processes, a short accelerated drive."""

from __future__ import annotations

import numpy as np
import pytest

from odomlearn.common.learning.snapshot import from_snapshot
from odomlearn.common.wire.keys import ODOM_SOURCES, Keys
from odomlearn.common.wire.messages import FusedSample, MetricsReport, Odometry, WeightSnapshot
from tests.conftest import Collector, alive, start_core, status, wait_for

pytestmark = pytest.mark.integration


def unexplained_fallbacks(steps: list[Odometry], stream: list[Odometry], T: int = 10) -> list[int]:
    """Seqs of fallback steps whose model window (the T samples up to them) had no gap in stream."""
    present = {o.seq for o in stream}
    return [o.seq for o in steps if o.fallback and all(o.seq - k in present for k in range(1, T))]


def test_end_to_end(services, client, stream_key):
    """With the run's stream key, as `odomlearn up` runs it: every sample and odometry carries its MAC."""
    keys = Keys(robot=services.robot)
    fused = Collector(client, keys.fused, FusedSample)
    weights = Collector(client, keys.weights, WeightSnapshot)
    corrected = Collector(client, keys.corrected, Odometry)
    wheel = Collector(client, keys.odom("wheel"), Odometry)
    ekf = Collector(client, keys.odom("ekf"), Odometry)
    fused_odom = Collector(client, keys.odom("fused"), Odometry)
    reports = Collector(client, keys.metrics, MetricsReport)
    start_core(services)
    wait_for(lambda: {"trainer", "inference", "metrics"} <= alive(client, keys), 60, what="services up")
    services.start("sensor_bridge", "--duration", "1200", "--speed", "8", "--seed", "3")  # outlasts the test

    # Fused samples arrive, in order, 25 Hz of sensor time.
    wait_for(lambda: len(fused.all()) > 100, 30, what="fused samples")
    seqs = [m.seq for m in fused.all()[:100]]
    assert seqs == list(range(seqs[0], seqs[0] + 100))
    assert np.allclose(np.diff([m.stamp for m in fused.all()[:100]]), 40e6, atol=1e3)

    # The weight version increases; snapshots are valid models.
    wait_for(lambda: len({w.version for w in weights.all()}) >= 3, 60, what="three snapshots")
    versions = [w.version for w in weights.all()]
    assert versions == sorted(versions) and len(set(versions)) == len(versions)
    from_snapshot(weights.all()[-1])

    # Corrected odometry switches from the wheel fallback to the model.
    wait_for(lambda: any(not o.fallback for o in corrected.all()), 30, what="model odometry")
    out = corrected.all()
    flags = [o.fallback for o in out]
    first_model = flags.index(False)
    assert first_model > 0 and all(flags[:first_model])
    # After the first model step every step is the model's, except while its window refills after
    # samples a busy machine shed (a gap in the outputs' seqs) and steps it found implausible (counted).
    implausible = status(client, keys, "inference")["counters"].get("model:implausible", 0)
    assert len(unexplained_fallbacks(out[first_model:], out)) <= implausible
    assert all(o.model_version == -1 for o in corrected.all()[:first_model])
    assert corrected.all()[-1].model_version >= 1

    # An inference service started late gets the latest snapshot by query before its first output.
    services.stop("inference")
    n_before = len(corrected.all())
    late = services.start("inference")
    wait_for(lambda: len(corrected.all()) > n_before + 30, 60, what="late inference output")
    late_out = corrected.all()[n_before:]
    # Its very first output already carries the queried snapshot's version; from the 10th sample on
    # (its window of T = 10 is full) every step is the model's.
    assert late_out[0].model_version >= 1
    implausible = status(client, keys, "inference")["counters"].get("model:implausible", 0)
    assert all(o.fallback for o in late_out[:9]) and len(unexplained_fallbacks(late_out[9:], late_out)) <= implausible
    assert late.poll() is None
    assert status(client, keys, "inference")["counters"].get("weights:from_query", 0) >= 1
    # Trainer and inference run the shared gyro-bias estimator live, from the VIO heading too.
    for name, b in (
        ("trainer", status(client, keys, "trainer")["gyro_bias"]),
        ("inference", status(client, keys, "inference")["odometry"]["gyro_bias"]),
    ):
        assert b["n_vio"] > 0 and np.isfinite(b["bias"]) and b["std"] > 0, (name, b)

    # Metrics reports arrive with all three sources, numbers and all.
    def full_report():
        r = reports.all()
        return r and all(r[-1].sources[s].se_xy is not None for s in ODOM_SOURCES)

    wait_for(full_report, 60, what="a report with SE for all four sources")
    rep = reports.all()[-1]
    assert set(rep.sources) == set(ODOM_SOURCES) == {"model", "wheel", "ekf", "fused"}
    for s in rep.sources.values():
        assert s.n_total > 0 and s.mate_xy is not None and np.isfinite(s.mate_xy)
    assert len(wheel.all()) > 0 and len(ekf.all()) > 0
    # Every odometry has a covariance; the fused one follows VIO (m-ATE of the VIO-driven samples ~ 0).
    assert all(o.covariance is not None for o in (*wheel.all()[-5:], *ekf.all()[-5:], *corrected.all()[-5:]))
    assert fused_odom.all() and {o.driven_by for o in fused_odom.all()} <= {"vio", "learned", "wheel"}
    assert rep.sources["fused"].mate_xy < rep.sources["wheel"].mate_xy
    # Everything the services took in was authenticated: not one MAC was missing or wrong.
    for name in ("trainer", "inference", "metrics"):
        c = status(client, keys, name)["counters"]
        assert not [k for k in c if k.endswith(("no_mac", "bad_mac"))] and c["fused:accepted"] > 0, (name, c)

    codes = services.stop_all()
    assert all(c == 0 for c in codes.values()), codes

"""Unit tests of the metrics service's logic (services/metrics/node.py), driven directly on a peer
session: the join of odometry with labels by seq in any arrival order, the bounded memory of
unmatched poses, the rolling window, the reset on a new bridge stream, and what a report holds."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from odomlearn.common.odometry import metrics
from odomlearn.common.wire.keys import ODOM_SOURCES, Keys
from odomlearn.common.wire.messages import FusedSample, MetricsReport, Odometry, Pose2D, SourceMetrics
from odomlearn.services.metrics.node import PENDING_LIMIT, Metrics
from tests.conftest import Collector, StreamTokens, make_fused, make_odom, wait_for

KEYS = Keys(robot="jackal")
T0 = 1_700_000_000 * 10**9  # ns
DT = 40_000_000  # 25 Hz
STREAM = 11


def gt(i: int) -> tuple[float, float, float]:
    """The VIO label of sample i: an arc at 0.5 m/s (0.02 m per sample), turning slowly."""
    th = 0.004 * i
    return (0.02 * i * math.cos(th / 2), 0.02 * i * math.sin(th / 2), math.remainder(th, 2 * math.pi))


def label(i: int, stream: int = STREAM, valid: bool = True) -> FusedSample:
    x, y, th = gt(i)
    return make_fused(
        stream=stream, seq=i, stamp=T0 + i * DT, label=Pose2D(x=x, y=y, theta=th) if valid else None, label_valid=valid
    )


def odom(i: int, error: tuple[float, float, float] = (0.0, 0.0, 0.0), src: str = "model", stream: int = STREAM, **kw):
    x, y, th = gt(i)
    pose = Pose2D(x=x + error[0], y=y + error[1], theta=math.remainder(th + error[2], 2 * math.pi))
    return make_odom(stream=stream, seq=i, stamp=T0 + i * DT, source=src, pose=pose, **kw)


@pytest.fixture
def node(peer):
    n = Metrics(peer, KEYS, window_s=2.0, lengths=(0.5,), table_every=1e9, rate=1e-9)
    n.bridges = StreamTokens(peer, KEYS)  # the stream tokens a running bridge would declare
    yield n
    n.close()
    n.bridges.close()


def feed(node: Metrics, msgs: list[FusedSample | Odometry]) -> int:
    """Hands messages to the node's inboxes as its subscribers would, arriving in real time (at their
    sensor stamps) from a live bridge, then runs one ingest()."""
    for m in msgs:
        if isinstance(m, FusedSample):
            node.bridges.only(m.stream)  # a sample of a new stream: that bridge is the one alive now
            node.fused.put(m, at=m.stamp * 1e-9)
        else:
            if not node.bridges.tokens:
                node.bridges.add(m.stream)
            node.odom[m.source].put(m, at=m.stamp * 1e-9)
    return node.ingest()


def scale_error(i: int) -> tuple[float, float, float]:
    """A 5 % longer path than the labels' (in x and y), no heading error."""
    x, y, _ = gt(i)
    return (0.05 * x, 0.05 * y, 0.0)


def mean_xy_error(indices) -> float:
    return float(np.mean([math.hypot(*scale_error(i)[:2]) for i in indices]))


N = 100


def order_labels_first(node):
    feed(node, [label(i) for i in range(N)])
    feed(node, [odom(i, scale_error(i)) for i in range(N)])


def order_odometry_first(node):
    feed(node, [odom(i, scale_error(i)) for i in range(N)])
    feed(node, [label(i) for i in range(N)])


def order_odometry_ahead(node):
    """Odometry 20 samples ahead of the labels, both arriving in batches of 10."""
    for k in range(0, N + 20, 10):
        batch = [odom(i, scale_error(i)) for i in range(k, min(k + 10, N))]
        batch += [label(i) for i in range(k - 20, k - 10) if 0 <= i < N]
        feed(node, batch)


@pytest.mark.parametrize("arrive", [order_labels_first, order_odometry_first, order_odometry_ahead])
def test_join_by_seq_whatever_arrives_first(node, arrive):
    arrive(node)
    rep = node.report().sources["model"]
    assert rep.n_total == N
    assert rep.mate_xy == pytest.approx(mean_xy_error(range(N)), rel=1e-9)
    assert rep.mate_theta == pytest.approx(0.0, abs=1e-12)
    assert node.pending["model"] == {}  # everything joined, nothing left waiting
    # The rolling window holds the last 2 s (51 samples at 25 Hz, both ends included): its SE is
    # that of those poses.
    g = np.array([gt(i) for i in range(N - 51, N)])
    e = np.array([(p.x, p.y, p.theta) for p in (odom(i, scale_error(i)).pose for i in range(N - 51, N))])
    se_xy, se_th, n_seg = metrics.segment_error_count(g, e, (0.5,))
    assert (rep.n_window, rep.n_segments) == (51, n_seg) and n_seg > 0
    assert (rep.se_xy, rep.se_theta) == pytest.approx((se_xy, se_th), abs=1e-12) and rep.se_xy > 0
    assert node.report().sources["wheel"] == SourceMetrics()  # no wheel odometry: nothing scored


def test_sources_are_joined_independently(node):
    feed(node, [label(i) for i in range(N)])
    feed(node, [odom(i, (0.1, 0.0, 0.0), src="wheel") for i in range(N)])
    feed(node, [odom(i, (0.0, 0.0, 0.2), src="ekf") for i in range(0, N, 2)])
    rep = node.report().sources
    assert (rep["wheel"].n_total, rep["wheel"].mate_xy, rep["wheel"].mate_theta) == pytest.approx((N, 0.1, 0.0))
    assert (rep["ekf"].n_total, rep["ekf"].mate_xy, rep["ekf"].mate_theta) == pytest.approx((N / 2, 0.0, 0.2))
    assert rep["model"].n_total == 0


def test_samples_without_a_label_are_not_scored(node):
    invalid = set(range(30, 40))
    feed(node, [label(i, valid=i not in invalid) for i in range(N)])
    feed(node, [odom(i, scale_error(i)) for i in range(N)])
    rep = node.report().sources["model"]
    assert rep.n_total == N - len(invalid)
    assert rep.mate_xy == pytest.approx(mean_xy_error(i for i in range(N) if i not in invalid), rel=1e-9)
    assert set(node.pending["model"]) == invalid  # still waiting (until the pending limit)


def test_duplicate_odometry_is_scored_once(node):
    feed(node, [label(i) for i in range(10)])
    feed(node, [odom(i, (0.1, 0.0, 0.0)) for i in range(10)] + [odom(9, (5.0, 0.0, 0.0))])
    rep = node.report().sources["model"]
    assert (rep.n_total, rep.mate_xy) == pytest.approx((10, 0.1))
    assert node.counters.snapshot()["odom/model:rejected:out_of_order"] == 1


def test_unmatched_poses_are_forgotten_past_the_pending_limit(node):
    n = PENDING_LIMIT + 100
    feed(node, [odom(i) for i in range(20)])  # odometry whose labels never come
    feed(node, [label(i, valid=i >= 20) for i in range(n)])  # labels no odometry ever joins
    assert len(node.labels) <= PENDING_LIMIT + 1 and min(node.labels) >= n - 1 - PENDING_LIMIT
    assert node.pending["model"] == {}  # seq 0..19 lie beyond the limit: forgotten
    # Odometry that arrives later than the limit is not joined, not even with a label it once had ...
    feed(node, [odom(i) for i in range(20, 40)])
    assert node.report().sources["model"].n_total == 0 and node.pending["model"] == {}
    # ... while odometry within the limit still is.
    feed(node, [odom(i) for i in range(n - 10, n)])
    assert node.report().sources["model"].n_total == 10


def test_rolling_window_keeps_the_last_window_s_of_sensor_time(node):
    n = 250  # 10 s
    feed(node, [label(i) for i in range(n)])
    feed(node, [odom(i, (0.3, 0.4, 0.0) if i < n // 2 else (0.0, 0.0, 0.0)) for i in range(n)])
    rep = node.report().sources["model"]
    assert rep.n_total == n and rep.mate_xy == pytest.approx(0.25)  # m-ATE since start: 0.5 m half the time
    assert rep.n_window == 51 and rep.n_segments > 0  # the window: the last 2 s, where odometry is exact
    assert rep.se_xy == pytest.approx(0.0, abs=1e-9)
    assert [w[0] for w in node.tracks["model"].window] == [T0 + i * DT for i in range(n - 51, n)]
    # Odometry stops, labels go on: after 2 s more the window is empty, the m-ATE stays.
    feed(node, [label(i) for i in range(n, n + 51)])
    rep = node.report().sources["model"]
    assert rep.n_window == 0 and rep.se_xy is None and rep.n_total == n and rep.mate_xy == pytest.approx(0.25)


def test_a_new_bridge_stream_resets_everything(node):
    feed(node, [label(i, stream=1) for i in range(N)])
    feed(node, [odom(i, (1.0, 0.0, 0.0), stream=1) for i in range(N)])
    assert node.report().sources["model"].n_total == N
    # The bridge restarts: a new stream id, seq from 0 again, the robot somewhere else.
    feed(node, [label(i, stream=2) for i in range(50)])
    assert node.report().sources["model"] == SourceMetrics()  # the old stream's scores are gone
    feed(node, [odom(i, stream=2) for i in range(50)])
    rep = node.report().sources["model"]
    assert (rep.n_total, rep.mate_xy) == (50, 0.0)
    # The old stream's labels are gone too: new odometry of seq 60..69 waits for the new labels
    # instead of being joined with the old stream's labels of the same seq.
    feed(node, [odom(i, (1.0, 0.0, 0.0), stream=2) for i in range(60, 70)])
    assert node.report().sources["model"].n_total == 50
    feed(node, [label(i, stream=2) for i in range(50, 70)])
    assert node.report().sources["model"].n_total == 60
    assert node.counters.snapshot()["fused:stream_restarts"] == 1


def test_report_contents(node, peer):
    reports = Collector(peer, KEYS.metrics, MetricsReport)
    first = node.report()
    assert first.seq == 1 and first.stamp == 0 and first.model_version == -1
    assert set(first.sources) == set(ODOM_SOURCES) and all(s == SourceMetrics() for s in first.sources.values())
    feed(node, [label(i) for i in range(20)])
    feed(node, [odom(i, fallback=True) for i in range(10)])  # wheel fallback: no model version yet
    assert node.report().model_version == -1
    feed(node, [odom(i, fallback=False, model_version=3) for i in range(10, 15)])
    feed(node, [odom(i, fallback=True, model_version=4) for i in range(15, 20)])  # a fallback step's version
    node.publish()
    rep = wait_for(lambda: reports.all(), 5, what="the published report")[-1]
    assert rep == node.last_report
    assert rep.robot == "jackal" and rep.seq == 3 and rep.stamp == T0 + 19 * DT
    assert rep.window_s == 2.0 and rep.segment_lengths == [0.5]
    assert rep.model_version == 3  # the version of the last step the model made, not of a fallback
    assert rep.sources["model"].n_total == 20

    # The status answer says what has been ingested (a demo waits for it before its final table).
    replies = peer.get(KEYS.status("metrics"), timeout=5.0)
    reply = wait_for(lambda: (node.ingest(), replies.try_recv())[1], 5, what="a status answer")
    st = msgpack.unpackb(reply.ok.payload.to_bytes())
    assert st["last_seq"] == {"samples": 19, "odom/model": 19, "odom/wheel": -1, "odom/ekf": -1, "odom/fused": -1}
    assert st["report_seq"] == 3


def test_late_odometry_of_the_old_stream_is_not_joined_with_the_new_labels(node):
    feed(node, [label(i, stream=1) for i in range(N)])
    feed(node, [odom(i, stream=1) for i in range(50)])
    feed(node, [label(i, stream=2) for i in range(10)])  # the bridge restarted
    feed(node, [odom(i, (1.0, 0.0, 0.0), stream=1) for i in range(50, 60)])  # still in flight from before
    feed(node, [label(i, stream=2) for i in range(10, 60)])
    assert node.report().sources["model"].n_total == 0  # no odometry of the new stream has arrived


def fused_odom(i: int, outage: range, error=(0.0, 0.0, 0.0), cov=1e-4) -> Odometry:
    """The fused odometry: VIO-driven outside `outage`, dead-reckoned (with `error`) inside it."""
    dark = i in outage
    return odom(
        i,
        error if dark else (0.0, 0.0, 0.0),
        src="fused",
        driven_by="learned" if dark else "vio",
        vio_age=(i - outage.start + 1) * 0.04 if dark else 0.0,
        correction_pending=None if dark else Pose2D(x=0.0, y=0.0, theta=0.0),
        delta=Pose2D(x=0.02, y=0.0, theta=0.004),
        covariance=[cov, 0.0, 0.0, 0.0, cov, 0.0, 0.0, 0.0, cov],
    )


def test_outages_time_and_every_source_error_at_their_end(node):
    long, short = range(100, 350), range(400, 410)  # 10 s and 0.4 s without VIO
    dark = set(long) | set(short)
    n = 450
    end = long.stop  # the first VIO pose after the long outage
    feed(node, [label(i, valid=i not in dark) for i in range(n)])
    msgs = [
        fused_odom(i, long if i in long else short, error=(0.3, 0.0, 0.0) if i in long else (0.0, 0.0, 0.0))
        for i in range(n)
    ]
    feed(node, msgs)
    feed(node, [odom(i, (1.0, 0.0, 0.1) if i == end else (0.0, 0.0, 0.0), src="wheel") for i in range(n)])
    # The EKF drifted 5 m before the outage and not at all during it: it dead-reckoned the outage perfectly.
    feed(node, [odom(i, (5.0, 0.0, 0.0), src="ekf") for i in range(n)] + [odom(i, src="model") for i in range(n)])
    rep = node.report()
    assert rep.n_outages == 2 and rep.outage_s == pytest.approx((len(long) + len(short)) * 0.04, abs=1e-9)
    assert len(rep.outages) == 1  # only the long one is listed (outage_min 5 s)
    o = rep.outages[0]
    assert o.duration_s == pytest.approx((len(long) + 1) * 0.04) and o.end == T0 + end * DT
    assert o.distance_m == pytest.approx(0.02 * len(long))
    # At `end` the fused pose is VIO's (the correction begins there in the real service; here the
    # message says so), the wheel odometry is 1 m off; every source is dead-reckoned from VIO's pose
    # at the outage's begin, so what counts is its error across the outage, not since the start.
    assert o.errors["wheel"].xy == pytest.approx(1.0) and o.errors["wheel"].theta == pytest.approx(0.1)
    assert o.errors["fused"].xy == pytest.approx(0.0, abs=1e-12) and o.errors["ekf"].xy == pytest.approx(0.0, abs=1e-12)
    assert o.errors["wheel"].nees is None and o.errors["fused"].nees == pytest.approx(0.0, abs=1e-9)
    assert MetricsReport.model_validate(rep.model_dump()) == rep


def test_gaps_left_by_shedding_inference_are_scored_not_rejected(node):
    """Inference under load sheds samples (newest first): its odometry jumps 150 seqs within a few
    ms. The samples exist (metrics has their labels), so the odometry after the gap is scored."""
    feed(node, [label(i) for i in range(300)])
    t = T0 * 1e-9  # the odometry arrives back to back, 1 ms apart, whatever its seqs
    for k, i in enumerate([*range(100), *range(250, 300)]):
        node.odom["model"].put(odom(i), at=t + 0.001 * k)
    node.ingest()
    counts = node.counters.snapshot()
    assert "odom/model:rejected:jump" not in counts and counts["odom/model:missing"] == 150
    assert node.tracks["model"].n == 150

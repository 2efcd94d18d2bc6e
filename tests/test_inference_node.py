"""Unit tests of the inference service's logic (services/inference/node.py), driven directly on a peer
session: what each published Odometry says about where its step came from (the wheel fallback while
no snapshot is loaded, while the window fills, after a lost sample), which model version made it, the
covariances, and where the odometries are anchored."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import zenoh

from odomlearn.common.learning.model import ModelConfig, build_model
from odomlearn.common.learning.normalization import Normalizer
from odomlearn.common.learning.snapshot import to_snapshot
from odomlearn.common.odometry.kinematics import arc_deltas, wheel_twist
from odomlearn.common.odometry.robot import default_robot
from odomlearn.common.odometry.se2 import integrate
from odomlearn.common.wire import codec
from odomlearn.common.wire.keys import ODOM_SOURCES, Keys
from odomlearn.common.wire.messages import FusedSample, Odometry, Pose2D, WeightSnapshot
from odomlearn.services.inference.node import Inference
from tests.conftest import Collector, StreamTokens, make_fused, signed, trusted, wait_for

KEYS = Keys(robot="jackal")
ROBOT = default_robot()
T = ModelConfig.for_robot(ROBOT).T  # the model's window: its first full window ends at sample T - 1
T0 = 1_700_000_000 * 10**9
DT = 40_000_000
START = (1.0, 2.0, 0.5)  # the first sample's VIO pose


def snapshot(version: int, robot: str = "jackal", **cfg) -> WeightSnapshot:
    """A valid snapshot of a freshly initialised model (its output differs from the wheels'), signed by
    the trainer key the node trusts."""
    torch.manual_seed(version)
    c = replace(ModelConfig.for_robot(ROBOT), **cfg)
    norm = Normalizer(
        np.zeros(c.C, np.float32), np.ones(c.C, np.float32), np.zeros(3, np.float32), np.full(3, 0.01, np.float32)
    )
    return signed(to_snapshot(build_model(c), c, norm, robot=robot, version=version, step=10, samples_seen=320))


def samples(n: int, first_seq: int = 0, stream: int = 7, labelled: bool = True) -> list[FusedSample]:
    """A gentle curve whose gyro turns faster than the wheels say (slip); the VIO label (START) on the
    first sample only, unless labelled=False."""
    out = []
    for k in range(n):
        i = first_seq + k
        v_l, v_r = 0.4 + 0.05 * math.sin(0.3 * i), 0.5 + 0.05 * math.cos(0.2 * i)
        wz = (v_r - v_l) / ROBOT.track_eff + 0.1
        label = Pose2D(x=START[0], y=START[1], theta=START[2]) if (labelled and k == 0) else None
        out.append(
            make_fused(
                stream=stream,
                seq=i,
                stamp=T0 + i * DT,
                v_l=v_l,
                v_r=v_r,
                wz=wz,
                label=label,
                label_valid=label is not None,
            )
        )
    return out


class Outputs:
    """The three odometries the node publishes, collected on the same peer session."""

    def __init__(self, session: zenoh.Session) -> None:
        self.by_source = {s: Collector(session, KEYS.odom(s), Odometry) for s in ODOM_SOURCES}

    def wait(self, n: int) -> dict[str, list[Odometry]]:
        """Every source's messages once each has n of them."""
        return wait_for(
            lambda: (
                (got := {s: c.all() for s, c in self.by_source.items()})
                and all(len(v) >= n for v in got.values())
                and got
            ),
            10,
            what=f"{n} odometries of every source",
        )


@pytest.fixture
def node(peer):
    n = Inference(peer, KEYS, ROBOT, trusted=trusted(), query_timeout=0.1)
    yield n
    n.close()


@pytest.fixture
def outputs(peer):
    return Outputs(peer)


def load(node: Inference, peer: zenoh.Session, snap: WeightSnapshot) -> None:
    """Publishes a snapshot on the weights key, as the trainer does, and lets the node load it."""
    before = node.counters.snapshot().get("weights:accepted", 0)
    peer.put(KEYS.weights, codec.encode(snap), encoding=zenoh.Encoding(codec.encoding_for(WeightSnapshot)))
    wait_for(lambda: node.counters.snapshot().get("weights:accepted", 0) > before, 5, what="the snapshot")
    node._load_pending_snapshots()


def handle(node: Inference, msgs: list[FusedSample]) -> None:
    for m in msgs:
        node.handle(m)


def pose(o: Odometry) -> tuple[float, float, float]:
    return (o.pose.x, o.pose.y, o.pose.theta)


def delta(o: Odometry) -> tuple[float, float, float]:
    return (o.delta.x, o.delta.y, o.delta.theta)


def prior_delta(s: FusedSample) -> tuple[float, float, float]:
    """The kinematic fallback of a sample while the gyro-bias estimate is 0 (no standstill, no VIO
    heading yet): the wheels' translation along an arc with the gyro's turn."""
    dt = ROBOT.sample_period
    v, _ = wheel_twist(s.v_l, s.v_r, ROBOT.track_eff)
    return tuple(float(x) for x in arc_deltas(v * dt, s.wz * dt))


def test_without_a_snapshot_the_model_is_the_flagged_kinematic_fallback(node, outputs):
    msgs = samples(30)
    handle(node, msgs)
    out = outputs.wait(30)
    model, wheel = out["model"], out["wheel"]
    assert all(o.fallback and o.model_version == -1 for o in model)
    # The gyro-wheel prior of each sample, integrated from the anchor.
    prior = [prior_delta(s) for s in msgs[1:]]
    np.testing.assert_allclose([delta(o) for o in model[1:]], prior, atol=1e-12)
    np.testing.assert_allclose([pose(o) for o in model], integrate(START, np.array(prior)), atol=1e-9)
    # Wheel odometry: the robot description's wheel deltas, integrated from the anchor by se2.integrate.
    d = np.array([ROBOT.wheel_deltas(s.v_l, s.v_r) for s in msgs[1:]])
    np.testing.assert_allclose([pose(o) for o in wheel], integrate(START, d), atol=1e-9)
    for src in ("wheel", "ekf"):  # only the model stream carries the flag and a version
        assert not any(o.fallback for o in out[src]) and all(o.model_version == -1 for o in out[src])


@pytest.mark.parametrize("labelled", [True, False], ids=["first sample labelled", "no label at first"])
def test_every_source_is_anchored_at_the_first_vio_pose(node, outputs, labelled):
    msgs = samples(5, labelled=labelled)
    later = Pose2D(x=50.0, y=-50.0, theta=-2.0)  # a VIO pose after the first sample does not move the anchor
    msgs[2] = msgs[2].model_copy(update={"label": later, "label_valid": True})
    handle(node, msgs)
    out = outputs.wait(5)
    start = START if labelled else (0.0, 0.0, 0.0)
    for src in ODOM_SOURCES:
        first = out[src][0]
        assert pose(first) == pytest.approx(start, abs=1e-12) and delta(first) == (0.0, 0.0, 0.0), src
        assert all(math.dist(pose(o)[:2], start[:2]) < 0.2 for o in out[src]), src  # 5 steps of ~2 cm


def test_outputs_carry_the_samples_identity(node, outputs):
    msgs = samples(4, first_seq=100, stream=99)
    handle(node, msgs)
    out = outputs.wait(4)
    for src in ODOM_SOURCES:
        assert [(o.robot, o.source, o.stream, o.seq, o.stamp) for o in out[src]] == [
            ("jackal", src, 99, s.seq, s.stamp) for s in msgs
        ]
        assert all((o.frame_id, o.child_frame_id) == ("odom", "base_link") for o in out[src])


def test_a_snapshot_takes_over_once_the_window_is_full(node, outputs, peer):
    load(node, peer, snapshot(3))
    calls = []
    predict = node.predictor.predict
    node.predictor.predict = lambda w: calls.append(w.copy()) or predict(w)
    msgs = samples(2 * T)
    handle(node, msgs)
    out = outputs.wait(2 * T)
    model, wheel = out["model"], out["wheel"]
    # The anchor and the samples before the first full window are the kinematic fallback's, flagged,
    # but already carry the loaded version; from sample T-1 on every step is the model's.
    assert [o.fallback for o in model] == [True] * (T - 1) + [False] * (T + 1)
    assert all(o.model_version == 3 for o in model)
    assert all(o.model_version == -1 and not o.fallback for src in ("wheel", "ekf") for o in out[src])
    np.testing.assert_allclose(
        [delta(o) for o in model[1 : T - 1]], [prior_delta(s) for s in msgs[1 : T - 1]], atol=1e-12
    )
    # A model step is the predictor's output for the last T samples, composed onto the pose.
    assert len(calls) == T + 1
    for k, i in enumerate(range(T - 1, 2 * T)):
        window = np.array([s.u() for s in msgs[i - T + 1 : i + 1]], dtype=np.float32)
        np.testing.assert_array_equal(calls[k], window)
        assert delta(model[i]) == pytest.approx(tuple(predict(window)), abs=1e-12)
        assert delta(model[i]) != pytest.approx(delta(wheel[i]), abs=1e-6)  # the model is not the wheels
    np.testing.assert_allclose(
        [pose(o) for o in model[T - 2 :]], integrate(pose(model[T - 2]), [delta(o) for o in model[T - 1 :]]), atol=1e-9
    )
    assert node.latency.count == T + 1


def test_a_lost_sample_falls_back_until_the_window_refills(node, outputs, peer):
    load(node, peer, snapshot(3))
    first = samples(T + 2)
    after_gap = samples(T + 1, first_seq=first[-1].seq + 2, labelled=False)  # one sample lost
    handle(node, first + after_gap)
    model = outputs.wait(len(first) + len(after_gap))["model"]
    flags = [o.fallback for o in model]
    assert flags[: len(first)] == [True] * (T - 1) + [False] * 3
    # The sample after the gap starts a new window: T - 1 wheel steps, then the model again.
    assert flags[len(first) :] == [True] * (T - 1) + [False] * 2
    assert all(o.model_version == 3 for o in model)


def test_model_version_follows_newer_snapshots_only(node, outputs, peer):
    load(node, peer, snapshot(3))
    handle(node, samples(T))
    load(node, peer, snapshot(5))
    handle(node, samples(2, first_seq=T))
    loaded = node.predictor
    load(node, peer, snapshot(4))  # older than the loaded one: ignored
    load(node, peer, snapshot(5))  # the same version again: ignored too
    handle(node, samples(2, first_seq=T + 2))
    model = outputs.wait(T + 4)["model"]
    assert [o.model_version for o in model] == [3] * T + [5] * 4
    assert not any(o.fallback for o in model[T - 1 :])
    assert node.counters.snapshot()["weights:stale"] == 2 and node.predictor is loaded


def test_snapshots_for_another_robot_are_refused(node, outputs, peer):
    peer.put(
        KEYS.weights,
        codec.encode(snapshot(8, robot="husky")),
        encoding=zenoh.Encoding(codec.encoding_for(WeightSnapshot)),
    )
    wait_for(lambda: node.counters.snapshot().get("weights:rejected:wrong_robot"), 5, what="the husky snapshot")
    other_prior = snapshot(9, track_eff=ROBOT.track_eff * 1.2)  # named for this robot, made for another's geometry
    peer.put(KEYS.weights, codec.encode(other_prior), encoding=zenoh.Encoding(codec.encoding_for(WeightSnapshot)))
    wait_for(lambda: node.counters.snapshot().get("weights:accepted"), 5, what="the second snapshot")
    node._load_pending_snapshots()
    assert node.predictor is None
    assert node.counters.snapshot()["weights:rejected:architecture_mismatch"] == 1
    handle(node, samples(T + 1))
    assert all(o.fallback and o.model_version == -1 for o in outputs.wait(T + 1)["model"])


def test_every_source_has_a_covariance_that_grows_open_loop(node, outputs):
    handle(node, samples(20))
    out = outputs.wait(20)
    for src in ODOM_SOURCES:
        for o in out[src]:
            cov = np.array(o.covariance).reshape(3, 3)
            np.testing.assert_allclose(cov, cov.T, atol=1e-15)
            assert np.all(np.linalg.eigvalsh(cov) >= 0), src
        # Open loop after the first sample (the only VIO pose): the position uncertainty grows.
        var_xy = [o.covariance[0] + o.covariance[4] for o in out[src][1:]]
        assert all(b > a for a, b in zip(var_xy, var_xy[1:])), src
    # The EKF publishes its path's fitted error model (before any fit: the prior's VIO noise), not its P.
    assert out["ekf"][0].covariance == pytest.approx([1e-5, 0, 0, 0, 1e-5, 0, 0, 0, 1e-5])
    assert out["ekf"][0].covariance == out["wheel"][0].covariance
    fused = out["fused"]
    assert fused[0].driven_by == "vio" and fused[0].vio_age == 0.0
    assert all(o.driven_by == "wheel" and o.fallback and o.vio_age > 0 for o in fused[1:])  # no model loaded


def test_spin_once_drops_duplicates_and_old_samples(node, outputs, peer):
    bridge = StreamTokens(peer, KEYS)
    bridge.only(7)  # the stream's publisher is alive
    msgs = samples(6)
    enc = zenoh.Encoding(codec.encoding_for(FusedSample))
    for m in msgs[:4] + [msgs[3], msgs[1]] + msgs[4:]:  # a duplicate and an old one on the wire
        peer.put(KEYS.fused, codec.encode(m), encoding=enc)
    wait_for(lambda: node.counters.snapshot().get("fused:accepted") == 8, 5, what="8 samples in the inbox")
    wait_for(lambda: (node.spin_once(timeout=0.01), node.counters.snapshot().get("published"))[1] == 6, 5)
    assert [o.seq for o in outputs.wait(6)["model"]] == [0, 1, 2, 3, 4, 5]
    assert node.counters.snapshot()["fused:rejected:out_of_order"] == 2
    bridge.close()


def test_a_backlog_is_one_model_call_and_only_its_newest_late_sample_is_published(node, outputs, peer):
    """A backlog keeps every sample's motion *and* its model prediction: one batched call for all
    of its windows, the same steps as one sample at a time; late samples behind a newer one in hand
    are integrated but not published, the newest always is."""
    load(node, peer, snapshot(3))
    msgs = samples(40)
    handle(node, msgs[:20])  # on time, one by one
    batch_calls, predict_batch = [], node.predictor.predict_batch
    node.predictor.predict_batch = lambda w: batch_calls.append(len(w)) or predict_batch(w)
    late = set(range(20, 35))
    node.handle_many([(m, m.seq in late) for m in msgs[20:]])  # a backlog of 20, its first 15 late
    model = outputs.wait(40 - 15)["model"]
    assert [o.seq for o in model] == list(range(20)) + list(range(35, 40))  # late 20–34 had 35 in hand
    assert batch_calls == [20]
    # Every step is the model's, as one sample at a time would have it: the pose after the backlog
    # is the one-by-one integration of the predictions for the same windows.
    assert not any(o.fallback for o in model[T - 1 :])
    u = np.array([s.u() for s in msgs], dtype=np.float32)
    steps = [tuple(predict_batch(u[None, i - T + 1 : i + 1])[0]) for i in range(20, 40)]
    np.testing.assert_allclose(pose(model[-1]), integrate(pose(model[19]), steps)[-1], atol=1e-9)
    smp = node._samples()
    assert smp["integrated"] == 40 and smp["unpublished"] == 15
    assert node.latency.count == 40 - (T - 1)


def test_an_outage_boundary_is_published_even_inside_a_late_backlog(node, outputs):
    """The sample at which the fused odometry leaves VIO is published though late and not the
    newest: consumers see every outage begin and end where it happened."""
    plain = samples(60, labelled=False)
    path = integrate(START, [prior_delta(m) for m in plain[1:]])  # VIO that agrees with the sensors
    msgs = [  # VIO on the first 30 samples, then dark
        m.model_copy(update=dict(label=Pose2D(x=p[0], y=p[1], theta=p[2]), label_valid=True)) if m.seq < 30 else m
        for m, p in zip(plain, path)
    ]
    handle(node, msgs[:20])
    node.handle_many([(m, True) for m in msgs[20:]])
    wait_for(lambda: outputs.by_source["fused"].all()[-1].seq == 59, 5, what="the backlog's newest")
    fused = outputs.by_source["fused"].all()
    dark = [o for o in fused if o.driven_by != "vio"]
    assert dark and 30 <= dark[0].seq < 59  # the outage's first estimate, published from inside the backlog
    assert node.odom.fused.in_outage and node._samples()["unpublished"] >= 20


def test_a_late_joiner_gets_the_latest_snapshot_by_query(peer, outputs):
    snap = codec.encode(snapshot(6))
    enc = zenoh.Encoding(codec.encoding_for(WeightSnapshot))
    trainer = peer.declare_queryable(KEYS.weights, lambda q: q.reply(KEYS.weights, snap, encoding=enc))
    node = Inference(peer, KEYS, ROBOT, trusted=trusted(), query_timeout=5.0)
    try:
        assert node.predictor is not None and node.predictor.version == 6
        assert node.counters.snapshot()["weights:from_query"] == 1
        handle(node, samples(1))
        assert outputs.wait(1)["model"][0].model_version == 6  # its very first output
    finally:
        node.close()
        trainer.undeclare()

"""The online learner: arrival-order mini-batches, frozen normalisation, learning, checkpoint resume."""

import copy
import math
import os
import tempfile

import numpy as np
import pytest
import torch

from odomlearn.common.learning.model import ModelConfig
from odomlearn.common.learning.online import OnlineConfig, OnlineLearner, WeightAverage
from odomlearn.common.learning.snapshot import from_snapshot
from odomlearn.common.odometry import se2
from odomlearn.common.wire.messages import FusedSample, Pose2D


def kinematic_stream(n: int, seed: int = 0, track: float = 0.56):
    """Wheel speeds that drive a robot, labels from exact unicycle kinematics: a learnable mapping."""
    rng = np.random.default_rng(seed)
    v = np.clip(np.cumsum(rng.normal(0, 0.02, n)), -0.4, 0.4)
    w = np.clip(np.cumsum(rng.normal(0, 0.05, n)), -1, 1)
    deltas = np.stack([v * 0.04, np.zeros(n), w * 0.04], axis=1)
    poses = se2.integrate([0, 0, 0], deltas)[1:]
    for i in range(n):
        vl, vr = v[i] - w[i] * track / 2, v[i] + w[i] * track / 2
        yield FusedSample(
            robot="r",
            seq=i,
            stamp=(i + 1) * 40_000_000,
            v_l=vl,
            v_r=vr,
            ax=0,
            ay=v[i] * w[i],
            az=9.81,
            wx=0,
            wy=0,
            wz=w[i],
            label=Pose2D(x=poses[i, 0], y=poses[i, 1], theta=poses[i, 2]),
            label_valid=bool(i % 97 != 0),
        )


def test_learns_in_arrival_order_and_loss_drops():
    learner = OnlineLearner(ModelConfig(), OnlineConfig(lr=1e-3, warmup=64))
    losses = []
    for s in kinematic_stream(4000):
        learner.add(s)
        while learner.ready():
            losses.append(learner.step())
    assert learner.steps == len(losses) > 100
    assert np.mean(losses[-20:]) < 0.5 * np.mean(losses[:20])
    assert learner.norm is not None and len(learner.pending) < 32


def test_no_step_before_warmup_and_a_batch():
    learner = OnlineLearner(ModelConfig(), OnlineConfig(warmup=100))
    for s in kinematic_stream(60):
        learner.add(s)
    assert not learner.ready() and learner.norm is None


def test_checkpoint_resumes_exactly(tmp_path):
    cfg = OnlineConfig(warmup=64)
    a = OnlineLearner(ModelConfig(), cfg)
    stream = list(kinematic_stream(1200))
    for s in stream[:800]:
        a.add(s)
        a.train_available()
    path = str(tmp_path / "t.ckpt")
    a.save_checkpoint(path, version=3)
    b = OnlineLearner(ModelConfig(), cfg)
    assert b.load_checkpoint(path) == 3
    assert (b.steps, b.samples_seen) == (a.steps, a.samples_seen)
    # The optimiser state came back too: the same next steps leave the same weights. (Pairs still
    # waiting for a batch or for their labels' verdict are not checkpointed; hand them over so both
    # continue alike.)
    b.pending, b.intake = copy.deepcopy(a.pending), copy.deepcopy(a.intake)
    for learner in (a, b):
        torch.manual_seed(0)  # dropout masks
        for s in stream[800:1000]:
            learner.add(s)
            learner.train_available()
    assert a.steps == b.steps > 0
    for p, q in zip(a.model.parameters(), b.model.parameters()):
        assert torch.equal(p, q)


def test_snapshot_predicts_like_the_learner():
    learner = OnlineLearner(ModelConfig(), OnlineConfig(warmup=64))
    for s in kinematic_stream(300):
        learner.add(s)
        learner.train_available()
    model, cfg, norm = from_snapshot(learner.snapshot("r", 1), ModelConfig())
    x = torch.randn(3, 10, 8)
    published = learner.published_model()
    # The default heading is "auto": this short stream cannot support the network's dθ, so the
    # snapshot carries the gyro's (its dθ row zeroed); dx and dy are the learner's published weights'.
    assert cfg.heading == "gyro"
    assert torch.allclose(model(x)[:, :2], published(x)[:, :2]) and torch.all(model(x)[:, 2] == 0)
    assert published is not learner.model  # the weights' average, not the raw weights


def test_weight_average_is_an_ema_of_the_trained_weights():
    """The published weights follow the raw ones with the documented decay; without averaging
    they are the raw ones; a checkpoint brings the average back."""
    raw = OnlineLearner(ModelConfig(), OnlineConfig(warmup=64, average_steps=0))
    avg = OnlineLearner(ModelConfig(), OnlineConfig(warmup=64, average_steps=20, average_after=5))
    stream = list(kinematic_stream(900))
    torch.manual_seed(5)  # the same dropout masks for both runs
    for s in stream:
        raw.add(s)
        raw.train_available()
    torch.manual_seed(5)
    expected = [p.detach().clone() for p in avg.model.parameters()]
    for s in stream:
        avg.add(s)
        while avg.ready():
            avg.step()
            n = avg.average.n
            assert n == max(avg.average.updates - 5, 0)
            w = 1.0 / min(n, 20) if n else 1.0  # the raw weights for the first 5 steps
            expected = [e + w * (p.detach() - e) for e, p in zip(expected, avg.model.parameters())]
    assert avg.steps == raw.steps > 20
    assert raw.published_model() is raw.model
    for p, q in zip(raw.model.parameters(), avg.model.parameters()):  # averaging never changes training
        assert torch.equal(p, q)
    for e, p in zip(expected, avg.published_model().parameters()):
        assert torch.allclose(e, p, atol=1e-6)
    assert any(not torch.allclose(p, q) for p, q in zip(avg.published_model().parameters(), avg.model.parameters()))
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "ckpt.pt")
        avg.save_checkpoint(path, version=3)
        again = OnlineLearner(ModelConfig(), OnlineConfig(warmup=64, average_steps=20, average_after=5))
        assert again.load_checkpoint(path) == 3
        assert again.average.n == avg.average.n
        for p, q in zip(again.published_model().parameters(), avg.published_model().parameters()):
            assert torch.equal(p, q)


def test_polynomial_decay_average_weights_steps_by_their_power():
    """average_eta: after k updates the average weighs update j by ∏ of the later decays, which for
    w_k = (eta + 1) / (k + eta) is proportional to (j)(j+1)…(j+eta−1) ~ j^eta (Shamir & Zhang 2013);
    with eta 0 it is the plain mean, and the exponential tail (1/steps) takes over once it is larger."""
    lin = torch.nn.Linear(1, 1, bias=False)
    k_total = 12
    for eta, steps in ((0.0, 1000), (2.0, 1000), (2.0, 5)):
        with torch.no_grad():
            lin.weight.fill_(1.0)
        avg = WeightAverage(lin, steps, 0, eta=eta)
        weights = []
        for k in range(1, k_total + 1):
            with torch.no_grad():
                lin.weight.fill_(float(k))  # update k's weight is k: the average is Σ c_j·j
            avg.update(lin)
            weights.append(max((eta + 1) / (k + eta), 1 / steps))
        c = [w * math.prod(1 - v for v in weights[j:]) for j, w in enumerate(weights, start=1)]
        assert math.isclose(sum(c), 1.0, rel_tol=1e-9)  # the first update's weight is 1: no start value left
        expected = sum(cj * j for j, cj in enumerate(c, start=1))
        assert float(avg.model.weight) == pytest.approx(expected, rel=1e-6)
        if eta == 0.0:
            assert expected == pytest.approx(sum(range(1, k_total + 1)) / k_total)  # the plain mean
        if eta == 2.0 and steps == 1000:  # ∝ j(j+1): the closed form of the product
            ref = [j * (j + 1) for j in range(1, k_total + 1)]
            assert [round(v / c[0] * ref[0], 6) for v in c] == pytest.approx(ref)


def test_init_from_takes_the_published_weights_and_nothing_of_the_robot(tmp_path):
    """A fleet prior: the donor's published weights and normalisation; this robot's optimiser,
    counters, lineage, bias estimator, label check and heading choice start afresh; another
    architecture or a donor that never trained is refused and changes nothing."""
    from odomlearn.common.learning.online import CheckpointError

    donor = OnlineLearner(ModelConfig(), OnlineConfig(warmup=64))
    for s in kinematic_stream(900):
        donor.add(s)
        donor.train_available()
    path = str(tmp_path / "donor.ckpt")
    donor.save_checkpoint(path, version=7)
    new = OnlineLearner(ModelConfig(), OnlineConfig(warmup=64, seed=3))
    lineage = new.lineage
    new.init_from(path)
    for p, q in zip(new.published_model().state_dict().values(), donor.published_model().state_dict().values()):
        assert torch.equal(p, q)
    assert new.norm is not None and new.norm.to_message() == donor.norm.to_message()
    assert (new.steps, new.samples_seen, new.lineage, new.init_source) == (0, 0, lineage, path)
    assert new.bias is not None and new.bias.n_still == 0 and new.intake.check.counts.get("ok", 0) == 0
    assert new.heading is not None and not new.heading.errors
    before = [p.detach().clone() for p in new.model.parameters()]
    for s in kinematic_stream(300):  # the labels judged (5 s), then every 32 pairs a batch
        new.add(s)
    assert new.train_available() >= 1  # no warm-up of its own (64 pairs here)
    assert any(
        not torch.equal(a, b.detach()) for a, b in zip(before, new.model.parameters())
    )  # the optimiser holds these
    with pytest.raises(CheckpointError) as e:
        OnlineLearner(ModelConfig(F=32), OnlineConfig()).init_from(path)
    assert e.value.reason == "other_architecture"
    never = OnlineLearner(ModelConfig(), OnlineConfig())
    never.save_checkpoint(str(tmp_path / "never.ckpt"), version=0)
    fresh = OnlineLearner(ModelConfig(), OnlineConfig())
    with pytest.raises(CheckpointError):
        fresh.init_from(str(tmp_path / "never.ckpt"))
    assert fresh.norm is None

"""The bias handling's plumbing: the learner, the model, the EKFs and the outage protocol all use the
one bias estimate."""

import json
import logging

import numpy as np
import pytest

from odomlearn.common.learning.model import ModelConfig, build_model
from odomlearn.common.learning.online import HeadingChoice, OnlineConfig, OnlineLearner
from odomlearn.common.learning.predictor import Predictor
from odomlearn.common.learning.prior import prior_of
from odomlearn.common.odometry import se2
from odomlearn.common.odometry.ekf import EkfNoise, load_ekf_config, run_ekf, run_ekf_batch, tune_ekf
from odomlearn.common.odometry.gyro_bias import WZ, estimate_bias
from odomlearn.common.odometry.robot import default_robot
from odomlearn.common.wire.channels import DT
from odomlearn.common.wire.messages import FusedSample
from odomlearn.tools.evaluation import outage

TRACK = default_robot().track_eff
BIAS = 0.004


def _drive(n, seed=0, bias=BIAS):
    """Smooth random driving with standstills; gyro = ω + bias + noise; exact labels."""
    rng = np.random.default_rng(seed)
    k = np.ones(50) / 50
    v = np.clip(np.convolve(rng.normal(0.2, 0.3, n + 49), k, "valid"), -0.4, 0.4)
    w = np.clip(np.convolve(rng.normal(0.0, 1.5, n + 49), k, "valid"), -1.0, 1.0)
    still = (np.arange(n) // 250) % 4 == 3  # 2.5 s of standstill every 10 s
    v[still], w[still] = 0.0, 0.0
    u = np.zeros((n, 8))
    u[:, 0], u[:, 1] = v - w * TRACK / 2, v + w * TRACK / 2
    u[:, 4] = 9.81
    u[:, WZ] = w + bias + rng.normal(0, 0.002, n)
    labels = se2.integrate((0.0, 0.0, 0.0), np.column_stack([v * DT, np.zeros(n), w * DT]))[1:]
    return u, labels


def _samples(u, labels):
    for i in range(len(u)):
        yield FusedSample.from_row("r", 0, i, (i + 1) * 40_000_000, u[i], tuple(labels[i]))


def test_learner_compensates_with_the_shared_estimator(tmp_path):
    """The trainer's learner and the evaluation's array path give the same estimate, and the windows
    the network learns from hold wz minus it; a checkpoint carries the estimator."""
    u, labels = _drive(1500)
    learner = OnlineLearner(ModelConfig(), OnlineConfig(warmup=64))
    windows = []
    for s in _samples(u, labels):
        if learner.add(s):
            windows.append(learner.intake.holding[-1][1][0])
    track = estimate_bias(u, labels[:, 2], np.ones(len(u), dtype=bool))
    assert learner.bias is not None and learner.bias.bias == pytest.approx(track.bias[-1], abs=1e-12)
    assert abs(learner.bias.bias - BIAS) < 5e-4
    np.testing.assert_allclose(windows[-1][:, WZ], track.compensated(u)[-10:, WZ], atol=1e-6)
    learner.train_available()
    learner.save_checkpoint(str(tmp_path / "c.ckpt"), 1)
    again = OnlineLearner(ModelConfig(), OnlineConfig(warmup=64))
    again.load_checkpoint(str(tmp_path / "c.ckpt"))
    assert again.bias is not None and again.bias.state() == learner.bias.state()
    assert OnlineLearner(ModelConfig(inputs="raw", heading="learned")).bias is None


def test_gyro_owns_the_heading_change():
    """heading "gyro": training leaves the network's dθ row at zero, so every backend predicts the prior's
    dθ (the compensated gyro · dt), even on data whose heading disagrees with the gyro; "learned" learns it."""
    u, labels = _drive(1500, seed=1, bias=0.0)
    u[:, WZ] *= 1.05  # a gyro scale error the network could learn, if it owned the heading
    for heading in ("gyro", "learned"):
        cfg = ModelConfig(heading=heading)
        learner = OnlineLearner(cfg, OnlineConfig(lr=1e-3, warmup=64))
        for s in _samples(u, labels):
            learner.add(s)
            learner.train_available()
        row = learner.model.output.weight.detach()[2]
        assert (row.abs().max() == 0) == (heading == "gyro")
        assert learner.norm is not None and (learner.norm.target_mean[2] == 0) == (heading == "gyro")
        for backend in ("onnx", "torch"):
            p = Predictor.from_snapshot(learner.snapshot("r", 1), expected=cfg, backend=backend)
            w = np.stack([learner.pending[0][0]] if learner.pending else [np.zeros((10, 8), np.float32)])
            d = p.predict_batch(w)
            assert np.allclose(d[:, 2], prior_of(cfg, w)[:, 2], atol=1e-12) == (heading == "gyro")
    with pytest.raises(ValueError, match="gyro_wheel"):
        build_model(ModelConfig(prior="none", heading="gyro"))
    assert ModelConfig(prior="none").heading == "learned" and ModelConfig().heading == "auto"


def test_tune_ekf_with_a_given_bias_and_measurements_left_out():
    u, labels = _drive(3000, seed=2)
    valid = np.ones(len(u), dtype=bool)
    noise, rep = tune_ekf(u, labels, valid, TRACK, segment_s=20.0, passes=1, gyro_bias=0.0, not_fused=("r_wheel_vyaw",))
    assert noise.r_wheel_vyaw is None and rep["gyro_bias"] == 0.0 and rep["gyro_bias_given"]
    assert all(t["noise"]["r_wheel_vyaw"] is None for t in rep["tried"])
    with pytest.raises(ValueError, match="not_fused"):
        tune_ekf(u, labels, valid, TRACK, not_fused=("q_x",))


def test_batched_ekf_equals_the_single_filter():
    u, labels = _drive(600, seed=3)
    starts = np.array([labels[0], labels[0] + [1.0, -2.0, 0.5]])
    batch = run_ekf_batch(np.stack([u[1:], u[1:]]), starts, EkfNoise(), TRACK, gyro_bias=0.001)
    for b in range(2):
        np.testing.assert_allclose(batch[b], run_ekf(u[1:], EkfNoise(), TRACK, start=starts[b], gyro_bias=0.001))
    moving = run_ekf_batch(u[None, 1:], labels[:1], EkfNoise(), TRACK, first=u[:1])
    assert not np.allclose(moving, batch[:1])  # velocities start from the first sample's readings


def test_an_ekf_file_tuned_on_raw_samples_has_its_bias_ignored(tmp_path, caplog):
    raw = tmp_path / "old.json"
    raw.write_text(json.dumps({"noise": EkfNoise().to_dict(), "gyro_bias": 0.0015}))
    new = tmp_path / "new.json"
    new.write_text(json.dumps({"noise": EkfNoise().to_dict(), "gyro_bias": 0.0, "inputs": "bias_compensated"}))
    with caplog.at_level(logging.WARNING):
        assert load_ekf_config(str(raw))[1] == 0.0
    assert "raw gyro samples" in caplog.text
    assert load_ekf_config(str(new)) == (EkfNoise(), 0.0)


def test_outage_starts_are_seeded_after_the_warmup_with_valid_ends():
    cfg = outage.OutageConfig(sessions=1, session_s=900.0, warmup_s=300.0, per_session=20)
    valid = np.ones(int(900 / DT), dtype=bool)
    valid[9000:9100] = False
    a = outage.draw_trials(cfg, 0, valid)
    assert [t.t0 for t in a] == [t.t0 for t in outage.draw_trials(cfg, 0, valid)]
    assert [t.t0 for t in a] != [t.t0 for t in outage.draw_trials(cfg, 1, valid)]
    assert len(a) == 20
    for t in a:
        assert t.t0 >= 300 / DT and t.t0 + 300 / DT < len(valid)
        assert valid[t.t0] and all(valid[t.t0 + int(d / DT)] for d in cfg.durations)
    with pytest.raises(ValueError, match="too short"):
        outage.draw_trials(outage.OutageConfig(session_s=500.0), 0, np.ones(int(500 / DT), dtype=bool))


def test_outage_table_schema():
    cfg = outage.OutageConfig(durations=(30, 60))
    res = outage.OutageResult(cfg, trials=[outage.Trial(0, 10), outage.Trial(0, 20), outage.Trial(1, 5)])
    res.errors = {
        "online": np.array([[[0.1, 0.01], [0.2, 0.02]], [[0.3, 0.03], [0.4, 0.04]], [[0.5, 0.05], [0.6, 0.06]]])
    }
    t = res.table()
    assert list(t) == ["30", "60"] and list(t["30"]) == ["online"]
    assert t["30"]["online"] == pytest.approx(
        {"median_xy": 0.3, "p90_xy": 0.46, "median_theta": 0.03, "p90_theta": 0.046}
    )
    assert res.to_dict()["counts"] == {"30": 3, "60": 3}


def test_auto_heading_chooses_what_the_data_support():
    """heading "auto": the network learns the dθ correction and each snapshot carries the heading the
    learner's prequential blocks support: the correction under a 5 % gyro scale error, the gyro's own
    dθ (the row zeroed, the prior's dθ on every backend) when the gyro is right."""
    for scale, want in ((1.05, "learned"), (1.0, "gyro")):
        u, labels = _drive(3000, seed=3, bias=0.0)
        u[:, WZ] *= scale
        cfg = ModelConfig(heading="auto")
        learner = OnlineLearner(cfg, OnlineConfig(lr=1e-3, warmup=64))
        learner.heading = HeadingChoice(block=50, memory=150, min_blocks=20)  # 2 s blocks: a 2-minute drive
        for s in _samples(u, labels):
            learner.add(s)
            learner.train_available()
        assert learner.heading is not None
        st = learner.heading.status()
        assert st["choice"] == want, st
        snap = learner.snapshot("r", 1)
        assert snap.arch["heading"] == want
        p = Predictor.from_snapshot(snap, expected=cfg, backend="onnx")  # an "auto" consumer takes either
        w = np.stack([p_[0] for p_ in list(learner.pending)[:4]] or [np.zeros((10, 8), np.float32)])
        w[:, -1, 0:2] += 0.3  # driving (at a standstill every δx is zero, whichever the heading)
        d = p.predict_batch(w)
        assert np.allclose(d[:, 2], prior_of(cfg, w)[:, 2], atol=1e-12) == (want == "gyro")

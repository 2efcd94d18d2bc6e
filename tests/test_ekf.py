"""Planar EKF baseline: kinematics, covariance health, gating, batch/single agreement, tuning."""

import math
from dataclasses import replace

import numpy as np
import pytest

from odomlearn.common.odometry.ekf import EkfNoise, PlanarEkf, _run_batch, run_ekf, tune_ekf
from odomlearn.common.odometry.metrics import mate
from odomlearn.common.odometry.robot import default_robot
from odomlearn.common.odometry.se2 import integrate, wrap
from odomlearn.common.wire.channels import DT

TRACK = default_robot().track_eff


def _samples(v, w, n, track=TRACK, gyro_bias=0.0):
    """n fused samples of a robot with constant speed v and yaw rate w, wheels consistent with w."""
    u = np.zeros((n, 8))
    u[:, 0] = v - w * track / 2
    u[:, 1] = v + w * track / 2
    u[:, 4] = 9.81
    u[:, 7] = w + gyro_bias
    return u


def _synthetic(n, seed=0, track_true=0.62, bias=0.01):
    """Random smooth driving with skid (true track ≠ nominal), noisy wheels, biased noisy gyro."""
    rng = np.random.default_rng(seed)
    k = np.ones(50) / 50
    v = np.clip(np.convolve(rng.normal(0.2, 0.3, n + 49), k, "valid"), -0.4, 0.4)
    w = np.clip(np.convolve(rng.normal(0.0, 1.5, n + 49), k, "valid"), -1.0, 1.0)
    u = np.zeros((n, 8))
    u[:, 0] = v - w * track_true / 2 + rng.normal(0, 0.01, n)
    u[:, 1] = v + w * track_true / 2 + rng.normal(0, 0.01, n)
    u[1:, 2] = np.diff(v) / DT + rng.normal(0, 0.1, n - 1)
    u[:, 4] = 9.81
    u[:, 7] = w + bias + rng.normal(0, 0.01, n)
    labels = integrate((0.0, 0.0, 0.0), np.column_stack([v * DT, np.zeros(n), w * DT]))[1:]
    return u, labels


def test_straight_line():
    n = 250  # 10 s
    poses = run_ekf(_samples(0.3, 0.0, n), None, TRACK)
    t = n * DT
    # The filter starts at rest, so the velocity converges over the first samples: allow a lag of
    # up to two samples of travel, then the per-step advance must be exactly 0.3·dt.
    assert 0.3 * (t - 2 * DT) <= poses[-1, 0] <= 0.3 * t
    np.testing.assert_allclose(np.diff(poses[-100:, 0]), 0.3 * DT, rtol=1e-6)
    np.testing.assert_allclose(poses[:, 1:], 0.0, atol=1e-12)


def test_circle_closes_and_radius():
    n = 300
    w = 2 * math.pi / (n * DT)  # exactly one revolution in n samples
    v = 0.3
    poses = run_ekf(_samples(v, w, n), None, TRACK)
    # Start-up lag of about one sample of motion at most; no drift.
    assert np.hypot(*poses[-1, :2]) < 2 * v * DT
    assert abs(float(wrap(poses[-1, 2]))) < 2 * w * DT
    # Least-squares circle fit (Kåsa) after the start-up: x² + y² = a·x + b·y + c.
    p = poses[10:, :2]
    a, b, c = np.linalg.lstsq(np.column_stack([p, np.ones(len(p))]), (p**2).sum(1), rcond=None)[0]
    radius = math.sqrt(c + a * a / 4 + b * b / 4)
    assert radius == pytest.approx(v / w, rel=0.01)


def test_covariance_symmetric_positive_definite():
    rng = np.random.default_rng(1)
    ekf = PlanarEkf(None, TRACK)
    for u in rng.normal(0, 0.5, (400, 8)):
        _, cov = ekf.step(u)
        P = ekf.full_covariance
        np.testing.assert_array_equal(P, P.T)
        assert np.linalg.eigvalsh(P).min() > 0
        assert np.linalg.eigvalsh(cov).min() > 0
    # Nothing observes x, y, θ: their variance must have grown from 1e-9.
    assert np.all(np.diag(ekf.covariance) > 1e-3)


def test_gating_rejects_absurd_gyro():
    u = _samples(0.3, 0.0, 200)
    ekf = PlanarEkf(None, TRACK, gate=5.0)
    for s in u:
        ekf.step(s)
    # Start-up measurements may be gated while the velocity covariance is still tiny; afterwards
    # consistent samples pass.
    before = dict(ekf.rejected)
    for s in u[:20]:
        ekf.step(s)
    assert ekf.rejected == before
    heading = ekf.pose[2]
    bad = u[0].copy()
    bad[7] = 50.0  # 50 rad/s gyro spike
    ekf.step(bad)
    assert ekf.rejected.get("gyro_vyaw", 0) == before.get("gyro_vyaw", 0) + 1
    assert abs(ekf.pose[2] - heading) < 1e-3
    # Without gating the same spike turns the robot visibly.
    free = PlanarEkf(None, TRACK)
    for s in u:
        free.step(s)
    h0 = free.pose[2]
    free.step(bad)
    free.step(u[0])
    assert abs(free.pose[2] - h0) > 0.01


def test_single_and_batched_paths_agree():
    u, labels = _synthetic(300, seed=2)
    noise = EkfNoise(r_accel_ax=None)
    single = run_ekf(u, noise, TRACK, start=labels[0], gyro_bias=0.01)
    batch = _run_batch(u[None], labels[:1], np.zeros((1, 4)), noise, TRACK, 0.01, DT)[0]
    np.testing.assert_allclose(single, batch, atol=1e-10)


@pytest.mark.parametrize("interval", [False, True])
def test_the_plain_float_filter_is_the_batched_one_covariance_included(interval):
    """PlanarEkf steps in plain floats; the batched numpy core (tuning, evaluation) must agree."""
    from odomlearn.common.odometry.ekf import _predict, _update

    u, labels = _synthetic(400, seed=3)
    noise = EkfNoise(rates_over_interval=interval)
    ekf = PlanarEkf(noise, TRACK, start=labels[0], gyro_bias=0.01)
    s = np.zeros((1, 7))
    s[0, :3] = labels[0]
    P = np.eye(7)[None] * 1e-9
    f = ekf._fused
    Q = np.diag(noise.q_diag() * DT)
    for row in u:
        pose, cov = ekf.step(row)
        if not interval:
            _predict(s, P, DT, Q)
        _update(s, P, np.array([f.z_one(row)]), f.idx, f.H, f.R)
        if interval:
            _predict(s, P, DT, Q)
        P[0] = 0.5 * (P[0] + P[0].T)
        np.testing.assert_allclose(pose, s[0, :3], atol=1e-10)
    np.testing.assert_allclose(ekf.full_covariance, P[0], rtol=1e-8, atol=1e-14)


def test_noise_dict_roundtrip():
    n = EkfNoise(q_vyaw=0.5, r_accel_ax=None)
    assert EkfNoise.from_dict(n.to_dict()) == n
    with pytest.raises(ValueError):
        EkfNoise.from_dict({"q_yawn": 1.0})


def test_step_returns_pose_and_covariance_copies():
    ekf = PlanarEkf(None, TRACK, start=(1.0, 2.0, 0.5))
    pose, cov = ekf.step(_samples(0.2, 0.1, 1)[0])
    assert pose.shape == (3,) and cov.shape == (3, 3)
    pose[0] = 99.0
    assert ekf.pose[0] != 99.0
    ekf.reset((0.0, 0.0, 0.0))
    np.testing.assert_array_equal(ekf.pose, 0.0)


def test_tune_ekf_on_synthetic_data():
    u, labels = _synthetic(1500, seed=3, bias=0.01)  # 60 s
    valid = np.ones(len(u), dtype=bool)
    valid[700:720] = False  # a label dropout splits the windows
    noise, report = tune_ekf(u, labels, valid, TRACK, segment_s=15.0)
    vals = [v for k, v in noise.to_dict().items() if v is not None and k != "rates_over_interval"]
    assert all(math.isfinite(v) and v > 0 for v in vals)
    assert noise.rates_over_interval is False  # the default order unless asked
    assert report["best_score"] <= report["default_score"]
    assert math.isfinite(report["best_score"])
    assert report["gyro_bias_estimate"] == pytest.approx(0.01, abs=2e-3)
    # The tuned filter beats the default one open-loop on the same (training) data.
    tuned = mate(labels, run_ekf(u, noise, TRACK, start=labels[0], gyro_bias=report["gyro_bias"]))
    default = mate(labels, run_ekf(u, None, TRACK, start=labels[0]))
    assert tuned[0] + tuned[1] < default[0] + default[1]


def test_rates_over_interval_removes_the_one_sample_lag():
    # Noise-free drive whose yaw rate changes: the label heading after sample n includes sample n's
    # rate. robot_localization's order integrates it one step later; fusing first does not.
    n = 500
    t = np.arange(n) * DT
    w = 0.8 * np.sin(2 * math.pi * t / 4.0)
    u = np.zeros((n, 8))
    u[:, 0] = 0.5 - w * TRACK / 2
    u[:, 1] = 0.5 + w * TRACK / 2
    u[:, 4] = 9.81
    u[:, 7] = w
    labels = integrate((0.0, 0.0, 0.0), np.column_stack([0.5 * DT * np.ones(n), np.zeros(n), w * DT]))[1:]
    gyro_only = EkfNoise(r_wheel_vyaw=None, r_accel_ax=None, r_gyro_vyaw=1e-8)
    lagged = run_ekf(u, gyro_only, TRACK)
    interval = run_ekf(u, EkfNoise(**{**gyro_only.to_dict(), "rates_over_interval": True}), TRACK)
    err_lagged = np.abs(wrap(lagged[:, 2] - labels[:, 2]))
    err_interval = np.abs(wrap(interval[:, 2] - labels[:, 2]))
    assert err_interval.max() < 1e-4
    # The lag's heading error is one sample's rotation: up to |w|·dt = 0.032 rad here.
    assert err_lagged.max() > 0.02
    # Batch and single filters agree in both orders.
    for noise in (gyro_only, replace(gyro_only, rates_over_interval=True)):
        batch = _run_batch(u[None], np.zeros((1, 3)), np.zeros((1, 4)), noise, TRACK, 0.0, DT)
        np.testing.assert_allclose(batch[0], run_ekf(u, noise, TRACK), atol=1e-12)


def test_rates_over_interval_round_trips_and_is_checked():
    noise = EkfNoise(rates_over_interval=True)
    assert EkfNoise.from_dict(noise.to_dict()) == noise
    assert EkfNoise.from_dict({"q_x": 0.1}).rates_over_interval is False  # files written before it
    with pytest.raises(ValueError, match="rates_over_interval"):
        EkfNoise.from_dict({"rates_over_interval": 1.0})


def test_tune_ekf_keeps_the_timing_it_was_given():
    u, labels = _synthetic(3000, seed=3)
    noise, report = tune_ekf(u, labels, None, TRACK, segment_s=20.0, passes=1, rates_over_interval=True)
    assert noise.rates_over_interval is True and report["rates_over_interval"] is True

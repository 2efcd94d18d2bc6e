"""The shared gyro-bias estimator: standstill, VIO heading link, gating, freezing, persistence."""

import math

import numpy as np
import pytest

from odomlearn.common.odometry.gyro_bias import (
    WZ,
    GyroBiasConfig,
    GyroBiasEstimator,
    compensate,
    estimate_bias,
)
from odomlearn.common.odometry.se2 import wrap
from odomlearn.common.wire.channels import DT

BIAS = 0.003  # rad/s
NOISE = 0.002  # rad/s per 25 Hz sample


def _drive(n, v=0.3, w=0.4, bias=BIAS, seed=0, still=None):
    """n samples of a robot driving an arc (or standing where still[i]); gyro = ω + bias + noise.
    Returns u (n, 8) and the true heading after each sample (the VIO label, noise-free)."""
    rng = np.random.default_rng(seed)
    still = np.zeros(n, dtype=bool) if still is None else still
    v_arr = np.where(still, 0.0, v)
    w_arr = np.where(still, 0.0, w)
    u = np.zeros((n, 8))
    u[:, 0] = v_arr - 0.28 * w_arr
    u[:, 1] = v_arr + 0.28 * w_arr
    u[:, 4] = 9.81
    u[:, WZ] = w_arr + bias + rng.normal(0.0, NOISE, n)
    theta = wrap(np.cumsum(w_arr * DT))
    return u, theta


def test_standstill_only_converges_and_uncertainty_shrinks():
    u, _ = _drive(500, still=np.ones(500, dtype=bool))
    track = estimate_bias(u)  # no labels: standstill only
    assert not track.used_labels
    assert track.still[:10].sum() == 0  # the settling samples do not count
    assert track.still[11:].all()
    assert abs(track.bias[-1] - BIAS) < 5e-4
    assert track.std[-1] < 0.2 * track.std[0]


def test_moving_without_labels_keeps_the_prior():
    u, _ = _drive(500)
    track = estimate_bias(u)
    np.testing.assert_allclose(track.bias, 0.0)
    assert track.std[-1] > track.std[0]  # the bias walks: less known with time


def test_vio_heading_link_estimates_the_bias_while_driving():
    u, theta = _drive(3000)  # 2 minutes
    track = estimate_bias(u, theta, np.ones(3000, dtype=bool))
    assert abs(track.bias[-1] - BIAS) < 3e-4
    assert track.final["n_vio"] > 2900 and track.final["vio_linked"]


def test_label_gap_restarts_the_link_but_keeps_the_bias():
    u, theta = _drive(3000)
    valid = np.ones(3000, dtype=bool)
    valid[1500:1540] = False
    theta = theta.copy()
    theta[1540:] = wrap(theta[1540:] + 1.0)  # VIO comes back with another heading: no jump in the bias
    est = GyroBiasEstimator()
    for i in range(3000):
        b = est.update(u[i], float(theta[i]) if valid[i] else None)
        if i == 1530:
            assert not est.linked and abs(b - BIAS) < 5e-4
    assert abs(est.bias - BIAS) < 3e-4
    assert est.rejected_vio == 0


def test_vio_heading_jump_is_rejected_and_relinked():
    u, theta = _drive(2000)
    theta = theta.copy()
    theta[1000:] = wrap(theta[1000:] + 0.5)  # relocalisation without a gap
    track_est = GyroBiasEstimator()
    for i in range(2000):
        track_est.update(u[i], float(theta[i]))
    assert track_est.rejected_vio == 1 and track_est.link_restarts == 1
    assert abs(track_est.bias - BIAS) < 4e-4


def test_still_wheels_but_turning_is_gated():
    u, _ = _drive(200, still=np.ones(200, dtype=bool))
    u[100:, WZ] = 0.5  # wheels still, body turning (lifted robot, sliding on a turntable...)
    est = GyroBiasEstimator()
    for row in u:
        est.update(row)
    assert est.rejected_still == 100
    assert abs(est.bias - BIAS) < 1e-3


def test_frozen_estimate_is_held():
    u, theta = _drive(1000, still=np.ones(1000, dtype=bool))
    est = GyroBiasEstimator()
    for row in u[:200]:
        est.update(row)
    held = est.bias
    est.frozen = True
    for i in range(200, 1000):
        assert est.update(u[i], float(theta[i])) == held
    assert est.n_samples == 1000
    assert est.status()["frozen"]


def test_array_helper_is_the_streaming_path_and_state_round_trips():
    still = np.zeros(2000, dtype=bool)
    still[300:600] = True
    u, theta = _drive(2000, still=still, seed=3)
    valid = np.ones(2000, dtype=bool)
    valid[1200:1300] = False
    seq = np.arange(2000)
    seq[1500:] += 5  # lost samples
    track = estimate_bias(u, theta, valid, seq=seq)
    est = GyroBiasEstimator()
    out = []
    for i in range(2000):
        if i == 1000:
            est = GyroBiasEstimator.from_state(est.state())  # a restart from a checkpoint changes nothing
        contiguous = i == 0 or seq[i] == seq[i - 1] + 1
        out.append(est.update(u[i], float(theta[i]) if valid[i] else None, contiguous=contiguous))
    np.testing.assert_array_equal(track.bias, out)
    assert track.still.sum() == 300 - 10
    np.testing.assert_array_equal(track.applied, np.concatenate([[0.0], out[:-1]]))  # the estimate before each
    frozen = track.frozen_from(800)
    assert (frozen[801:] == track.bias[800]).all() and (frozen[:801] == track.applied[:801]).all()


def test_non_finite_samples_do_not_corrupt_the_estimate():
    u, theta = _drive(300, still=np.ones(300, dtype=bool))
    u[150, WZ] = math.nan
    est = GyroBiasEstimator()
    for i in range(300):
        est.update(u[i], float(theta[i]))
    assert math.isfinite(est.bias) and math.isfinite(est.std)


def test_compensate_and_config():
    u = np.ones((4, 8))
    c = compensate(u, np.array([0.1, 0.2, 0.3, 0.4]))
    np.testing.assert_allclose(c[:, WZ], [0.9, 0.8, 0.7, 0.6])
    assert (u == 1).all()  # a copy
    assert compensate(np.ones(8), 0.5)[WZ] == 0.5
    cfg = GyroBiasConfig(initial_bias=0.001)
    assert GyroBiasConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown"):
        GyroBiasConfig.from_dict({"bias_wlak": 1.0})
    assert GyroBiasEstimator(cfg).bias == 0.001


def test_simulated_session_with_vio_tracks_the_true_bias():
    """On the simulator (its own turn-on bias and walk), the VIO-aided estimate follows the gyro's
    residual (wz − true yaw rate) to a fraction of a mrad/s."""
    from odomlearn.common.sim.simulator import simulate

    tr = simulate("teleop", 150.0, seed=11)
    track = estimate_bias(tr.u, tr.label[:, 2], tr.label_valid)
    resid = tr.u[1:, WZ] - np.diff(np.unwrap(tr.truth[:, 2])) / DT
    late = slice(1500, None)  # the last 90 s
    assert abs(np.mean(track.bias[1:][late]) - np.mean(resid[late])) < 3e-4

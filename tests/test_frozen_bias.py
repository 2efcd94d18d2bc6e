"""The frozen-bias fit (common/odometry/frozen_bias.py): acting out freezes while VIO is healthy
recovers the gyro bias's random walk, whatever the estimator's configuration assumes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from odomlearn.common.odometry.frozen_bias import FrozenBiasFit
from odomlearn.common.odometry.gyro_bias import GyroBiasConfig, GyroBiasEstimator
from odomlearn.common.wire.channels import CHANNELS, DT

WZ = CHANNELS.index("wz")


def drive(minutes: float, walk: float, seed: int = 0):
    """A robot turning back and forth (its heading crossing ±π), a gyro whose bias random-walks at
    `walk` [rad/s²/√Hz], VIO headings with 1 mrad of noise, wrapped."""
    rng = np.random.default_rng(seed)
    n = int(minutes * 60 / DT)
    t = np.arange(n) * DT
    rate = 0.6 * np.sin(0.05 * t) + 0.2
    bias = 1e-3 + np.cumsum(rng.normal(0.0, walk * math.sqrt(DT), n))
    wz = rate + bias + rng.normal(0.0, 4e-4 / math.sqrt(DT), n)
    heading = np.cumsum(rate) * DT
    vio = np.angle(np.exp(1j * (heading + rng.normal(0.0, 1e-3, n))))
    return t, wz, vio, bias


def run(fit: FrozenBiasFit, t, wz, vio, lost=()):
    est = GyroBiasEstimator(fit.bias_cfg, DT)
    u = np.zeros(len(CHANNELS))
    u[0] = u[1] = 0.3
    after = np.empty(len(t))
    for i in range(len(t)):
        u[WZ] = wz[i]
        b = est.bias  # compensates this sample's gyro: its turn is (wz − b)·dt
        est.update(u, float(vio[i]), contiguous=i not in lost)
        after[i] = est.bias
        fit.update(float(t[i]), (wz[i] - b) * DT, b, DT, float(vio[i]), est.bias, est.std**2, contiguous=i not in lost)
    return est, after


@pytest.mark.parametrize("walk", [1e-5, 4e-5])
def test_the_fit_finds_what_a_frozen_estimate_costs_when_the_configuration_is_wrong(walk):
    """The configuration assumes a walk of 2e-5; the gyro walks at half or twice that. What the fit
    predicts a freeze costs after 2 and 4 minutes (k·p·H² + q·H³/3, what the covariance adds) is
    within a factor 2 of the truth: the estimate's actual error at the freezes, plus the walk."""
    t, wz, vio, bias = drive(60, walk, seed=3)
    fit = FrozenBiasFit(GyroBiasConfig(bias_walk=2e-5))
    est, after = run(fit, t, wz, vio)
    st = fit.status()
    assert st["fitted"] and st["errors"] > 500 and st["rejected"] == 0
    late = slice(len(t) // 4, None)  # once the estimate has converged
    p_true = float(np.mean((bias[late] - after[late]) ** 2))
    for H in (120.0, 240.0):
        truth = p_true * H * H + walk**2 * H**3 / 3.0
        fitted = fit.k * est.std**2 * H * H + fit.q * H**3 / 3.0
        assert 0.5 < fitted / truth < 2.0, (H, fitted, truth, st)


def test_lost_samples_end_the_probes_and_a_restored_fit_continues_exactly():
    t, wz, vio, _ = drive(12, 2e-5, seed=5)
    half = len(t) // 2
    a = FrozenBiasFit()
    run(a, t[:half], wz[:half], vio[:half], lost={3000})
    assert a.breaks >= 1
    b = FrozenBiasFit.from_state(a.state())
    run(a, t[half:], wz[half:], vio[half:])
    run(b, t[half:], wz[half:], vio[half:])
    assert a.n_obs == b.n_obs and a.params() == b.params()


def test_a_jumped_vio_heading_is_not_fitted():
    t, wz, vio, _ = drive(10, 2e-5, seed=6)
    vio = vio.copy()
    vio[9000:] = np.angle(np.exp(1j * (vio[9000:] + 0.5)))  # a relocalisation turned the frame by 0.5 rad
    fit = FrozenBiasFit()
    run(fit, t, wz, vio)
    assert fit.rejected >= 1
    assert fit.status()["bias_walk"] < 1e-4

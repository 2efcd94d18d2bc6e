"""The error model and its propagation (common/odometry/error_model.py): the covariance it predicts
is the covariance of the integrated error, and the online fit recovers it from labels."""

from __future__ import annotations

import math

import numpy as np

from odomlearn.common.odometry import se2
from odomlearn.common.odometry.error_model import (
    LEARNED_PRIOR,
    N_PARAMS,
    PARAMS,
    EndedWalks,
    ErrorModel,
    ErrorModelConfig,
    OutageWalks,
    Propagation,
    RateWalk,
    covariance,
    publishable,
)
from odomlearn.common.wire.channels import DT


def steps(n: int, seed: int = 0) -> np.ndarray:
    t = np.arange(n) * DT
    rng = np.random.default_rng(seed)
    v = 0.3 + 0.1 * np.sin(0.7 * t + rng.uniform(0, 6))
    w = 0.5 * np.sin(0.3 * t + rng.uniform(0, 6))
    return np.stack([v * DT, np.full(n, 1e-4), w * DT], axis=1)


def errors(d: np.ndarray, theta: np.ndarray, rng, beta=None) -> np.ndarray:
    """Per-step errors drawn from the model: white per component plus persistent β."""
    n = len(d)
    s, r = np.hypot(d[:, 0], d[:, 1]), np.abs(d[:, 2])
    feat = np.stack([np.full(n, DT), s, r], axis=1)
    e = np.stack([rng.standard_normal(n) * np.sqrt(feat @ theta[3 * k : 3 * k + 3]) for k in range(3)], axis=1)
    b = rng.standard_normal(5) * np.sqrt(theta[9:14]) if beta is None else beta
    e[:, 2] += b[0] * DT + b[1] * d[:, 0] + b[2] * d[:, 2]
    e[:, 0] += b[3] * d[:, 0]
    e[:, 1] += b[4] * d[:, 0]
    return e


def test_propagated_covariance_is_the_covariance_of_the_integrated_error():
    rng = np.random.default_rng(0)
    d = steps(300)
    theta = np.array([LEARNED_PRIOR[k] for k in PARAMS]) * np.linspace(1.0, 3.0, N_PARAMS)
    start = (1.0, 2.0, 0.7)
    prop = Propagation(start)
    for k in range(len(d)):
        prop.step(d[k])
    P = prop.covariance([theta])  # label constants excluded
    ends = np.array([se2.integrate(start, d + errors(d, theta, rng))[-1] for _ in range(1500)])
    err = ends - np.array(prop.pose)
    err[:, 2] = se2.wrap(err[:, 2])
    C = np.cov(err.T)
    assert np.allclose(np.sqrt(np.diag(C)), np.sqrt(np.diag(P)), rtol=0.08)
    corr = lambda M: M / np.sqrt(np.outer(np.diag(M), np.diag(M)))  # noqa: E731
    assert np.allclose(corr(C), corr(P), atol=0.08)
    theta_no_c = theta.copy()
    theta_no_c[14:] = 0
    assert np.allclose(P, covariance(theta_no_c, prop.basis_since()), rtol=1e-12, atol=1e-18)


def test_injected_covariance_moves_with_its_lever_arm():
    rng = np.random.default_rng(1)
    A, B = rng.standard_normal((3, 3)), rng.standard_normal((3, 3))
    P0, P1 = A @ A.T, B @ B.T
    prop = Propagation((1.0, 2.0, 0.3), kinds=2)
    prop.inject(P0)
    g0 = prop.pose
    for k in range(50):
        prop.step((0.02, 0.001, 0.03), kind=k % 2)
    mark = prop.mark()
    prop.inject(P1)
    g1 = prop.pose
    for _ in range(30):
        prop.step((0.02, -0.001, -0.01))
    X, Y = prop.pose[:2]
    phi = lambda g: np.array([[1, 0, -(Y - g[1])], [0, 1, X - g[0]], [0, 0, 1]])  # noqa: E731
    expect = phi(g0) @ P0 @ phi(g0).T + phi(g1) @ P1 @ phi(g1).T
    assert np.allclose(prop.injected_since(), expect, rtol=1e-12, atol=1e-12)
    assert np.allclose(prop.covariance([None, None], mark), phi(g1) @ P1 @ phi(g1).T, atol=1e-12)


def test_online_fit_predicts_the_error_of_every_horizon():
    """Synthetic labelled drive: the truth is the source's δ plus model errors with a slowly varying
    β; VIO = truth + 1 mm / 1 mrad. After 15 min the fitted model's covariance matches the observed
    errors of stretches of 2 s to 2 min (mean normalised error squared ≈ 3, i.e. calibrated)."""
    rng = np.random.default_rng(2)
    n = int(900 / DT)
    d = steps(n, seed=2)
    truth_theta = np.array([LEARNED_PRIOR[k] for k in PARAMS]) * 3.0
    # β drifts slowly (a new draw every 5 min, blended): persistent within an outage, not forever.
    chunks = [errors(d[i : i + 7500], truth_theta, rng) for i in range(0, n, 7500)]
    e = np.concatenate(chunks)
    true_pose = se2.integrate((0.0, 0.0, 0.0), d + e)[1:]
    vio = true_pose + rng.normal(0.0, 0.001, size=true_pose.shape)
    model = ErrorModel(LEARNED_PRIOR, ErrorModelConfig())
    prop = Propagation((0.0, 0.0, 0.0))
    for i in range(n):
        prop.step(d[i])
        model.observe(i * DT, prop, tuple(vio[i]))
    assert model.fitted and all(v >= 5 for v in model.n_windows.values())
    # Calibration over independent stretches of the last 10 minutes.
    src = se2.integrate((0.0, 0.0, 0.0), d)[1:]
    for horizon in (2.0, 30.0, 120.0):
        h = int(horizon / DT)
        nees = []
        for i0 in range(n - int(600 / DT), n - h, h):
            p = Propagation(src[i0])
            for k in range(i0 + 1, i0 + h + 1):
                p.step(d[k])
            P = p.covariance([model.theta], intercept=model.label_noise)
            rel_v, rel_s = se2.relative(vio[i0], vio[i0 + h]), se2.relative(src[i0], src[i0 + h])
            err = np.array([*(rel_v[:2] - rel_s[:2]), se2.wrap(rel_v[2] - rel_s[2])])
            c, s = math.cos(src[i0][2]), math.sin(src[i0][2])
            R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
            err = R @ err  # to the odom frame of the propagation
            nees.append(err @ np.linalg.solve(P, err))
        assert 1.0 < np.mean(nees) < 6.0, (horizon, np.mean(nees), len(nees))


def test_state_round_trip_and_publishable():
    model = ErrorModel(LEARNED_PRIOR)
    prop = Propagation()
    d = steps(3000, seed=3)
    for i in range(len(d)):
        prop.step(d[i])
        model.observe(i * DT, prop, prop.pose)
    again = ErrorModel.from_state(model.state())
    assert np.array_equal(again.theta, model.theta) and again.n_closed == model.n_closed
    assert Propagation.from_state(prop.state()).sums == prop.sums
    P = publishable(np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 50.0]]) + np.diag([0, -1e-12, 0]))
    assert np.linalg.eigvalsh(P)[0] >= -1e-15 and P[2, 2] == math.pi**2


def test_rate_walk_is_its_definition_and_its_constant_part_the_bias_basis():
    """RateWalk's O(1) sums against the double sum that defines it (a random drive, a fifth of its
    steps not gyro-driven), and its constant part against the propagation's heading-rate-bias basis."""
    rng = np.random.default_rng(4)
    n, p, q = 300, 2e-8, 9e-10
    d = np.column_stack([rng.uniform(0, 0.016, n), rng.normal(0, 1e-3, n), rng.normal(0, 0.02, n)])
    gyro = rng.random(n) > 0.2
    start = (30.0, -20.0, 0.7)  # far from the origin: the sums are kept relative to the start
    walk, prop, poses = RateWalk(start), Propagation(start), []
    for k in range(n):
        poses.append(prop.step(d[k]))
        walk.step(poses[-1], DT, DT if gyro[k] else 0.0)
    X, Y = poses[-1][:2]
    v = np.array([[-(Y - y), X - x, 1.0] for x, y, _ in poses])
    g = np.where(gyro, DT, 0.0)
    S = [(g[m:, None] * v[m:]).sum(0) for m in range(n)]
    ref = p * np.outer(S[0], S[0]) + q * sum(DT * np.outer(s, s) for s in S)
    assert np.allclose(walk.covariance(poses[-1], p, q), ref, rtol=1e-9, atol=1e-18)
    everywhere, prop = RateWalk(start), Propagation(start)
    for k in range(n):
        everywhere.step(prop.step(d[k]), DT, DT)
    b_tt = covariance(np.eye(N_PARAMS)[PARAMS.index("b_tt")], prop.basis_since(None))
    assert np.allclose(everywhere.covariance(prop.pose, 1.0, 0.0), b_tt, rtol=1e-9, atol=1e-15)
    assert (
        RateWalk.from_state(walk.state()).covariance(poses[-1], p, q).tolist()
        == walk.covariance(poses[-1], p, q).tolist()
    )


def test_ended_walks_keep_what_each_outage_cost_as_the_robot_drives_on():
    """An outage's RateWalk, ended and baked into EndedWalks, gives at every later position what the
    walk itself gives with no more gyro steps (its heading error stays, its lever arm grows); two
    outages add; OutageWalks begins and ends them on the freeze flag and survives a state round trip."""
    rng = np.random.default_rng(7)
    d = np.column_stack([rng.uniform(0, 0.016, 900), rng.normal(0, 1e-3, 900), rng.normal(0, 0.02, 900)])
    start, p, q = (12.0, -7.0, 0.3), 3e-8, 4e-10
    prop, walks = Propagation(start), OutageWalks(start)
    first, second = RateWalk(start), None
    for k in range(900):
        frozen = k < 300 or 500 <= k < 700
        if k == 500:
            second = RateWalk(prop.pose)
        walks.update(frozen, prop.pose, p, q)
        pose = prop.step(d[k])
        walks.step(pose, DT, DT)
        for w, on in ((first, k < 300), (second, 500 <= k < 700)):
            if w is not None:
                w.step(pose, DT if on else 0.0, DT if on else 0.0)
    assert second is not None
    walks.update(False, prop.pose, p, q)
    ref = first.covariance(prop.pose, p, q) + second.covariance(prop.pose, p, q)
    assert np.allclose(walks.covariance(prop.pose, q), ref, rtol=1e-7, atol=1e-16)
    ended = EndedWalks(start)
    ended.add(first, p, q)
    assert np.allclose(ended.covariance(prop.pose), first.covariance(prop.pose, p, q), rtol=1e-7, atol=1e-16)
    again = OutageWalks.from_state(walks.state())
    assert again.covariance(prop.pose, q).tolist() == walks.covariance(prop.pose, q).tolist()

"""SE(2) helpers: group identities, wrapping, integration, scalar fast paths."""

import math

import numpy as np
import pytest

from odomlearn.common.odometry.se2 import (
    compose,
    compose_scalar,
    from_matrix,
    integrate,
    inverse,
    matrix,
    relative,
    wrap,
    wrap_scalar,
)


def _poses(n=50, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-5, 5, (n, 2)), rng.uniform(-math.pi, math.pi, n)])


def _close_pose(a, b, atol=1e-12):
    a, b = np.asarray(a), np.asarray(b)
    np.testing.assert_allclose(a[..., :2], b[..., :2], atol=atol)
    np.testing.assert_allclose(wrap(a[..., 2] - b[..., 2]), 0.0, atol=atol)


def test_inverse_is_two_sided():
    a = _poses()
    _close_pose(compose(a, inverse(a)), np.zeros_like(a))
    _close_pose(compose(inverse(a), a), np.zeros_like(a))


def test_relative_identities():
    a, b = _poses(seed=1), _poses(seed=2)
    _close_pose(relative(a, b), compose(inverse(a), b))
    _close_pose(compose(a, relative(a, b)), b)
    _close_pose(relative(a, a), np.zeros_like(a))


def test_compose_associative_and_matches_matrices():
    a, b, c = _poses(seed=3), _poses(seed=4), _poses(seed=5)
    _close_pose(compose(compose(a, b), c), compose(a, compose(b, c)), atol=1e-11)
    _close_pose(from_matrix(matrix(a) @ matrix(b)), compose(a, b))
    _close_pose(from_matrix(matrix(a)), a)


def test_compose_broadcasts_single_against_stack():
    a, b = _poses(seed=6), _poses(seed=7)
    np.testing.assert_allclose(compose(a[3], b), np.stack([compose(a[3], bi) for bi in b]))


@pytest.mark.parametrize(
    "angle, expected",
    [
        (math.pi, math.pi),
        (-math.pi, math.pi),
        (3 * math.pi, math.pi),
        (-3 * math.pi, math.pi),
        (2 * math.pi, 0.0),
        (0.5, 0.5),
        (-0.5, -0.5),
        (math.pi + 0.25, -math.pi + 0.25),
    ],
)
def test_wrap_edges(angle, expected):
    assert float(wrap(angle)) == pytest.approx(expected, abs=1e-12)
    assert wrap_scalar(angle) == pytest.approx(expected, abs=1e-12)


def test_wrap_range_and_scalar_agreement():
    a = np.random.default_rng(8).uniform(-50, 50, 2000)
    w = wrap(a)
    assert np.all(w > -math.pi) and np.all(w <= math.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-9)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-9)
    np.testing.assert_allclose([wrap_scalar(x) for x in a], w, atol=1e-12)


def test_integrate_circle_returns_to_start():
    # n equal arcs of radius r: chord (r·sinφ, r·(1−cosφ)) in the body frame, turn φ = 2π/n.
    n, r = 100, 2.0
    phi = 2 * math.pi / n
    delta = (r * math.sin(phi), r * (1 - math.cos(phi)), phi)
    start = (1.0, -2.0, 0.3)
    poses = integrate(start, np.tile(delta, (n, 1)))
    assert poses.shape == (n + 1, 3)
    _close_pose(poses[-1], start, atol=1e-9)
    # Every pose lies on the circle of radius r whose centre is r to the left of the start.
    centre = np.array(start[:2]) + r * np.array([-math.sin(start[2]), math.cos(start[2])])
    np.testing.assert_allclose(np.hypot(*(poses[:, :2] - centre).T), r, atol=1e-9)


def test_integrate_matches_compose_chain():
    deltas = _poses(20, seed=9) * 0.1
    poses = integrate((0.0, 0.0, 0.0), deltas)
    x = np.zeros(3)
    for i, d in enumerate(deltas, start=1):
        x = compose(x, d)
        _close_pose(poses[i], x, atol=1e-12)
    _close_pose(relative(poses[:-1], poses[1:]), deltas, atol=1e-12)


def test_compose_scalar_matches_compose():
    a, b = _poses(seed=10), _poses(seed=11)
    for ai, bi in zip(a, b):
        got = compose_scalar(tuple(ai), tuple(bi))
        np.testing.assert_allclose(got, compose(ai, bi), atol=1e-12)

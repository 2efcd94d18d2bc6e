"""m-ATE and Segment Error on trajectories whose errors can be worked out by hand."""

import math

import numpy as np
import pytest

from odomlearn.common.odometry.metrics import absolute_errors, mate, path_length, segment_error, segment_errors
from odomlearn.common.odometry.se2 import integrate, relative


def _line(n, step=1.0, scale=1.0):
    """Poses along x at `step` metres (times `scale`), heading 0."""
    x = np.arange(n) * step * scale
    return np.column_stack([x, np.zeros(n), np.zeros(n)])


def _curvy(n=300, seed=0):
    rng = np.random.default_rng(seed)
    d = np.column_stack([rng.uniform(0.0, 0.2, n), rng.normal(0, 0.01, n), rng.normal(0, 0.1, n)])
    return integrate((0.0, 0.0, 0.0), d)[1:]


# ------------------------------------------------------------------------------- m-ATE


def test_mate_identical_is_zero():
    gt = _curvy()
    assert mate(gt, gt) == (0.0, 0.0)
    assert segment_error(gt, gt, [1.0, 2.0]) == pytest.approx((0.0, 0.0), abs=1e-12)


def test_mate_constant_position_offset():
    gt = _line(10)
    est = gt + [0.3, 0.4, 0.0]  # |(0.3, 0.4)| = 0.5 at every pose
    xy, th = mate(gt, est)
    assert xy == pytest.approx(0.5, abs=1e-12)
    assert th == 0.0


def test_mate_heading_offset_is_wrapped():
    gt = _line(4)
    gt[:, 2] = [0.0, 1.0, 3.1, -3.1]
    est = gt.copy()
    est[:, 2] = [0.1, 1.1, -3.1, 3.1]  # last two differ by 2π − 6.2 across the ±π cut
    xy, th = mate(gt, est)
    assert xy == 0.0
    assert th == pytest.approx((0.1 + 0.1 + 2 * (2 * math.pi - 6.2)) / 4, abs=1e-12)
    errs = absolute_errors(gt, est)
    assert errs.shape == (4, 2)
    np.testing.assert_allclose(errs[:, 1], [0.1, 0.1, 2 * math.pi - 6.2, 2 * math.pi - 6.2], atol=1e-12)


def test_mate_rejects_mismatched_and_handles_empty():
    with pytest.raises(ValueError):
        mate(np.zeros((3, 3)), np.zeros((4, 3)))
    assert all(math.isnan(v) for v in mate(np.zeros((0, 3)), np.zeros((0, 3))))


# ------------------------------------------------------------------------------- Segment Error


def test_segment_error_scale_error_by_hand():
    # gt: x = 0, 1, …, 5 (1 m steps); est: x = 0, 1.1, …, 5.5 (10 % scale error).
    # L = 2: distance from s must EXCEED 2 m, so stop = s + 3 (3 m), not s + 2 (exactly 2 m).
    #   ΔT_gt = (3, 0, 0), ΔT_est = (3.3, 0, 0), E = ΔT_est⁻¹ ΔT_gt = (−0.3, 0, 0) → 0.3 m, 0 rad.
    #   Starts 0, 1, 2 (stops 3, 4, 5); start 3 would need index 6 → skipped.
    # L = 3: stop = s + 4, E = (−0.4, 0, 0), starts 0 and 1.
    gt, est = _line(6), _line(6, scale=1.1)
    e2 = segment_errors(gt, est, 2.0)
    np.testing.assert_allclose(e2, [[0.3, 0.0]] * 3, atol=1e-12)
    e3 = segment_errors(gt, est, 3.0)
    np.testing.assert_allclose(e3, [[0.4, 0.0]] * 2, atol=1e-12)
    # Mean per length (0.3, 0.4), then over lengths.
    assert segment_error(gt, est, [2.0, 3.0]) == pytest.approx((0.35, 0.0), abs=1e-12)
    # L = 2.5 has the same stops as L = 2 (first index beyond, not nearest).
    np.testing.assert_allclose(segment_errors(gt, est, 2.5), e2, atol=1e-12)


def test_segment_error_rotation_by_hand():
    # gt: (0,0,0), (1,0,0), (2,0,0); est equal except a start heading error of 0.1 rad.
    # L = 1.5 → only s = 0 has a stop (index 2). ΔT_gt = (2, 0, 0),
    # ΔT_est = T(0,0,0.1)⁻¹ T(2,0,0) = (2cos0.1, −2sin0.1, −0.1), E = ΔT_est⁻¹ ΔT_gt:
    # translation R(0.1)·(2 − 2cos0.1, 2sin0.1), norm 2·√(2 − 2cos0.1) = 4·sin(0.05); angle 0.1.
    gt = _line(3)
    est = gt.copy()
    est[0, 2] = 0.1
    e = segment_errors(gt, est, 1.5)
    assert e.shape == (1, 2)
    assert e[0, 0] == pytest.approx(4 * math.sin(0.05), abs=1e-12)
    assert e[0, 1] == pytest.approx(0.1, abs=1e-12)


def test_segment_error_skips_when_no_stop():
    gt, est = _line(6), _line(6, scale=1.1)
    assert segment_errors(gt, est, 5.0).shape == (0, 2)  # total length 5 m never exceeds 5
    assert all(math.isnan(v) for v in segment_error(gt, est, [5.0, 10.0]))
    # Lengths without segments are skipped, not counted as zero.
    assert segment_error(gt, est, [2.0, 10.0]) == pytest.approx((0.3, 0.0), abs=1e-12)


def _segment_errors_naive(gt, est, length):
    cum = path_length(gt)
    rows = []
    for s in range(len(gt)):
        beyond = np.nonzero(cum - cum[s] > length)[0]
        if len(beyond) == 0:
            continue
        t = beyond[0]
        e = relative(relative(est[s], est[t]), relative(gt[s], gt[t]))
        rows.append((math.hypot(e[0], e[1]), abs(e[2])))
    return np.array(rows).reshape(-1, 2)


@pytest.mark.parametrize("length", [0.5, 2.0, 7.5])
def test_segment_errors_match_naive_loop(length):
    gt = _curvy(seed=1)
    est = integrate(gt[0], relative(gt[:-1], gt[1:]) * [1.02, 1.0, 0.97])  # same start, drifting
    np.testing.assert_allclose(segment_errors(gt, est, length), _segment_errors_naive(gt, est, length), atol=1e-9)


def test_segment_errors_on_100k_poses():
    """A whole session at once (its speed: benchmarks/compute.py): one row per start that has a stop."""
    gt = _curvy(100_000, seed=2)
    est = gt + np.random.default_rng(3).normal(0, 0.01, gt.shape)
    e = segment_errors(gt, est, 5.0)
    cum = path_length(gt)
    assert len(e) == np.count_nonzero(cum[-1] - cum > 5.0) > 90_000
    assert np.isfinite(e).all()
    # Rows follow the definition far into the array too (row s: start s, stop = first index beyond 5 m).
    for s in (0, 54_321, len(e) - 1):
        stop = int(np.argmax(cum - cum[s] > 5.0))
        err = relative(relative(est[s], est[stop]), relative(gt[s], gt[stop]))
        np.testing.assert_allclose(e[s], [math.hypot(err[0], err[1]), abs(err[2])], atol=1e-9)


def test_segment_error_count_agrees_with_segment_errors():
    from odomlearn.common.odometry.metrics import segment_error_count

    rng = np.random.default_rng(4)
    gt = integrate([0, 0, 0], np.column_stack([np.full(300, 0.05), np.zeros(300), rng.normal(0, 0.02, 300)]))
    est = integrate([0, 0, 0], np.column_stack([np.full(300, 0.051), np.zeros(300), rng.normal(0, 0.02, 300)]))
    xy, th, n = segment_error_count(gt, est, [1.0, 2.0])
    assert n == len(segment_errors(gt, est, 1.0)) + len(segment_errors(gt, est, 2.0)) > 0
    assert (xy, th) == segment_error(gt, est, [1.0, 2.0])
    assert segment_error_count(gt[:3], est[:3], [100.0])[2] == 0

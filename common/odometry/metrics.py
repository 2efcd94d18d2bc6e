"""Trajectory metrics: m-ATE and Segment Error, the single implementation used everywhere.

Definitions follow DPC-Net's evaluation (Peretroukhin and Kelly, 2018; docs/metrics.md):

- m-ATE: both trajectories start at the ground-truth pose 0, no alignment of any kind;
  m-ATE_xy = mean_i ‖p_gt,i − p_est,i‖ [m], m-ATE_θ = mean_i |wrap(θ_gt,i − θ_est,i)| [rad].
- Segment Error for a length L: for every start index s, stop = the first index whose ground-truth
  path distance from s exceeds L (s is skipped if there is none); ΔT_gt = T_gt,s⁻¹ T_gt,stop,
  ΔT_est = T_est,s⁻¹ T_est,stop, E = ΔT_est⁻¹ ΔT_gt; record ‖trans(E)‖ and |angle(E)|. Averaged over
  starts for each L, then over the lengths. Values are absolute (m, rad), not divided by L.

Callers pass aligned poses only (same length, same time stamps, invalid samples already removed).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from odomlearn.common.odometry.se2 import relative, wrap

__all__ = ["mate", "absolute_errors", "segment_errors", "segment_error", "path_length", "DEFAULT_LENGTHS"]

#: Segment lengths [m] of the Segment Error everywhere unless a user asks otherwise: the paper does
#: not state its lengths; metres-scale segments match its SE values (notes/metrics-and-baselines.md).
DEFAULT_LENGTHS = (1.0, 2.0, 4.0)


def _check(gt, est) -> tuple[np.ndarray, np.ndarray]:
    gt = np.asarray(gt, dtype=float).reshape(-1, 3)
    est = np.asarray(est, dtype=float).reshape(-1, 3)
    if gt.shape != est.shape:
        raise ValueError(f"gt and est must have the same shape, got {gt.shape} and {est.shape}")
    return gt, est


def absolute_errors(gt, est) -> np.ndarray:
    """Per-pose errors, shape (N, 2): (‖p_gt − p_est‖ [m], |wrap(θ_gt − θ_est)| [rad]). For plots."""
    gt, est = _check(gt, est)
    d = gt - est
    return np.stack([np.hypot(d[:, 0], d[:, 1]), np.abs(wrap(d[:, 2]))], axis=-1)


def mate(gt, est) -> tuple[float, float]:
    """(m-ATE_xy [m], m-ATE_θ [rad]) without alignment; (nan, nan) for empty input."""
    err = absolute_errors(gt, est)
    if len(err) == 0:
        return float("nan"), float("nan")
    m = err.mean(axis=0)
    return float(m[0]), float(m[1])


def path_length(gt) -> np.ndarray:
    """Cumulative ground-truth path length, shape (N,), starting at 0."""
    gt = np.asarray(gt, dtype=float).reshape(-1, 3)
    if len(gt) == 0:
        return np.zeros(0)
    step = np.hypot(np.diff(gt[:, 0]), np.diff(gt[:, 1]))
    return np.concatenate([[0.0], np.cumsum(step)])


def segment_errors(gt, est, length: float) -> np.ndarray:
    """Errors of every segment of ground-truth length > `length` metres, shape (M, 2).

    Rows are (‖trans(E)‖ [m], |angle(E)| [rad]) for each start index s that has a stop index, in
    order of s. Vectorised: the stop of every start comes from one searchsorted on the cumulative
    distance, so 100k poses take milliseconds.
    """
    gt, est = _check(gt, est)
    if length < 0:
        raise ValueError("segment length must be >= 0")
    cum = path_length(gt)
    if len(cum) < 2:
        return np.zeros((0, 2))
    # side="right": the first index j with cum[j] > cum[s] + L, i.e. distance strictly exceeding L.
    stop = np.searchsorted(cum, cum + length, side="right")
    start = np.nonzero(stop < len(cum))[0]
    stop = stop[start]
    d_gt = relative(gt[start], gt[stop])
    d_est = relative(est[start], est[stop])
    e = relative(d_est, d_gt)  # ΔT_est⁻¹ ΔT_gt
    return np.stack([np.hypot(e[:, 0], e[:, 1]), np.abs(e[:, 2])], axis=-1).reshape(-1, 2)


def segment_error(gt, est, lengths: Sequence[float]) -> tuple[float, float]:
    """(SE_xy [m], SE_θ [rad]): mean over starts per length, then mean over the lengths.

    Lengths without any segment (trajectory too short) are skipped; (nan, nan) if none has one.
    """
    se_xy, se_th, _ = segment_error_count(gt, est, lengths)
    return se_xy, se_th


def segment_error_count(gt, est, lengths: Sequence[float]) -> tuple[float, float, int]:
    """segment_error() and the number of segments it averaged (all lengths together)."""
    per_length = []
    n = 0
    for length in lengths:
        e = segment_errors(gt, est, float(length))
        if len(e):
            per_length.append(e.mean(axis=0))
            n += len(e)
    if not per_length:
        return float("nan"), float("nan"), 0
    m = np.mean(per_length, axis=0)
    return float(m[0]), float(m[1]), n

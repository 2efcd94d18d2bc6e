"""An independent check of our metrics with evo (https://github.com/MichaelGrupp/evo) on the exported
TUM files. evo is optional (the `test` extra): without it the report says the check was skipped.

- evo APE (translation_part, rotation_angle_rad; mean; no alignment, both trajectories start at the
  same pose) is our m-ATE_xy / m-ATE_θ: they agree to rounding of the TUM text (1e-6 m).
- evo RPE with delta L in metres, all_pairs, pairs_from_reference is our Segment Error up to the
  segment-end rule: evo ends a segment at the pose whose path distance is closest to L (accepted
  within rel_delta_tol·L), ours at the first pose whose distance exceeds L. See docs/evaluation.md.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np


def available() -> bool:
    try:
        import evo.core.metrics  # noqa: F401
        import evo.tools.file_interface  # noqa: F401
    except ImportError:
        return False
    return True


def _pair(ref_path: str, est_path: str) -> tuple[Any, Any]:
    """The two TUM files as evo trajectories, associated by stamp."""
    from evo.core import sync
    from evo.tools import file_interface

    ref = file_interface.read_tum_trajectory_file(ref_path)
    est = file_interface.read_tum_trajectory_file(est_path)
    return sync.associate_trajectories(ref, est, max_diff=0.001)


def ape_means(ref, est) -> tuple[float, float]:
    """(translation mean [m], rotation angle mean [rad]) of evo's APE, no alignment."""
    from evo.core import metrics as em

    out = []
    for rel in (em.PoseRelation.translation_part, em.PoseRelation.rotation_angle_rad):
        ape = em.APE(rel)
        ape.process_data((ref, est))
        out.append(float(ape.get_statistic(em.StatisticsType.mean)))
    return out[0], out[1]


def rpe_means(ref, est, lengths: Sequence[float], rel_delta_tol: float = 0.1) -> tuple[float, float]:
    """evo's RPE means (translation, angle) for each length in metres, averaged over the lengths."""
    from evo.core import metrics as em
    from evo.core.filters import FilterException

    per: list[list[float]] = []
    for L in lengths:
        row: list[float] = []
        for rel in (em.PoseRelation.translation_part, em.PoseRelation.rotation_angle_rad):
            rpe = em.RPE(
                rel,
                delta=float(L),
                delta_unit=em.Unit.meters,
                rel_delta_tol=rel_delta_tol,
                all_pairs=True,
                pairs_from_reference=True,
            )
            try:
                rpe.process_data((ref, est))
            except FilterException:  # no pair of that length: the length is left out
                break
            row.append(float(rpe.get_statistic(em.StatisticsType.mean)))
        else:
            per.append(row)
    if not per:
        return float("nan"), float("nan")
    m = np.mean(per, axis=0)
    return float(m[0]), float(m[1])


def ape_files(ref_path: str, est_path: str) -> tuple[float, float]:
    return ape_means(*_pair(ref_path, est_path))


def rpe_files(ref_path: str, est_path: str, lengths: Sequence[float]) -> tuple[float, float]:
    return rpe_means(*_pair(ref_path, est_path), lengths)


def trajectory(t: np.ndarray, poses: np.ndarray):
    """A planar (x, y, θ) trajectory as an evo PoseTrajectory3D (z = 0, yaw about z)."""
    from evo.core.trajectory import PoseTrajectory3D

    poses = np.asarray(poses, dtype=float)
    xyz = np.column_stack([poses[:, 0], poses[:, 1], np.zeros(len(poses))])
    half = 0.5 * poses[:, 2]
    wxyz = np.column_stack([np.cos(half), np.zeros(len(poses)), np.zeros(len(poses)), np.sin(half)])
    return PoseTrajectory3D(positions_xyz=xyz, orientations_quat_wxyz=wxyz, timestamps=np.asarray(t, dtype=float))

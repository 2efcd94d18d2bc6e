"""Our metrics (common/odometry/metrics.py) against evo's APE and RPE, an independent implementation.

- m-ATE vs evo APE (no alignment: both trajectories start at the same pose): equal to 1e-6, in
  memory and through the TUM files the evaluation exports (6 decimals → ≤ 7e-7 m of rounding).
- Segment Error vs evo RPE (delta in metres, all_pairs, pairs_from_reference). The per-pair error is
  the same (evo's E = ΔT_gt⁻¹ ΔT_est is the inverse of ours, same ‖t‖ and |angle|); only the segment
  end differs: ours is the first pose whose path distance from the start *exceeds* L, evo's the pose
  whose distance is *closest* to L (accepted within rel_delta_tol·L, which also admits a few starts
  near the end whose remaining path is slightly shorter than L).
  1. On a trajectory with a constant 1 cm step and L = 1.006 m both rules pick the same end
     (1.01 m is closer to 1.006 than 1.00 m), and with rel_delta_tol < 0.006/1.006 the same starts:
     the results must agree to 1e-9.
  2. On simulated 25 Hz drives the ends differ by at most one sample, i.e. ≤ 0.4 m/s × 40 ms =
     1.6 cm of path = 1.6 % of the shortest length (1 m); segment errors grow about linearly with
     the length, so per-length means differ by ≲ 1.6 %, plus the few extra end starts evo admits.
     Tolerance: 3 % relative per length (measured: at most 1.4 % over 4 profiles × 2 seeds × 3 lengths).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("evo")

from evo.core import metrics as em  # noqa: E402
from evo.core import sync  # noqa: E402
from evo.tools import file_interface  # noqa: E402

from odomlearn.common.odometry import (
    metrics,  # noqa: E402
    se2,  # noqa: E402
)
from odomlearn.common.odometry.robot import default_robot  # noqa: E402
from odomlearn.common.sim.simulator import simulate  # noqa: E402
from odomlearn.tools.evaluation import evo_check  # noqa: E402
from odomlearn.tools.evaluation.methods import (  # noqa: E402
    ekf_trajectory,
    fit_ekf,
    sequence_inputs,
    training_inputs,
    wheel_trajectory,
)
from odomlearn.tools.evaluation.report import evaluation_pairs, write_tum  # noqa: E402

JACKAL = default_robot()

SE_REL_TOL = 0.03


def _ape(ref, est):
    return evo_check.ape_means(ref, est)


def _drifting(n: int, seed: int, step: float | None = None):
    """A curvy ground truth and an estimate that drifts from it (noisy, biased increments)."""
    rng = np.random.default_rng(seed)
    w = 0.04 * np.sin(np.arange(n) / 60.0) + 0.01 * rng.standard_normal(n)
    fwd = np.full(n, step) if step else 0.008 + 0.004 * np.abs(np.sin(np.arange(n) / 45.0))
    d_gt = np.stack([fwd, np.zeros(n), w], axis=1)
    gt = se2.integrate([0.3, -0.2, 0.5], d_gt)
    d_est = d_gt * np.array([1.02, 0.0, 0.97]) + np.array([0.0, 3e-4, 1e-3]) * rng.standard_normal((n, 3))
    est = se2.integrate([0.3, -0.2, 0.5], d_est)
    t = 0.04 * np.arange(n + 1)
    return t, gt, est


def test_mate_equals_evo_ape_in_memory():
    t, gt, est = _drifting(3000, 1)
    ref_e, est_e = evo_check.trajectory(t, gt), evo_check.trajectory(t, est)
    xy, th = metrics.mate(gt, est)
    a_xy, a_th = _ape(ref_e, est_e)
    assert abs(xy - a_xy) < 1e-6 and abs(th - a_th) < 1e-6
    assert xy > 0.05 and th > 0.05  # a real drift, not a trivial zero


def test_se_equals_evo_rpe_when_both_rules_pick_the_same_end():
    t, gt, est = _drifting(2500, 2, step=0.01)
    L = 1.006
    ours = metrics.segment_errors(gt, est, L)
    assert len(ours) == len(gt) - 101  # starts s with s + 101 (1.01 m > 1.006 m) inside the trajectory
    ref_e, est_e = evo_check.trajectory(t, gt), evo_check.trajectory(t, est)
    for j, rel in enumerate((em.PoseRelation.translation_part, em.PoseRelation.rotation_angle_rad)):
        rpe = em.RPE(
            rel, delta=L, delta_unit=em.Unit.meters, rel_delta_tol=0.005 / L, all_pairs=True, pairs_from_reference=True
        )
        rpe.process_data((ref_e, est_e))
        assert len(rpe.error) == len(ours)
        np.testing.assert_allclose(rpe.error, ours[:, j], atol=1e-9)
    assert ours[:, 0].mean() > 1e-3


def _sim_case(profile: str, seed: int):
    tr = simulate(profile, 90, seed=seed)
    from odomlearn.common.io.fused import FusedArrays

    data = FusedArrays(t=tr.t, u=tr.u, label=tr.label, valid=tr.label_valid, seq=np.arange(len(tr.t)))
    _, gt, est = evaluation_pairs(data, wheel_trajectory(sequence_inputs(data), JACKAL))
    return data, tr.t[tr.label_valid], gt, est


@pytest.mark.parametrize("profile,seed", [("round", 1), ("infinite", 2), ("irregular", 1), ("teleop", 2)])
def test_se_close_to_evo_rpe_on_simulated_drives(profile, seed):
    _, t, gt, est = _sim_case(profile, seed)
    ref_e, est_e = evo_check.trajectory(t, gt), evo_check.trajectory(t, est)
    for L in (1.0, 2.0, 4.0):
        ours = metrics.segment_errors(gt, est, L).mean(axis=0)
        evo_xy, evo_th = evo_check.rpe_means(ref_e, est_e, (L,))
        assert abs(evo_xy / ours[0] - 1) < SE_REL_TOL, (L, ours[0], evo_xy)
        assert abs(evo_th / ours[1] - 1) < SE_REL_TOL, (L, ours[1], evo_th)
    # The averaged SE the report shows, through the same helper the report's evo check uses.
    se_xy, se_th = metrics.segment_error(gt, est, (1.0, 2.0, 4.0))
    e_xy, e_th = evo_check.rpe_means(ref_e, est_e, (1.0, 2.0, 4.0))
    assert abs(e_xy / se_xy - 1) < SE_REL_TOL and abs(e_th / se_th - 1) < SE_REL_TOL


def test_exported_tum_files_give_our_mate_in_evo(tmp_path):
    """The report's TUM export read back by evo's own reader and synchroniser (what evo_ape does)."""
    data, t, gt, _ = _sim_case("infinite", 3)
    n = len(data.t)
    train = simulate("teleop", 240, seed=1000)
    from odomlearn.common.io.fused import FusedArrays

    ekf = fit_ekf(
        training_inputs(
            FusedArrays(t=train.t, u=train.u, label=train.label, valid=train.label_valid, seq=np.arange(len(train.t)))
        ),
        JACKAL,
    )
    inp = sequence_inputs(data)
    for name, traj in (("wheel", wheel_trajectory(inp, JACKAL)), ("ekf", ekf_trajectory(inp, ekf))):
        write_tum(str(tmp_path / "vio.tum"), t, gt)
        write_tum(str(tmp_path / f"{name}.tum"), data.t[n - len(traj) :], traj)
        ref = file_interface.read_tum_trajectory_file(str(tmp_path / "vio.tum"))
        est = file_interface.read_tum_trajectory_file(str(tmp_path / f"{name}.tum"))
        ref, est = sync.associate_trajectories(ref, est, max_diff=0.001)
        _, g, e = evaluation_pairs(data, traj)
        assert ref.num_poses == len(g)
        xy, th = metrics.mate(g, e)
        a_xy, a_th = _ape(ref, est)
        assert abs(xy - a_xy) < 1e-6 and abs(th - a_th) < 1e-6, name


@pytest.mark.integration  # spawns a process
@pytest.mark.skipif(
    shutil.which("evo_ape", path=os.path.dirname(sys.executable)) is None,
    reason="evo_ape CLI not installed next to this python",
)
def test_evo_ape_cli_on_exported_files(tmp_path):
    data, t, gt, est_eval = _sim_case("round", 4)
    traj = wheel_trajectory(sequence_inputs(data), JACKAL)
    write_tum(str(tmp_path / "vio.tum"), t, gt)
    write_tum(str(tmp_path / "wheel.tum"), data.t[len(data.t) - len(traj) :], traj)
    exe = os.path.join(os.path.dirname(sys.executable), "evo_ape")
    env = dict(os.environ, HOME=str(tmp_path))  # evo writes ~/.evo/settings.json on first use
    out = subprocess.run(
        [exe, "tum", str(tmp_path / "vio.tum"), str(tmp_path / "wheel.tum")],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout
    mean = float(next(line.split()[-1] for line in out.splitlines() if line.strip().startswith("mean")))
    assert abs(mean - metrics.mate(gt, est_eval)[0]) < 1e-6

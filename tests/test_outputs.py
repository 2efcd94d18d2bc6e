"""Every odometry of the inference service as pure code (common/odometry/outputs.py): covariances on
all of them, restart safety through state()/restore(), streams and lost samples."""

from __future__ import annotations

import json

import numpy as np
import pytest

from odomlearn.common.learning.prior import prior_deltas
from odomlearn.common.odometry.outputs import Odometries
from odomlearn.common.odometry.robot import default_robot
from odomlearn.common.sim.simulator import JackalParams, JackalSimulator
from odomlearn.common.wire.keys import ODOM_SOURCES

E = 1_700_000_000 * 10**9


@pytest.fixture(scope="module")
def drive():
    """60 s of teleop with a dark room from 30 to 50 s; the gyro-wheel prior stands in for the model."""
    robot = default_robot()
    tr = JackalSimulator("teleop", 3, JackalParams(vio_outages=((30.0, 20.0),))).run(60.0)
    d = prior_deltas(tr.u[:, None, :], "gyro_wheel", robot.track_eff, robot.sample_period)
    labels = [tuple(tr.label[i]) if tr.label_valid[i] else None for i in range(len(tr))]
    return robot, tr, d, labels


def feed(od: Odometries, drive, lo: int, hi: int, stream: int = 9, skip=()):
    _, tr, d, labels = drive
    out = {}
    for i in range(lo, hi):
        if i in skip:
            continue
        ests = od.step(stream, i, E + i * 40_000_000, tr.u[i], labels[i], tuple(d[i]) if i > 20 else None)
        out[i] = {e.source: e for e in ests}
    return out


def test_every_source_has_a_covariance_and_the_fused_one_follows_vio(drive):
    robot, tr, _, labels = drive
    out = feed(Odometries(robot), drive, 0, len(tr))
    for ests in out.values():
        assert list(ests) == ["model", "fused", "wheel", "ekf"] and set(ests) == set(ODOM_SOURCES)
        for e in ests.values():
            P = e.covariance
            assert P.shape == (3, 3) and np.allclose(P, P.T) and np.linalg.eigvalsh(P)[0] >= 0
    fused = [out[i]["fused"] for i in range(len(tr))]
    i_out = int(30 / 0.04)
    assert fused[i_out - 1].driven_by == "vio" and fused[i_out - 1].pose == labels[i_out - 1]
    assert fused[i_out + 10].driven_by == "learned" and fused[i_out + 10].vio_age > 0.4
    assert out[10]["model"].fallback and not out[100]["model"].fallback  # the model's window had to fill
    corrected = [out[i]["model"].covariance[0, 0] for i in range(len(tr))]
    assert corrected[-1] > corrected[100] > 0  # open-loop: grows


def test_restart_continues_exactly_in_the_middle_of_an_outage(drive):
    robot, tr, _, _ = drive
    ref = feed(Odometries(robot), drive, 0, len(tr))
    a = Odometries(robot)
    feed(a, drive, 0, 900)  # 36 s: 6 s into the dark room
    saved = json.loads(json.dumps(a.state()))  # what the state file holds
    b = Odometries(robot)
    b.restore(saved)
    assert b.accepts(9, 900, E + 900 * 40_000_000, 60.0) is None
    rest = feed(b, drive, 900, len(tr))
    for i in (900, 1300, len(tr) - 1):
        for e, r in zip(rest[i].values(), ref[i].values()):
            assert e.pose == r.pose and e.driven_by == r.driven_by and e.vio_age == r.vio_age
            assert np.allclose(e.covariance, r.covariance, rtol=1e-9, atol=1e-15)


def test_a_restored_state_only_continues_its_own_stream(drive):
    robot, *_ = drive
    a = Odometries(robot)
    feed(a, drive, 0, 200)
    b = Odometries(robot)
    b.restore(a.state())
    assert "stream" in b.accepts(10, 200, E + 200 * 40_000_000, 60.0)
    assert "older" in b.accepts(9, 150, E + 150 * 40_000_000, 60.0)
    assert "sensor time" in b.accepts(9, 10_000, E + 10_000 * 40_000_000, 60.0)
    for bad in (
        {**a.state(), "seq": -1},
        {**a.state(), "robot": "husky"},
        {"format": 1},
        {**a.state(), "ekf_cov": [1.0] * 3},
    ):
        with pytest.raises(ValueError):
            Odometries(robot).restore(bad)


def test_lost_samples_widen_every_dead_reckoned_covariance(drive):
    robot, tr, _, _ = drive
    full = feed(Odometries(robot), drive, 0, 1000)
    gap = feed(Odometries(robot), drive, 0, 1000, skip=range(900, 950))
    for k in ("model", "wheel", "fused"):  # all dead-reckoned here (the fused one in the dark room)
        assert gap[999][k].covariance[0, 0] > full[999][k].covariance[0, 0] + (0.4 * 2.0) ** 2 / 3 * 0.5


def test_a_hole_longer_than_the_bridge_is_never_integrated_across(drive):
    """A 26 s hole in every stream (a real recording's logger stalled): no source extrapolates across
    it. With a VIO pose the label check does not refuse after it, every open-loop source restarts
    there (counted); without one they hold their pose (counted), their covariance grown."""
    robot, tr, _, labels = drive
    hole = range(50, 700)  # 2 s → 28 s, VIO valid at 28 s (the dark room starts at 30 s)
    od = Odometries(robot)
    out = feed(od, drive, 0, 720, skip=hole)
    assert od.gap_restarts == 1 and od.gap_holds == 0
    vio = labels[700]
    assert vio is not None
    for k in ("model", "wheel", "ekf", "fused"):
        p = out[700][k].pose
        assert np.hypot(p[0] - vio[0], p[1] - vio[1]) < 0.02, k  # restarted at VIO, not 26 s of extrapolation
    held = Odometries(robot)
    out = feed(held, drive, 0, 1000, skip=range(740, 950))  # ends in the dark room: nothing to restart from
    assert held.gap_holds == 1 and held.gap_restarts == 0
    for k in ("model", "wheel", "ekf"):
        before, after = out[739][k], out[950][k]
        assert np.allclose(after.pose, before.pose, atol=0.05), k  # held (one step of motion at most)
        assert after.covariance[0, 0] > before.covariance[0, 0], k


def test_a_start_without_vio_anchors_every_source_on_the_first_vio_pose_accepted(drive):
    """A service (re)started while VIO is missing starts the odom frame at the origin; the first VIO
    pose it accepts moves every source there (the frame was a placeholder), instead of the fused
    odometry correcting 0.1 m/s at a time towards a VIO it should have been on all along."""
    robot, tr, d, labels = drive
    start = 400  # 16 s into the drive, far from the origin
    late_vio = [None] * 5 + labels[start + 5 : start + 200]
    od = Odometries(robot)
    out = {}
    for k, i in enumerate(range(start, start + 200)):
        ests = od.step(9, i, E + i * 40_000_000, tr.u[i], late_vio[k], tuple(d[i]))
        out[i] = {e.source: e for e in ests}
    followed = [i for i in out if out[i]["fused"].driven_by == "vio"]
    assert followed, "VIO never accepted"
    i0 = followed[0]
    for i in range(i0, start + 200):
        vio = labels[i]
        if vio is None:
            continue
        for k in ("model", "wheel", "ekf"):
            p = out[i][k].pose
            assert np.hypot(p[0] - vio[0], p[1] - vio[1]) < 0.1, (k, i)  # dead-reckoned from VIO, not the origin
        if out[i]["fused"].driven_by == "vio":
            p = out[i]["fused"].pose
            assert np.hypot(p[0] - vio[0], p[1] - vio[1]) < 1e-9, i
    assert np.hypot(*labels[start + 5][:2]) > 0.5  # the case that matters: VIO far from the origin


def test_an_outage_leaves_its_frozen_bias_term_on_the_open_loop_gyro_headings(drive):
    """Through the dark room the bias estimate is frozen: the corrected and EKF covariances carry its
    heading drift (a walk begun at the freeze), and keep what it cost once VIO is back."""
    robot, tr, _, _ = drive
    od = Odometries(robot)
    during = feed(od, drive, 0, int(45 / 0.04))
    assert od.bias.frozen and od.walks["model"].walk is not None and od.walks["ekf"].walk is not None
    q = od.fused.rate_walk
    walk_tt = od.walks["model"].covariance(od.corrected.pose, q)[2, 2]
    assert walk_tt > 0 and during[int(45 / 0.04) - 1]["model"].covariance[2, 2] > walk_tt
    feed(od, drive, int(45 / 0.04), len(tr))
    assert not od.bias.frozen and od.walks["model"].walk is None
    assert od.walks["model"].covariance(od.corrected.pose, q)[2, 2] >= walk_tt  # the heading error stays
    assert od.status()["frozen_bias"]["fitted"] is False  # 60 s of VIO: the configured terms are used

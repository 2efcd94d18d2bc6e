"""Labels judged against the robot's own wheels and gyro (common/odometry/label_check.py), and what
the fused odometry and the online learner do with the verdicts. Simulated drives (pure code)."""

from __future__ import annotations

import collections

import numpy as np
import pytest

from odomlearn.common.learning.model import ModelConfig
from odomlearn.common.learning.online import OnlineConfig, OnlineLearner
from odomlearn.common.odometry import se2
from odomlearn.common.odometry.label_check import OK, UNKNOWN, LabelCheck
from odomlearn.common.odometry.outputs import Odometries
from odomlearn.common.odometry.robot import default_robot
from odomlearn.common.sim.simulator import simulate
from odomlearn.common.wire.channels import CHANNELS, DT
from odomlearn.common.wire.messages import FusedSample

VL, VR, WZ = CHANNELS.index("v_l"), CHANNELS.index("v_r"), CHANNELS.index("wz")
ROBOT = default_robot()
LIMITS = (ROBOT.limits.v_max, ROBOT.limits.w_max) if ROBOT.limits else (2.0, 4.0)


@pytest.fixture(scope="module")
def drive():
    return simulate("teleop", 240.0, seed=7)


def verdicts(tr, labels, valid):
    lc = LabelCheck(v_max=LIMITS[0], w_max=LIMITS[1])
    out = []
    for i in range(len(tr)):
        u = tr.u[i]
        lab = tuple(float(v) for v in labels[i]) if valid[i] else None
        out.append(lc.step(i, float(tr.t[i]), 0.5 * float(u[VL] + u[VR]), float(u[WZ]), lab))
    return np.array(out), lc


def scaled(labels, a, b, factor):
    """Labels whose motion from sample a to b is scaled (a drifting VIO, or a forger's), offset after."""
    out = labels.copy()
    base = np.repeat(labels[a][None], b - a, 0)
    rel = se2.relative(base, labels[a:b])
    rel[:, :2] *= factor
    out[a:b] = se2.compose(base, rel)
    after = se2.relative(np.repeat(labels[b - 1][None], len(labels) - b, 0), labels[b:])
    out[b:] = se2.compose(np.repeat(out[b - 1][None], len(labels) - b, 0), after)
    return out


def moving(tr, a, b, v=0.05):
    return np.abs(0.5 * (tr.u[a:b, VL] + tr.u[a:b, VR])) > v


def test_a_clean_drive_passes(drive):
    out, lc = verdicts(drive, drive.label, drive.label_valid)
    c = collections.Counter(out[drive.label_valid])
    assert c[OK] / drive.label_valid.sum() > 0.98  # the rest: not judgeable yet (start, after dropouts)
    assert set(c) <= {OK, UNKNOWN}
    assert lc.ratio() == pytest.approx(1.0, abs=0.05)


def test_frozen_scaled_and_jumping_labels_are_refused(drive):
    a, b = int(100 / DT), int(140 / DT)
    out, _ = verdicts(drive, scaled(drive.label, a, b, 1.6), drive.label_valid)
    mv = moving(drive, a, b) & drive.label_valid[a:b]
    assert np.mean(out[a:b][mv] == "scale") > 0.9
    frozen = drive.label.copy()
    frozen[a:b] = frozen[a]
    out, _ = verdicts(drive, frozen, drive.label_valid)
    assert np.mean(np.isin(out[a:b][mv], ["frozen", "yaw"])) > 0.9
    jumped = drive.label.copy()
    jumped[a:, 0] += 0.3  # a relocalisation: 0.3 m in one step
    out, _ = verdicts(drive, jumped, drive.label_valid)
    assert out[a] == "jump" and out[a - 1] == OK
    # The new line is judged again within the shortest horizon, then taken.
    assert np.all(out[a + 1 : a + 10] == UNKNOWN) and np.all(out[a + 20 : a + 100] == OK)


def test_a_noisy_reference_is_followed_by_a_poor_dead_reckoner(drive):
    """A particle-filter reference: 3 cm of jitter per pose; a dead-reckoner whose yaw is 1.5× off (a
    skid-steer robot's wheels). The fused odometry follows the reference ≥ 99 % of the labelled time
    and stays within 5 cm of it at p99; a 0.3 m jump is still refused."""
    rng = np.random.default_rng(3)
    labels = drive.label.copy()
    labels[:, :2] += rng.normal(0.0, 0.03, (len(labels), 2))
    jump_at = int(180 / DT)
    labels[jump_at:, 1] += 0.3
    odo = Odometries(ROBOT)
    followed, dev, at_jump = [], [], None
    for i in range(len(drive)):
        u = drive.u[i]
        d = ROBOT.wheel_deltas(float(u[VL]), float(u[VR]))
        poor = (float(d[0]), float(d[1]), 1.5 * float(d[2]))  # the dead-reckoner's yaw over-reads 1.5×
        lab = tuple(float(v) for v in labels[i]) if drive.label_valid[i] else None
        est = {e.source: e for e in odo.step(1, i, int(round((i + 1) * DT * 1e9)), u, lab, poor)}
        f = est["fused"]
        if lab is not None and i < jump_at:  # healthy until the jump
            followed.append(f.driven_by == "vio")
            dev.append(np.hypot(f.pose[0] - lab[0], f.pose[1] - lab[1]))
        if i == jump_at:
            at_jump = f
    assert np.mean(followed) >= 0.99
    assert np.percentile(dev, 99) <= 0.05
    assert at_jump is not None and at_jump.driven_by != "vio"
    assert odo.fused.rejected_by.get("jump", 0) >= 1
    print(f"followed {100 * np.mean(followed):.2f} %, p99 deviation {100 * np.percentile(dev, 99):.1f} cm")


def _samples(tr, labels, valid):
    for i in range(len(tr)):
        lab = tuple(float(v) for v in labels[i]) if valid[i] else None
        yield FusedSample.from_row("r", 0, i, int(round((i + 1) * DT * 1e9)), tr.u[i], lab)


def test_the_learner_is_not_taught_by_a_frozen_or_scaled_vio(drive):
    a, b = int(100 / DT), int(140 / DT)
    for name, labels in (("scaled", scaled(drive.label, a, b, 1.6)), ("frozen", drive.label.copy())):
        if name == "frozen":
            labels[a:b] = labels[a]
        learner = OnlineLearner(ModelConfig(), OnlineConfig(warmup=64), limits=LIMITS)
        taught = []
        for s in _samples(drive, labels, drive.label_valid):
            before = len(learner.pending)
            learner.add(s)
            if len(learner.pending) > before:  # a pair released for learning (its sample is 5 s older)
                taught.append(s.seq - learner.intake.hold)
        taught = np.array(taught)
        inside = taught[(taught >= a) & (taught < b)]
        mv = moving(drive, 0, len(drive))
        # Of the stretch's moving samples, none teaches; a still robot's frozen pose is the truth.
        assert np.sum(mv[inside]) <= 0.02 * np.sum(mv[a:b]), name
        assert learner.intake.rejected > 0.5 * np.sum(mv[a:b]), name


def test_state_round_trip_keeps_what_was_learned(drive):
    _, lc = verdicts(drive, drive.label, drive.label_valid)
    again = LabelCheck(v_max=LIMITS[0], w_max=LIMITS[1])
    again.restore(lc.state())
    assert again.sigma() == lc.sigma() and again.ratio() == lc.ratio()
    with pytest.raises(ValueError):
        again.restore({"noise_xy": [float("nan")], "noise_th": [], "ratios": []})


def test_label_faults_scale_freeze_jump_and_outage(drive):
    from odomlearn.common.io.label_faults import LabelFaults, parse_fault

    faults = LabelFaults([parse_fault(f) for f in ("10:5:scale=1.6", "20:5:freeze", "30:0:jump=0.3", "40:5")])
    rows = [(i, (float(drive.t[i]), drive.u[i], tuple(drive.label[i]))) for i in range(int(50 / DT))]
    out = [r[1][2] for r in faults.rows(rows)]
    i10, i15, i20, i25, i30, i40 = (int(round(s / DT)) for s in (10, 15, 20, 25, 30, 40))
    true_rel = se2.relative(drive.label[i10], drive.label[i15 - 1])
    rel = se2.relative(np.array(out[i10]), np.array(out[i15 - 1]))
    np.testing.assert_allclose(rel[:2], 1.6 * true_rel[:2], atol=1e-9)  # scaled motion …
    np.testing.assert_allclose(  # … then normal motion again, offset
        se2.relative(np.array(out[i15]), np.array(out[i20 - 1])),
        se2.relative(drive.label[i15], drive.label[i20 - 1]),
        atol=1e-9,
    )
    assert all(out[i] == out[i20] for i in range(i20, i25))  # frozen
    before = se2.relative(np.array(out[i30 - 1]), np.array(out[i30]))
    assert np.hypot(*before[:2]) > 0.29  # the jump
    assert all(out[i] is None for i in range(i40, i40 + int(5 / DT)))  # the dark room
    assert out[-1] is not None
    with pytest.raises(ValueError, match="scale"):
        parse_fault("1:2:scale")

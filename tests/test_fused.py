"""The fused odometry's hand-over on scripted streams (common/odometry/fused.py, pure, no Zenoh).

A robot drives smooth arcs; VIO is the truth plus 1 mm / 1 mrad noise; the "learned" δx is the true
step with a heading-rate bias and a scale error, so dead-reckoning drifts the way a model does. The
robot's own sensors (wheel speed, yaw rate: what the label check compares VIO with) say the same.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from odomlearn.common.odometry.error_model import LEARNED_PRIOR, WHEEL_PRIOR, ErrorModel, Propagation
from odomlearn.common.odometry.fused import FusedConfig, FusedOdometry
from odomlearn.common.odometry.se2 import compose_scalar, relative_scalar, wrap_scalar
from odomlearn.common.wire.channels import DT

V_MAX, W_MAX = 0.4, 1.0  # the drive's limits [m/s, rad/s]: the motion bound of one step


class Drive:
    """Truth, VIO and a biased learned δx of a smooth drive, sample by sample."""

    def __init__(self, seconds: float, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        n = int(round(seconds / DT))
        t = np.arange(n) * DT
        v = 0.25 + 0.1 * np.sin(0.21 * t)
        w = 0.6 * np.sin(0.13 * t) + 0.2 * np.sin(0.5 * t + 1.0)
        self.true_d = np.stack([v * DT, np.zeros(n), w * DT], axis=1)
        self.true_d[0] = 0.0
        self.learned_d = self.true_d * [1.01, 1.0, 1.0] + [0.0, 0.0, 0.002 * DT]  # scale error, bias 2 mrad/s
        self.truth = [(1.0, -2.0, 0.3)]
        for d in self.true_d[1:]:
            self.truth.append(compose_scalar(self.truth[-1], tuple(d)))
        noise = rng.normal(0.0, 0.001, size=(n, 3))
        self.vio = [(p[0] + e[0], p[1] + e[1], wrap_scalar(p[2] + e[2])) for p, e in zip(self.truth, noise)]
        self.t = t

    def __len__(self) -> int:
        return len(self.t)

    def sensor(self, i: int) -> tuple[float, float]:
        """The robot's own measurement of sample i: wheel forward speed and yaw rate."""
        return (float(self.learned_d[i, 0]) / DT, float(self.learned_d[i, 2]) / DT)


def machine(rate_walk: float = 0.0, rate_var: float = 0.0, **cfg) -> FusedOdometry:
    models = {"learned": ErrorModel(LEARNED_PRIOR), "wheel": ErrorModel(WHEEL_PRIOR)}
    fz = FusedOdometry(FusedConfig(**cfg), models, v_max=V_MAX, w_max=W_MAX, rate_walk=rate_walk)
    fz.rate_var = rate_var
    return fz


def run(fz: FusedOdometry, drive: Drive, vio_of, fit: bool = True, driver: str = "learned"):
    """Feeds the drive; vio_of(i) gives the VIO pose the machine sees at sample i (or None). The
    learned model's error model is fitted on the learned δx as the inference service does."""
    prop = Propagation(drive.truth[0], 2)
    out = []
    for i in range(len(drive)):
        d = tuple(drive.learned_d[i])
        est = fz.step(drive.t[i], vio_of(i), d, driver, sensor=drive.sensor(i))
        if i > 0:
            prop.step(d, 0)
        if fit:
            fz.models["learned"].observe(drive.t[i], prop, vio_of(i) if est.driven_by == "vio" else None)
        out.append(est)
    return out


def jumps(out, vio, lo: int, hi: int) -> np.ndarray:
    """Per sample in [lo, hi): how far the fused step differs from VIO's step (translation [m])."""
    j = []
    for i in range(lo, hi):
        df = relative_scalar(out[i - 1].pose, out[i].pose)
        dv = relative_scalar(vio[i - 1], vio[i])
        j.append(math.hypot(df[0] - dv[0], df[1] - dv[1]))
    return np.array(j)


def test_handover_healthy_outage_return_with_offset_converges_without_a_jump():
    drive = Drive(150.0)
    n_out0, n_out1 = int(60 / DT), int(90 / DT)  # 30 s outage
    offset = (0.25, -0.15, 0.04)  # VIO comes back relocalised: its frame shifted
    vio = [p if i < n_out1 else compose_scalar(offset, p) for i, p in enumerate(drive.vio)]
    cfg = dict(converge_time=3.0, max_correction_speed=0.1, max_correction_rate=0.1)
    fz = machine(**cfg)
    out = run(fz, drive, lambda i: None if n_out0 <= i < n_out1 else vio[i])

    # Healthy: the fused pose is VIO's, nothing pending.
    for e, p in zip(out[1:n_out0], vio[1:n_out0]):
        assert e.driven_by == "vio" and e.vio_age == 0.0 and e.pose == p and e.correction == (0.0, 0.0, 0.0)
    # Outage: dead-reckoned with the learned δx from the last good VIO pose, flagged, age counting.
    assert fz.models["learned"].fitted
    for k, e in enumerate(out[n_out0:n_out1], start=1):
        assert e.driven_by == "learned" and e.correction is None
        assert e.vio_age == pytest.approx(k * DT, abs=1e-9)
    assert out[n_out0 + int(1 / DT)].outage and not out[n_out0 - 1].outage
    assert out[n_out0].pose == compose_scalar(out[n_out0 - 1].pose, tuple(drive.learned_d[n_out0]))
    # Its covariance grows through the outage: the heading's at every step; the position's overall (its
    # heading-lever part shrinks again when the robot drives back toward where the outage began).
    tr = np.array([np.trace(e.covariance[:2, :2]) for e in out[n_out0:n_out1]])
    th = np.array([e.covariance[2, 2] for e in out[n_out0:n_out1]])
    assert np.all(np.diff(th) > 0) and th[-1] > 10 * th[0]
    assert np.all(tr >= tr[0]) and tr[-1] > 10 * tr[0]

    # Return: the jump of VIO (the dead-reckoning error plus the relocalisation) is spread out.
    ret = next(i for i in range(n_out1, len(out)) if out[i].driven_by == "vio")
    err = out[ret].correction
    assert math.hypot(err[0], err[1]) > 0.2  # the offset is real …
    assert out[ret].pose == compose_scalar(out[ret - 1].pose, tuple(drive.learned_d[ret]))  # … and not applied at once
    # That pose is still the dead-reckoned one, and so is its covariance (what the outage's NEES is
    # computed from): it grew from the last dead-reckoned sample's, it is not VIO's noise + error².
    assert np.all(np.diag(out[ret].covariance) >= np.diag(out[ret - 1].covariance))
    e = np.array(err)
    assert e @ np.linalg.solve(out[ret].covariance, e) != pytest.approx(3.0, abs=0.05)
    done = next(i for i in range(ret, len(out)) if out[i].correction == (0.0, 0.0, 0.0))
    j = jumps(out, vio, ret + 1, done + 50)
    assert j.max() <= cfg["max_correction_speed"] * DT + 1e-9  # never faster than the correction limit
    steps = [math.hypot(*relative_scalar(out[i - 1].pose, out[i].pose)[:2]) for i in range(1, len(out))]
    assert max(steps) <= (V_MAX + cfg["max_correction_speed"]) * DT  # never a step the robot cannot make
    rot = [abs(relative_scalar(out[i - 1].pose, out[i].pose)[2]) for i in range(1, len(out))]
    assert max(rot) <= (W_MAX + cfg["max_correction_rate"]) * DT
    t_conv = (done - ret) * DT
    bound = max(cfg["converge_time"], math.hypot(err[0], err[1]) / cfg["max_correction_speed"])
    assert t_conv <= bound + 0.5
    print(
        f"hand-over: correction {math.hypot(err[0], err[1]):.3f} m, largest jump {j.max() * 1e3:.2f} mm/step, "
        f"converged in {t_conv:.2f} s, VIO followed again {(ret - n_out1) * DT:.2f} s after it returned"
    )
    for e, p in zip(out[done:], vio[done:]):  # and then VIO's again
        assert e.driven_by == "vio" and e.pose == p


def test_an_injected_vio_jump_is_gated_counted_and_handed_over_smoothly():
    drive = Drive(40.0, seed=1)
    at = int(20 / DT)
    jump = (0.12, 0.05, 0.0)
    vio = [p if i < at else (p[0] + jump[0], p[1] + jump[1], p[2]) for i, p in enumerate(drive.vio)]
    fz = machine(converge_time=2.0)
    out = run(fz, drive, lambda i: vio[i])
    assert out[at].rejected and fz.rejections == 1 and out[at].driven_by == "learned"
    assert out[at].verdict == "jump" and fz.rejected_by == {"jump": 1}
    assert not out[at - 1].rejected and not any(e.rejected for e in out[at + 1 :])
    # Not followed until the new line has been judged consistent over the shortest horizon, then
    # handed over smoothly.
    back = next(i for i in range(at, len(out)) if out[i].driven_by == "vio")
    assert (back - at) * DT == pytest.approx(fz.check.cfg.horizons[0], abs=DT + 1e-9)
    assert jumps(out, vio, at + 1, len(out)).max() <= 0.1 * DT + 1e-9
    assert out[-1].pose == vio[-1]  # it ends on the (relocalised) VIO, having never jumped to it
    assert jumps(out, vio, at, at + 1)[0] > 0.1  # at the jump itself the fused pose did not follow


def test_a_single_vio_glitch_never_moves_the_fused_pose():
    drive = Drive(30.0, seed=2)
    at = int(15 / DT)
    vio = list(drive.vio)
    vio[at] = (vio[at][0] + 0.5, vio[at][1], vio[at][2] + 0.3)  # one absurd pose, then normal again
    fz = machine()
    out = run(fz, drive, lambda i: vio[i])
    assert out[at].rejected and out[at + 1].rejected and fz.rejections == 2
    dev = [math.hypot(e.pose[0] - p[0], e.pose[1] - p[1]) for e, p in zip(out, drive.vio)]
    assert max(dev) < 0.01  # the glitch never reached the fused pose


def test_without_a_model_the_wheels_drive_it_flagged():
    drive = Drive(20.0, seed=3)
    fz = machine()
    out = run(fz, drive, lambda i: None if i >= 200 else drive.vio[i], fit=False, driver="wheel")
    assert out[199].driven_by == "vio" and all(e.driven_by == "wheel" for e in out[200:])


def test_lost_samples_add_the_motion_they_may_hide():
    drive = Drive(20.0, seed=4)
    fz = machine()
    out = run(fz, drive, lambda i: None if i >= 250 else drive.vio[i], fit=False)
    before = out[-1].covariance.copy()
    e = fz.step(drive.t[-1] + 11 * DT, None, (0.01, 0.0, 0.0), "learned", missing=10)
    span = 11 * DT  # ten lost samples and this one
    assert e.covariance[0, 0] - before[0, 0] >= (V_MAX * (span - DT)) ** 2 / 3 * 0.99
    assert e.vio_age == pytest.approx(before.shape[0] * 0 + out[-1].vio_age + span)


def test_distance_convergence_waits_while_standing_still():
    drive = Drive(30.0, seed=5)
    n0, n1 = 300, 500
    still = n1 + 20  # from here on the robot stands still and VIO keeps reporting the same pose
    drive.learned_d[still + 1 :] = 0.0
    vio = [drive.vio[min(i, still)] for i in range(len(drive))]
    fz = machine(converge_time=None, converge_distance=0.5)
    out = run(fz, drive, lambda i: None if n0 <= i < n1 else vio[i], fit=False)
    pend = [e.correction for e in out[still + 1 :]]
    back = next(i for i in range(n1, len(out)) if out[i].driven_by == "vio")
    assert back <= still and all(e.driven_by == "vio" for e in out[back:])
    assert math.hypot(*out[back].correction[:2]) > 1e-3
    assert pend[0] != (0.0, 0.0, 0.0) and pend[-1] == pend[0]  # standing still: nothing moves


def test_config_needs_a_way_to_converge():
    with pytest.raises(ValueError):
        FusedConfig(converge_time=None, converge_distance=None)
    with pytest.raises(ValueError):
        FusedConfig(gate_sigma=0.0)


def test_state_round_trip_continues_exactly():
    drive = Drive(40.0, seed=6)
    vio_of = lambda i: None if 400 <= i < 700 else drive.vio[i]  # noqa: E731
    a = machine(rate_walk=9e-10, rate_var=1e-8)
    ref = run(a, drive, vio_of)
    b = machine(rate_walk=9e-10, rate_var=1e-8)
    part = Drive(40.0, seed=6)
    n = 500  # in the middle of the outage
    prop = Propagation(part.truth[0], 2)
    for i in range(n):
        d = tuple(part.learned_d[i])
        est = b.step(part.t[i], vio_of(i), d, "learned", sensor=part.sensor(i))
        if i > 0:
            prop.step(d, 0)
        b.models["learned"].observe(part.t[i], prop, vio_of(i) if est.driven_by == "vio" else None)
    saved = b.state()
    c = FusedOdometry(
        FusedConfig(),
        {"learned": ErrorModel.from_state(b.models["learned"].state()), "wheel": ErrorModel(WHEEL_PRIOR)},
        v_max=V_MAX,
        w_max=W_MAX,
        rate_walk=9e-10,
    )
    c.restore(saved)
    e = c.step(part.t[n], vio_of(n), tuple(part.learned_d[n]), "learned", sensor=part.sensor(n))
    assert e.pose == ref[n].pose and e.vio_age == ref[n].vio_age
    assert np.allclose(e.covariance, ref[n].covariance, rtol=1e-9, atol=0)


def test_a_frozen_bias_estimate_widens_the_outage_heading_as_t2_and_t3():
    """Dead-reckoning with the learned δx (the compensated gyro's heading): the bias estimate's
    variance p frozen at the outage's start adds p·t², its random walk q adds q·t³/3 to the heading
    variance; VIO-driven samples and the wheel fallback add nothing."""
    drive = Drive(40.0, seed=2)
    vio_of = lambda i: None if 400 <= i < 900 else drive.vio[i]  # noqa: E731
    p, q = 1e-8, 9e-10
    plain = run(machine(), drive, vio_of, fit=False)
    walk = run(machine(rate_walk=q, rate_var=p), drive, vio_of, fit=False)
    t = 499 * DT  # the last dead-reckoned sample, 499 steps after the first
    extra = walk[898].covariance[2, 2] - plain[898].covariance[2, 2]
    assert extra == pytest.approx(p * (t + DT) ** 2 + q * (t + DT) ** 3 / 3, rel=0.02)
    assert walk[300].covariance.tolist() == plain[300].covariance.tolist()
    wheel = run(machine(rate_walk=q, rate_var=p), drive, vio_of, fit=False, driver="wheel")
    plain_wheel = run(machine(), drive, vio_of, fit=False, driver="wheel")
    assert np.allclose(wheel[898].covariance, plain_wheel[898].covariance, rtol=1e-12, atol=0)

"""Tests of the Jackal simulator (common/sim/) and common/odometry/kinematics.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from odomlearn.common.odometry import se2
from odomlearn.common.odometry.kinematics import wheel_deltas, wheel_step
from odomlearn.common.sim.simulator import (
    PROFILES,
    SIMULATOR_VERSION,
    JackalParams,
    JackalSimulator,
    SimTrace,
    odometry_end_error,
    simulate,
    wheel_odometry,
)
from odomlearn.common.wire.channels import CHANNELS, DT

P = JackalParams()


@pytest.fixture(scope="module")
def runs():
    """One 300 s run per profile (seed 1), with raw streams, shared by the tests below."""
    return {prof: simulate(prof, 300.0, seed=1, raw=True) for prof in PROFILES}


# --- wheel_deltas / wheel_odometry -----------------------------------------------------------


def test_wheel_deltas_are_the_exact_arc():
    v_l, v_r, dt, tr = 0.2, 0.35, 0.04, P.track_nominal
    # Fine Euler integration of constant (v, ω) converges to the exact arc.
    v, w = 0.5 * (v_l + v_r), (v_r - v_l) / tr
    n = 100000
    th = np.arange(n) * w * dt / n + 0.5 * w * dt / n
    ref = (np.sum(v * np.cos(th)) * dt / n, np.sum(v * np.sin(th)) * dt / n, w * dt)
    assert np.allclose(wheel_deltas(v_l, v_r, dt, tr), ref, atol=1e-12)
    # Straight line, spin in place, and arrays row by row like scalars.
    assert wheel_deltas(0.3, 0.3, 0.04, tr) == pytest.approx((0.012, 0.0, 0.0))
    dx, dy, dth = wheel_deltas(-0.1, 0.1, 0.04, tr)
    assert abs(dx) < 1e-15 and abs(dy) < 1e-15 and dth == pytest.approx(0.2 / tr * 0.04)
    vl = np.array([0.2, 0.3, -0.1, 0.0])
    vr = np.array([0.35, 0.3, 0.1, 1e-9])
    assert np.allclose(wheel_deltas(vl, vr, dt, tr), [wheel_deltas(a, b, dt, tr) for a, b in zip(vl, vr)], atol=1e-15)
    # The plain-float step of the services' per-sample path is the same arc, near θ = 0 too.
    for a, b in zip([*vl, 0.3, 0.3], [*vr, 0.3 + 1e-12, 0.3 - 1e-7]):
        assert np.allclose(wheel_step(a, b, dt, tr), wheel_deltas(a, b, dt, tr), rtol=1e-12, atol=1e-18)


def test_wheel_odometry_convention():
    u = np.zeros((3, 8))
    u[:, 0:2] = 0.25  # straight at 0.25 m/s
    pose = wheel_odometry(u, start=(1.0, 2.0, math.pi / 2))
    assert pose.shape == (3, 3)
    # pose[i] is after sample i: the first row already contains one sample of motion.
    assert np.allclose(pose[:, 0], 1.0, atol=1e-12)
    assert np.allclose(pose[:, 1], 2.0 + 0.25 * DT * np.arange(1, 4))


# --- reproducibility and chunking -----------------------------------------------------------


def test_reproducible_and_seed_dependent():
    a = simulate("teleop", 20.0, seed=3)
    b = simulate("teleop", 20.0, seed=3)
    c = simulate("teleop", 20.0, seed=4)
    for name in ("t", "u", "label", "label_valid", "truth"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert not np.array_equal(a.u, c.u)
    assert not np.array_equal(a.truth, c.truth)
    assert a.info["version"] == SIMULATOR_VERSION


def test_run_continues_across_chunks():
    sim = JackalSimulator("irregular", seed=5)
    first, second = sim.run(30.0, raw=True), sim.run(30.0, raw=True)
    whole = simulate("irregular", 60.0, seed=5, raw=True)
    assert first.t[0] == 0.0 and len(first) == len(second) == 750
    joined = SimTrace.concat([first, second])
    assert np.allclose(np.diff(joined.t), DT)
    assert second.t[0] == pytest.approx(30.0)
    # Every noise source has its own generator: chunking changes nothing at all.
    for name in ("t", "u", "label", "label_valid", "truth"):
        assert np.array_equal(getattr(joined, name), getattr(whole, name)), name
    assert np.array_equal(joined.raw.imu_acc, whole.raw.imu_acc)
    assert np.allclose(np.diff(joined.raw.t), 1.0 / P.physics_rate_hz)


# --- every profile ------------------------------------------------------------------------


@pytest.mark.parametrize("profile", PROFILES)
def test_profile_runs_in_limits_and_in_room(runs, profile):
    tr = runs[profile]
    n = len(tr)
    assert n == 7500 and tr.u.shape == (n, len(CHANNELS)) and tr.label.shape == (n, 3)
    assert np.isfinite(tr.u).all() and np.isfinite(tr.label).all() and np.isfinite(tr.truth).all()
    assert np.allclose(tr.t, np.arange(n) * DT)
    assert np.array_equal(tr.truth[0], np.zeros(3))
    # The paper's limits, on the commands and on the true motion.
    assert np.abs(tr.cmd[:, 0]).max() <= P.v_max + 1e-12 and np.abs(tr.cmd[:, 1]).max() <= P.w_max + 1e-12
    assert np.abs(tr.raw.twist[:, 0]).max() <= P.v_max + 0.01
    assert np.abs(tr.raw.twist[:, 2]).max() <= P.w_max + 0.02
    # It actually drives (and turns).
    dist = np.sum(np.linalg.norm(np.diff(tr.truth[:, :2], axis=0), axis=1))
    assert dist > 30.0
    assert np.abs(tr.twist[:, 2]).max() > 0.3
    # Stays inside the 8 m × 6 m room (robot centre at least 0.2 m from the walls).
    w, h = P.room_size
    x, y = tr.truth_room[:, 0], tr.truth_room[:, 1]
    assert x.min() > 0.2 and y.min() > 0.2 and x.max() < w - 0.2 and y.max() < h - 0.2
    # The truth in the start frame is the room pose seen from the start pose.
    assert np.allclose(se2.relative(np.array(tr.info["room_start"]), tr.truth_room), tr.truth, atol=1e-9)


def test_session_profile_has_an_operators_pauses(runs):
    """The outage protocol's sessions: teleop plus 5–30 s pauses with the deadman released (wheels
    exactly still, the body at rest), about every 2 minutes."""
    tr = runs["session"]
    still = (tr.u[:, 0] == 0) & (tr.u[:, 1] == 0)
    run = np.zeros(len(still), dtype=int)
    for i in range(len(still)):
        run[i] = run[i - 1] + 1 if still[i] and i else int(still[i])
    assert run.max() * DT >= 5.0 and 0.05 < still.mean() < 0.4
    late = np.flatnonzero(run * DT > 2.0)  # well inside a pause
    assert np.abs(tr.twist[late]).max() < 1e-3


def test_floors_all_visited(runs):
    floors = np.concatenate([tr.floor for tr in runs.values()])
    counts = np.bincount(floors, minlength=len(P.floors()))
    assert (counts > 0.05 * len(floors)).all(), counts


# --- IMU ----------------------------------------------------------------------------------


def test_imu_at_rest_reads_gravity_on_plus_z(runs):
    tr = runs["teleop"]
    v = np.abs(tr.raw.twist).reshape(len(tr), -1, 3).max(axis=1)
    rest = (v < 1e-6).all(axis=1)
    assert rest.sum() > 20
    acc = tr.u[rest, 2:5].mean(axis=0)
    assert acc[2] == pytest.approx(P.gravity, abs=0.15)
    assert abs(acc[0]) < 0.15 and abs(acc[1]) < 0.15
    assert np.abs(tr.u[rest, 5:8].mean(axis=0)).max() < 0.01  # gyro: bias only
    assert tr.u[0, 4] == pytest.approx(P.gravity, abs=0.2)  # sample 0 is at rest too


def test_gyro_z_follows_true_yaw_rate(runs):
    for tr in runs.values():
        yaw_rate = np.diff(np.unwrap(tr.truth[:, 2])) / DT  # average over each 40 ms interval
        err = tr.u[1:, 7] - yaw_rate
        assert abs(err.mean()) < 0.01  # bias (gyro_bias_std = 0.002 rad/s)
        assert err.std() < 0.005  # white noise averaged over 8 samples
        assert np.corrcoef(tr.u[1:, 7], yaw_rate)[0, 1] > 0.99


def test_accelerometer_sees_tangential_and_centripetal_acceleration(runs):
    tr = runs["round"]
    vx, vy, w = tr.twist.T
    cent = tr.u[1:, 3] - (vx * w)[1:]
    assert abs(np.median(cent)) < 0.05  # ay ≈ v·ω
    assert np.corrcoef(tr.u[1:, 3], (vx * w)[1:])[0, 1] > 0.8
    tr = runs["irregular"]
    dvdt = np.diff(tr.twist[:, 0]) / DT
    assert np.corrcoef(tr.u[1:, 2], dvdt)[0, 1] > 0.95  # hard brakings and accelerations
    assert dvdt.min() < -1.5 and dvdt.max() > 1.5


def test_fused_imu_is_the_average_of_the_physics_rate_imu(runs):
    tr = runs["infinite"]
    k = P.steps_per_sample
    assert len(tr.raw) == k * len(tr)
    assert np.allclose(tr.u[:, 2:5], tr.raw.imu_acc.reshape(-1, k, 3).mean(axis=1))
    assert np.allclose(tr.u[:, 5:8], tr.raw.imu_gyro.reshape(-1, k, 3).mean(axis=1))
    assert np.array_equal(tr.u[:, 0:2], tr.raw.wheel_speed[k - 1 :: k])


# --- skid-steer kinematics and odometry drift ----------------------------------------------


def test_effective_track_is_wider_than_geometric(runs):
    tr = runs["teleop"]
    turning = np.abs(tr.u[:, 1] - tr.u[:, 0]) > 0.1
    w_geo = (tr.u[turning, 1] - tr.u[turning, 0]) / P.track_geometric
    w_true = np.diff(np.unwrap(tr.truth[:, 2]), prepend=0.0)[turning] / DT
    ratio = w_true / w_geo
    assert np.all(ratio < 0.9)  # true ω < (v_r − v_l) / B
    assert 1.35 < 1.0 / np.median(ratio) < 1.75  # χ around 1.5


def test_longitudinal_slip_under_acceleration_and_braking(runs):
    tr = runs["irregular"]
    rel = se2.relative(tr.truth[:-1], tr.truth[1:])  # true motion during sample i (i ≥ 1)
    v_ground = rel[:, 0] / DT
    v_wheel = 0.5 * (tr.u[1:, 0] + tr.u[1:, 1]) * P.wheel_radius_true / P.wheel_radius_nominal
    acc = np.diff(tr.twist[:, 0]) / DT
    straight = np.abs(tr.twist[1:, 2]) < 0.05
    slip = v_wheel - v_ground
    accel, brake = straight & (acc > 1.0), straight & (acc < -1.0)
    cruise = straight & (np.abs(acc) < 0.05) & (np.abs(tr.twist[1:, 0]) > 0.2)
    assert accel.sum() > 20 and brake.sum() > 20
    assert np.mean(slip[accel]) > 0.002  # wheels turn faster than the ground moves
    assert np.mean(slip[brake]) < -0.002  # and slower when braking
    assert abs(np.mean(slip[cruise])) < 0.001


def test_encoders_measure_nominal_radius_speed(runs):
    tr = runs["teleop"]
    v_enc = 0.5 * (tr.u[:, 0] + tr.u[:, 1])
    moving = np.abs(tr.twist[:, 0]) > 0.2
    # Encoders count wheel turns × nominal radius; the real tyre rolls 1.5 % further per turn.
    ratio = np.median(tr.twist[moving, 0] / v_enc[moving])
    assert ratio == pytest.approx(P.wheel_radius_true / P.wheel_radius_nominal, abs=0.005)
    # Exactly zero at rest (no ticks, no noise).
    assert tr.u[0, 0] == 0.0 and tr.u[0, 1] == 0.0


def test_wheel_odometry_drifts_decimetres_not_metres():
    errs = [odometry_end_error(simulate("teleop", 60.0, seed=s)) for s in range(4)]
    pos = np.array([e[0] for e in errs])
    head = np.degrees([e[1] for e in errs])
    assert pos.max() < 1.5 and pos.min() > 0.03, pos
    assert 0.1 < np.median(pos) < 0.8, pos
    assert head.max() > 3.0 and head.max() < 60.0, head


def test_odometry_drift_comes_from_slip_not_noise():
    # Without the skid-steer effects and radius error the same sensors give near-perfect odometry.
    from dataclasses import replace

    from odomlearn.common.sim.simulator import TILES

    ideal = replace(
        P,
        wheel_radius_scale=1.0,
        wheel_radius_asymmetry=0.0,
        spin_chi_gain=0.0,
        floor_patches=(),
        floor_default=replace(TILES, lateral_skid=0.0, x_icr=0.0, slip_stiffness=1e6),
    )
    pos, head = odometry_end_error(simulate("teleop", 60.0, seed=0, params=ideal), ideal)
    assert pos < 0.05 and head < math.radians(1.0)


# --- VIO labels ---------------------------------------------------------------------------


def test_vio_drift_below_one_percent_of_distance(runs):
    for tr in runs.values():
        dist = np.cumsum(np.linalg.norm(np.diff(tr.truth[:, :2], axis=0, prepend=0.0), axis=1))
        err = np.linalg.norm(tr.label[:, :2] - tr.truth[:, :2], axis=1)
        ok = tr.label_valid & (dist > 5.0)
        assert np.all(err[ok] < 0.01 * dist[ok] + 0.005)
        # Small white noise: label increments follow the true increments to ~mm.
        inc = np.diff(tr.label[:, :2], axis=0) - np.diff(tr.truth[:, :2], axis=0)
        both = tr.label_valid[1:] & tr.label_valid[:-1]
        assert 0.0005 < inc[both].std() < 0.003


def test_vio_dropouts_in_a_long_run():
    tr = simulate("infinite", 1200.0, seed=2)
    inv = ~tr.label_valid
    starts = np.flatnonzero(np.diff(inv.astype(int)) == 1) + 1
    ends = np.flatnonzero(np.diff(inv.astype(int)) == -1) + 1
    assert len(starts) >= 2
    lengths = (ends[: len(starts)] - starts[: len(ends)]) * DT
    assert np.all(lengths >= 0.5 - DT) and np.all(lengths <= 2.0 + DT)
    assert inv.mean() < 0.03
    # The label is held during a dropout.
    s = starts[0]
    assert np.array_equal(tr.label[s], tr.label[s - 1])


# ----------------------------------------------------------------------------------------------
# Long VIO outages (dark rooms): an option that leaves the default output bit-identical
# ----------------------------------------------------------------------------------------------

#: sha256 (first 16 hex digits) of every array of a 2 × 60 s run, computed with simulator version 1.1
#: (1.0 plus the gyro's scale factor and cross-axis sensitivity): within a version the default output
#: must never change (options such as the outages leave it alone).
DEFAULT_DIGESTS = {
    ("teleop", 0): "5d832fa0777ad709",
    ("teleop", 1): "af656129c36aee2a",
    ("round", 0): "daf243a7a2e250b6",
    ("infinite", 1): "7982b7131313777d",
    ("irregular", 0): "9d6333b5c73f5f69",
}


def _digest(sim: JackalSimulator) -> str:
    import hashlib

    h = hashlib.sha256()
    for _ in range(2):
        tr = sim.run(60.0)
        for a in (tr.t, tr.u, tr.label, tr.label_valid, tr.truth, tr.truth_room, tr.twist, tr.cmd, tr.floor):
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


@pytest.mark.parametrize("profile,seed", sorted(DEFAULT_DIGESTS))
def test_default_output_is_unchanged_by_the_outage_option(profile, seed):
    assert _digest(JackalSimulator(profile, seed)) == DEFAULT_DIGESTS[(profile, seed)]


def test_long_outages_scheduled_and_random():
    p = JackalParams(vio_outages=((20.0, 30.0),), vio_outage_rate=1 / 60, vio_outage_first_after=60.0)
    sim = JackalSimulator("round", 4, p)
    tr = SimTrace.concat([sim.run(130.0), sim.run(170.0)])
    base = JackalSimulator("round", 4).run(300.0)
    # Only the labels' validity (and the held labels) differ from the default run.
    assert np.array_equal(tr.u, base.u) and np.array_equal(tr.truth, base.truth)
    assert not tr.label_valid[(tr.t >= 20.0) & (tr.t < 50.0)].any()
    assert np.all(tr.label[(tr.t >= 20.0) & (tr.t < 50.0)] == tr.label[int(20.0 / 0.04) - 1])
    runs, start = [], None
    for i, ok in enumerate(tr.label_valid):
        if not ok and start is None:
            start = i
        elif ok and start is not None:
            runs.append((start * 0.04, (i - start) * 0.04))
            start = None
    long = [r for r in runs if r[1] >= 25.0]
    assert long[0] == pytest.approx((20.0, 30.0), abs=0.05)
    rand = long[1:]
    assert rand and all(r[0] >= 60.0 and 30.0 - 0.05 <= r[1] <= 120.0 + 0.05 for r in rand)
    one = JackalSimulator("round", 4, p).run(300.0)  # chunking never changes the numbers
    assert np.array_equal(one.label_valid, tr.label_valid) and np.array_equal(one.label, tr.label)
    with pytest.raises(ValueError):
        JackalParams(vio_outages=((10.0, 0.0),))

"""`odomlearn calibrate` recovers errors injected into simulated bags (mount, accelerometer convention,
time offsets, wheel-speed scale, skid-steer track, label scale), and the consistency checks of
import refuse what cannot be physical (inverted yaw axis, swapped wheels, labels in mm) with one
line and its fix, and report plausible errors (a 1.34× label scale) loudly."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
import yaml

from odomlearn.common.io import bags
from odomlearn.common.odometry.robot import default_robot, load_robot
from odomlearn.common.odometry.rotations import rpy_matrix
from odomlearn.common.sim.example_bag import Quirks, make_example_bag
from odomlearn.tools import bag_import, calibrate

JACKAL = default_robot()
# What goes wrong on the robot of bag W: an IMU tilted and turned 30° whose driver reports
# acceleration instead of specific force, IMU stamps 50 ms late, label stamps 80 ms early, encoders
# reading 5 % slow, and a floor whose skid-steer track factor is 1.3 (the description says 1.5).
W = Quirks(
    imu_rpy_deg=(10.0, -5.0, 30.0),
    accel_sign=-1.0,
    imu_time_offset_s=0.05,
    label_time_offset_s=-0.08,
    encoder_scale=0.95,
    chi=1.3,
)
L = Quirks(label_scale=1.34)  # a real bag's defect: labels move 1.34× the wheel distance


@pytest.fixture(scope="module")
def bag_w(tmp_path_factory):
    return make_example_bag(tmp_path_factory.mktemp("cal") / "w", "mcap", 60.0, seed=4, quirks=W)


@pytest.fixture(scope="module")
def bag_l(tmp_path_factory):
    return make_example_bag(tmp_path_factory.mktemp("cal") / "l", "mcap", 40.0, seed=6, quirks=L)


def truth(ex) -> tuple[float, float]:
    """(true speed / bag wheel speed, true effective track [m, true ground speed units]) of the drive,
    from the simulator's true twist: least squares over the whole drive, as calibrate measures them."""
    tr, q = ex.trace, ex.quirks
    v = 0.5 * (tr.u[:, 0] + tr.u[:, 1]) * q.encoder_scale
    k = float(np.dot(tr.twist[:, 0], v) / np.dot(v, v))
    w, dv = tr.twist[:, 2], (tr.u[:, 1] - tr.u[:, 0]) * q.encoder_scale
    sel = np.abs(w) > 0.1
    return k, float(np.dot(dv[sel], w[sel]) / np.dot(w[sel], w[sel])) * k


def angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1)))


def run_calibrate(tmp_path, capsys, path) -> tuple[dict, dict, str]:
    robot_out, map_out = tmp_path / "robot.yaml", tmp_path / "map.yaml"
    code = calibrate.main([str(path), "-o", str(robot_out), "--topic-map-out", str(map_out)])
    out = capsys.readouterr().out
    assert code == 0, out
    return yaml.safe_load(robot_out.read_text()), yaml.safe_load(map_out.read_text()), out


def test_calibrate_recovers_injected_errors(bag_w, tmp_path, capsys):
    robot, tm, out = run_calibrate(tmp_path, capsys, bag_w.path)
    k_true, track_true = truth(bag_w)
    imu = tm["imu"]
    R = rpy_matrix(*(math.radians(a) for a in imu["rotation"]["rpy_deg"]))
    assert angle_deg(R, rpy_matrix(*(math.radians(a) for a in W.imu_rpy_deg))) < 1.5, imu
    assert imu["accel_scale"] == -1.0
    assert imu["time_offset_s"] == pytest.approx(-W.imu_time_offset_s, abs=0.01)
    assert tm["labels"]["time_offset_s"] == pytest.approx(-W.label_time_offset_s, abs=0.01)
    assert tm["labels"].get("scale", 1.0) == pytest.approx(1.0, abs=0.03)
    assert "radius" not in tm["wheels"]  # the calibrated description's radius applies
    assert robot["wheel_radius_multiplier"] == pytest.approx(k_true, rel=0.01)
    track = robot["wheel_separation_multiplier"] * robot["track"]
    assert track == pytest.approx(track_true, rel=0.02)
    # The written files work together: the data imports without a finding left to warn about.
    desc = load_robot(str(tmp_path / "robot.yaml"))
    fused, _, _ = bags.import_bag(bag_w.path, bags.load_topic_map(tmp_path / "map.yaml"), desc)
    assert len(fused) > 1400
    assert "checks with the calibration applied:" in out and "warn:" not in out.split("checks with")[1]
    print(
        f"true: wheel scale {k_true:.4f}, track {track_true:.4f} m; "
        f"estimated {robot['wheel_radius_multiplier']:.4f}, {track:.4f} m"
    )


def test_label_scale_reported_loudly_with_its_estimate(bag_l, caplog):
    """Labels 1.34× too large: plausible (the model can learn a scale), so imported, with one loud
    line that says who is off — the accelerometer (metric) clears the wheels — and the fix."""
    import re

    tm = dict(bag_l.topic_map)
    tm["labels"] = {k: v for k, v in tm["labels"].items() if k != "scale"}  # the map does not know
    with caplog.at_level(logging.WARNING):
        fused, _, _ = bags.import_bag(bag_l.path, bags.parse_topic_map(tm), JACKAL)
    assert len(fused) > 900
    loud = [r.getMessage() for r in caplog.records if "CHECK" in r.getMessage() and "labels move" in r.getMessage()]
    assert len(loud) == 1, loud
    m = re.search(
        r"puts true speed at ([\d.]+) \(95 % ([\d.]+)–([\d.]+), \d+ accelerations\)× the wheels', so the wheels are "
        r"right and the labels [\d.]+× \(95 % [\d.]+–[\d.]+\) true distance; fix: labels.scale: ([\d.]+)",
        loud[0],
    )
    assert m, loud[0]
    k_true, _ = truth(bag_l)
    assert float(m.group(4)) == pytest.approx(L.label_scale, rel=0.03)
    assert float(m.group(2)) <= k_true <= float(m.group(3))  # the accelerometer's interval holds the truth


def test_proposal_takes_the_yaw_axis_from_the_gyro(bag_w):
    """Gravity alone (the old proposal) would put 'up' on the IMU's −z here and invert the gyro's
    yaw axis; signed by the gyro's rotation against the wheels, the mount is right."""
    with bags.open_bag(bag_w.path) as bag:
        prop = bags.propose(bag, JACKAL)
    imu = prop.topic_map().imu
    assert imu.accel_scale == -1.0
    assert imu.rotation is not None
    assert angle_deg(imu.rotation.matrix(), rpy_matrix(*(math.radians(a) for a in W.imu_rpy_deg))) < 3


def _map_with(ex, **changes) -> dict:
    tm = {k: (dict(v) if isinstance(v, dict) else v) for k, v in ex.topic_map.items()}
    for path, value in changes.items():
        section, key = path.split("__")
        tm[section][key] = value
    return tm


def test_physically_impossible_data_is_refused_with_the_fix(bag_w, tmp_path, capsys):
    true_rot = list(W.imu_rpy_deg)
    # Gravity-only mount: the upside-down rotation, accelerometer taken as specific force.
    flipped = rpy_matrix(math.pi, 0, 0) @ rpy_matrix(*(math.radians(a) for a in true_rot))
    from odomlearn.common.odometry.rotations import matrix_rpy

    cases = {
        "inverted yaw": (
            _map_with(
                bag_w, imu__rotation={"rpy_deg": [math.degrees(a) for a in matrix_rpy(flipped)]}, imu__accel_scale=1.0
            ),
            "imu: the gyro's yaw axis is inverted (gyro–wheels r = −",
        ),
        "swapped wheels": (
            _map_with(
                bag_w,
                wheels__joints=[
                    dict(j, side="right" if j["side"] == "left" else "left")
                    for j in bag_w.topic_map["wheels"]["joints"]
                ],
            ),
            "left and right are swapped",
        ),
        "labels in mm": (_map_with(bag_w, labels__scale=0.001), "not a physical scale error"),
    }
    for name, (tm, expected) in cases.items():
        p = tmp_path / "m.yaml"
        p.write_text(yaml.safe_dump(tm))
        code = bag_import.main([str(bag_w.path), "--topic-map", str(p), "-o", str(tmp_path / "o.mcap")])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and err[0].startswith("odomlearn import: error: "), (name, err)
        assert expected.replace("−", "-") in err[0].replace("−", "-"), (name, err[0])
        assert "fix:" in err[0] or "labels.scale" in err[0], err[0]
        if name == "inverted yaw":  # the fix is the true mount and the accelerometer's sign
            fix = err[0].split("fix: imu.rotation: {rpy_deg: [")[1].split("]")[0]
            R = rpy_matrix(*(math.radians(float(a)) for a in fix.split(",")))
            assert angle_deg(R, rpy_matrix(*(math.radians(a) for a in true_rot))) < 1.5
            assert "imu.accel_scale: -1" in err[0]

"""Each diagnosis names the cause the data support, and every fix it prints works when applied.

For each defect a real recording had — a gyro in deg/s; a JointState velocity field 0.007× the rate
of its positions (a TurtleBot3's); labels that are a camera optical frame's poses; IMU stamps 150 ms
late; a robot whose wheels are only its controller's nav_msgs/Odometry, with a deg/s gyro, with its
twist in the parent frame, in a mirrored (left-handed) frame, or a rolling mean 0.4 s behind its pose
(a Husky's: blamed on the IMU's clock before); another robot's description for a
bag that has its URDF — an example bag with exactly that defect
(common/sim/example_bag.py DEFECTS) is imported with the map a user would have written. Every fix
printed (the refusal's line and the CHECK warnings) is parsed back from the printed text
(common/io/fixes.py), applied to the topic map and the robot description, and the bag imported
again: it must pass the same checks, with that finding gone. The proposal (no --topic-map) must
import the bag as it is. And on metric labels under an accelerometer too noisy to tell a label scale
from a wheel scale, no label scale is proposed by import or calibrate; a check that cannot decide
(a robot that barely moves) refuses nothing.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import yaml

from odomlearn.common.io import consistency, fixes
from odomlearn.common.odometry.robot import default_robot
from odomlearn.common.sim.example_bag import DEFECTS, make_example_bag
from odomlearn.tools import bag_import, calibrate

DURATION = 40.0

# defect → (what the user's map lacks or has wrong, the robot description, the finding, its level, the fix keys)
CASES = {
    "gyro-deg": ({"imu.gyro_scale": None}, "jackal", "imu.gyro_units", "refuse", {"imu.gyro_scale"}),
    "joint-velocity": ({"wheels.field": "velocity"}, "jackal", "wheels.field", "refuse", {"wheels.field"}),
    "optical-labels": ({"labels.rotation": None}, "jackal", "labels.frame", "refuse", {"labels.rotation"}),
    "imu-lag": ({"imu.time_offset_s": None}, "jackal", "imu.time_offset", "warn", {"imu.time_offset_s"}),
    "odometry-gyro-deg": ({"imu.gyro_scale": None}, "jackal", "imu.gyro_units", "refuse", {"imu.gyro_scale"}),
    "odometry-parent-twist": ({"wheels.field": None}, "jackal", "wheels.field", "refuse", {"wheels.field"}),
    "odometry-mirrored": ({"wheels.mirror": None}, "jackal", "wheels.sides", "refuse", {"wheels.mirror"}),
    "odometry-twist-lag": ({"wheels.field": None}, "jackal", "wheels.field", "refuse", {"wheels.field"}),
    "urdf": (
        {"wheels.radius": None},
        "turtlebot3_burger",
        "robot.urdf",
        "refuse",
        {"robot.wheel_radius", "robot.track"},
    ),
}


@pytest.fixture(scope="module")
def defect_bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("defects")
    return {
        name: make_example_bag(root / name, "mcap", DURATION, seed=7, quirks=DEFECTS[name][0])
        for name in (*CASES, "noisy-accel")
    }


def _robot_data(name: str) -> dict:
    from odomlearn import deploy

    data = yaml.safe_load(Path(deploy.path("robots", f"{name}.yaml")).read_text())
    data.pop("ekf", None)  # relative to deploy/robots/: not needed to import
    return data


def _user_map(true_map: dict, wrong: dict) -> dict:
    """The true map with the defect's key left out (None) or set wrong."""
    tm = {k: (dict(v) if isinstance(v, dict) else v) for k, v in true_map.items()}
    for key, value in wrong.items():
        section, name = key.split(".")
        if value is None:
            tm[section].pop(name, None)
        else:
            tm[section][name] = value
    return tm


class _Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


def run_import(capsys, tmp_path, bag, tm: dict | None, robot: dict | None, tag: str) -> tuple[int, list[str], str, str]:
    """odomlearn import as a user runs it: (exit code, the CHECK warnings and the error line, every log
    line, stdout: the proposal when no map is given)."""
    args = [str(bag), "-o", str(tmp_path / f"{tag}.mcap")]
    if tm is not None:
        (tmp_path / f"{tag}.map.yaml").write_text(yaml.safe_dump(tm))
        args += ["--topic-map", str(tmp_path / f"{tag}.map.yaml")]
    if robot is not None:
        (tmp_path / f"{tag}.robot.yaml").write_text(yaml.safe_dump(robot))  # a new file: load_robot caches paths
        args += ["--robot-description", str(tmp_path / f"{tag}.robot.yaml")]
    handler = _Lines()
    root = logging.getLogger()
    level = root.level
    root.addHandler(handler)
    root.setLevel(logging.INFO)  # the info lines say what was measured and which field was used
    try:
        code = bag_import.main(args)
    finally:
        root.removeHandler(handler)
        root.setLevel(level)
    cap = capsys.readouterr()
    err = [line for line in cap.err.splitlines() if line.startswith("odomlearn import: error:")]
    printed = [line for line in handler.lines if "CHECK" in line] + err
    return code, printed, "\n".join(handler.lines) + cap.err, cap.out


@pytest.mark.parametrize("defect", list(CASES))
def test_every_printed_fix_applied_makes_the_import_pass(defect, defect_bags, tmp_path, capsys):
    ex = defect_bags[defect]
    wrong, robot_name, what, level, keys = CASES[defect]
    tm, rd = _user_map(ex.topic_map, wrong), _robot_data(robot_name)
    code, printed, _, _ = run_import(capsys, tmp_path, ex.path, tm, rd, "before")
    fixes_printed = [f for f in (fixes.parse(line) for line in printed) if f]
    assert (code == 2) == (level == "refuse"), printed
    named = [line for line in printed if MARKERS[defect] in line]  # the diagnosis names this defect's cause
    assert named and ("error:" in named[-1] if level == "refuse" else "CHECK" in named[0]), printed
    if level == "refuse":
        assert len([line for line in printed if "error:" in line]) == 1  # one line, with its fix
        assert f"{what}" and "fix: " in named[-1]
    assert fixes_printed, printed
    assert keys <= set().union(*fixes_printed), (keys, fixes_printed)
    assert "wheels.radius" not in "\n".join(printed) or ex.topic_map["wheels"].get("type") != "odometry"
    for fix in fixes_printed:
        tm, rd = fixes.apply(tm, rd, fix)
    code2, printed2, log2, _ = run_import(capsys, tmp_path, ex.path, tm, rd, "after")
    assert code2 == 0, printed2  # passes the same checks
    _assert_gone(defect, printed2)  # and this finding is gone
    if defect == "imu-lag":  # the 150 ms measured, written, and measured again: less than 20 ms
        (lag_fix,) = [f for f in fixes_printed if "imu.time_offset_s" in f]
        assert lag_fix["imu.time_offset_s"] == pytest.approx(-0.15, abs=0.015)
        line = next(x for x in log2.splitlines() if "the IMU's stamps" in x)
        assert int(line.split(" by ")[1].split(" ms")[0]) < 20, line
    # What the wheel speeds fixed could not show before (the checks that need them had not run) may
    # print a fix of its own: applied as well, nothing is left.
    more = [f for f in (fixes.parse(line) for line in printed2) if f]
    if more:
        for fix in more:
            tm, rd = fixes.apply(tm, rd, fix)
        code2, printed2, _, _ = run_import(capsys, tmp_path, ex.path, tm, rd, "again")
        assert code2 == 0 and not [line for line in printed2 if fixes.parse(line)], printed2
    # The proposal takes the fix itself: the bag imports as it is (the URDF case: with its radius and track).
    code3, printed3, _, out = run_import(capsys, tmp_path, ex.path, None, rd if defect == "urdf" else None, "prop")
    assert code3 == 0, printed3
    proposed = yaml.safe_load(out.split("\nwrote ")[0])
    if defect in MIRROR_IMAGE:
        # The proposal measures the IMU mount against the wheels before any check runs: it takes the
        # mirrored odometry as right and mirrors the IMU (accel_scale −1) and the labels to it, a
        # consistent mirror image of the drive that imports (docs/bags.md, Limits).
        assert proposed["imu"]["accel_scale"] == -1.0 and "mirror" not in proposed["wheels"], out
        return
    for key in keys - {"robot.wheel_radius", "robot.track", "imu.time_offset_s"}:
        section, name = key.split(".")
        assert name in proposed[section], (key, out)


# Defects whose proposal is the drive's mirror image rather than the fix (both import).
MIRROR_IMAGE = {"odometry-mirrored"}

# What each defect's finding says, in the words no passing import may print again (as a CHECK or an error).
MARKERS = {
    "gyro-deg": "deg/s",
    "joint-velocity": "velocity is not",
    "optical-labels": "is not the topic map's",
    "imu-lag": "stamps lag the wheels",
    "odometry-gyro-deg": "deg/s",
    "odometry-parent-twist": "parent frame",
    "odometry-mirrored": "turn against the gyro",
    "odometry-twist-lag": "lags its own pose",
    "urdf": "is not this robot's",
}


def _assert_gone(defect: str, printed: list[str]) -> None:
    assert not [line for line in printed if MARKERS[defect] in line], printed


def test_calibrate_applies_the_measured_offsets(defect_bags, tmp_path, capsys):
    """odomlearn calibrate writes the 150 ms IMU offset into its map, and its check afterwards measures ~0;
    the EKF file is beside the new robot description, where the description says it is."""
    from odomlearn.common.odometry.robot import load_robot

    ex = defect_bags["imu-lag"]
    out = tmp_path / "robot.yaml"
    code = calibrate.main([str(ex.path), "-o", str(out), "--topic-map-out", str(tmp_path / "map.yaml")])
    text = capsys.readouterr().out
    assert code == 0, text
    tm = yaml.safe_load((tmp_path / "map.yaml").read_text())
    assert tm["imu"]["time_offset_s"] == pytest.approx(-0.15, abs=0.015)
    after = text.split("checks with the calibration applied:")[1]
    line = next(x for x in after.splitlines() if "the IMU's stamps" in x)
    assert int(line.split(" by ")[1].split(" ms")[0]) < 20, line
    robot = load_robot(str(out))
    assert robot.ekf == "robot.ekf.json" and robot.ekf_path() == str(tmp_path / "robot.ekf.json")
    assert (tmp_path / "robot.ekf.json").is_file()


def test_noisy_accelerometer_proposes_no_label_scale(defect_bags, tmp_path, capsys):
    """Metric labels, an accelerometer 2 m/s² noisy: its speed scale is undetermined, so neither import
    nor calibrate proposes a label scale (the old estimate, the point value alone, wandered by ±30 %)."""
    ex = defect_bags["noisy-accel"]
    code, printed, log_text, _ = run_import(capsys, tmp_path, ex.path, ex.topic_map, None, "noisy")
    assert code == 0 and "labels.scale" not in "\n".join(printed), printed
    assert "cannot tell" in log_text or "the labels are metric" in log_text, log_text
    code = calibrate.main(
        [str(ex.path), "--topic-map", str(tmp_path / "noisy.map.yaml"), "-o", str(tmp_path / "r.yaml")]
    )
    text = capsys.readouterr().out
    assert code == 0, text
    assert "scale:" not in text.split("# --- topic map")[1].split("labels:")[1].split("fusion:")[0], text


def test_a_check_that_cannot_decide_refuses_nothing():
    """A robot that stands (sensor noise only) and one that drives straight without turning: every check
    that needs motion says it cannot decide, and none refuses."""
    rng = np.random.default_rng(0)
    n = 1500
    u = np.zeros((n, 8))
    u[:, 2:8] = rng.normal(0, 0.02, (n, 6))
    u[:, 4] += consistency.G
    label = np.zeros((n, 3))
    a = consistency.analyze(np.arange(n), u, label, np.ones(n, bool), default_robot())
    assert not a.refusals, a.lines()
    assert any("not enough" in line or "only" in line for line in a.lines()), a.lines()
    u[:, 0:2] = 0.3  # straight at 0.3 m/s, a gyro in deg/s cannot show without turning
    u[:, 7] *= 57.3
    label[:, 0] = np.arange(n) * 0.3 * 0.04
    a = consistency.analyze(np.arange(n), u, label, np.ones(n, bool), default_robot())
    assert not a.refusals, a.lines()


def test_urdf_gives_wheel_radius_track_signs_and_imu_mount():
    """The example bag's URDF (the Jackal's layout): radius from the wheel links' cylinders, track from
    the joints' y, each joint's sign from its axis, the IMU mount from the imu joint; entities refused."""
    import math

    from odomlearn.common.io.urdf import UrdfError, parse_urdf
    from odomlearn.common.odometry.rotations import rpy_matrix
    from odomlearn.common.sim.example_bag import Quirks, example_params, urdf_text

    q = Quirks(imu_rpy_deg=(10.0, -5.0, 30.0))
    m = parse_urdf(urdf_text(example_params(q), q))
    assert m.base == "base_link" and m.wheel_radius == pytest.approx(0.098)
    assert m.track == pytest.approx(0.37559, abs=1e-6)
    assert {(w.name, w.side, w.sign) for w in m.wheels} == {
        ("front_left_wheel_joint", "left", 1),
        ("rear_left_wheel_joint", "left", 1),
        ("front_right_wheel_joint", "right", -1),
        ("rear_right_wheel_joint", "right", -1),
    }
    R, frame = m.mount("imu_link")
    assert frame == "imu_link"
    np.testing.assert_allclose(R, rpy_matrix(*(math.radians(a) for a in q.imu_rpy_deg)), atol=1e-9)
    bomb = '<?xml version="1.0"?><!DOCTYPE r [<!ENTITY a "aaaa">]><robot name="x">&a;</robot>'
    with pytest.raises(UrdfError, match="DOCTYPE"):
        parse_urdf(bomb)
    with pytest.raises(UrdfError, match="not valid XML"):
        parse_urdf("<robot><link name='a'></robot>")


def test_fixes_round_trip_through_the_printed_line():
    fix = {
        "imu.rotation": {"rpy_deg": [180.0, -0.5, 95.9]},
        "imu.accel_scale": -1.0,
        "wheels.joints": [{"name": "a", "side": "left", "sign": 1}, {"name": "b", "side": "right", "sign": -1}],
        "robot.track": 0.37559,
    }
    line = f"x: something is off; fix: {fixes.render(fix)} (why) (physically inconsistent: refused)"
    assert fixes.parse(line) == fix
    assert fixes.parse("labels: ...; fix: check labels.topic, labels.extrinsic and labels.rotation") is None
    tm, rd = fixes.apply({"imu": {"topic": "/i"}}, {"name": "r", "track": 1.0}, fix)
    assert tm["imu"] == {"topic": "/i", "rotation": {"rpy_deg": [180.0, -0.5, 95.9]}, "accel_scale": -1.0}
    assert rd == {"name": "r", "track": 0.37559}


def test_calibrate_flags_implausible_values():
    """What calibrate would write is checked: a skid-steer multiplier of 5 (an effective track five
    times the wheel distance) is refused with its reason, 2.8 is warned about, 1.5 passes."""
    from odomlearn.common.io import calibration

    jackal = default_robot()
    for mult, level in ((5.0, "refuse"), (2.8, "warn"), (1.5, None)):
        found = calibration.implausible(jackal.model_copy(update={"wheel_separation_multiplier": mult}), None)
        assert [lv for lv, _ in found] == ([level] if level else []), found
        if level:
            assert "wheel_separation_multiplier" in found[0][1] and "skid-steer" in found[0][1]

"""Each diagnosis names the cause the data support, and every fix it prints works when applied.

For each defect a real recording had — a gyro in deg/s; a JointState velocity field 0.007× the rate
of its positions (a TurtleBot3's); labels that are a camera optical frame's poses; IMU stamps 150 ms
late; a robot whose wheels are only its controller's nav_msgs/Odometry, with a deg/s gyro; another
robot's description for a bag that has its URDF — an example bag with exactly that defect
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

    data = yaml.safe_load(open(deploy.path("robots", f"{name}.yaml")).read())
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
    if level == "refuse":
        assert len([line for line in printed if "error:" in line]) == 1  # one line, with its fix
    assert fixes_printed, printed
    assert keys <= set().union(*fixes_printed), (keys, fixes_printed)
    assert "wheels.radius" not in "\n".join(printed) or ex.topic_map["wheels"].get("type") != "odometry"
    for fix in fixes_printed:
        tm, rd = fixes.apply(tm, rd, fix)
    code2, printed2, log2, _ = run_import(capsys, tmp_path, ex.path, tm, rd, "after")
    assert code2 == 0, printed2
    assert not [line for line in printed2 if fixes.parse(line)], printed2  # nothing left to fix
    _assert_gone(what, log2)
    # The proposal takes the fix itself: the bag imports as it is (the URDF case: with its radius and track).
    code3, printed3, _, out = run_import(capsys, tmp_path, ex.path, None, rd if defect == "urdf" else None, "prop")
    assert code3 == 0, printed3
    proposed = yaml.safe_load(out.split("\nwrote ")[0])
    for key in keys - {"robot.wheel_radius", "robot.track", "imu.time_offset_s"}:
        section, name = key.split(".")
        assert name in proposed[section], (key, out)


def _assert_gone(what: str, log_text: str) -> None:
    """The re-import's log has the finding only as an info line (or not at all)."""
    markers = {
        "imu.gyro_units": "deg/s",
        "wheels.field": "velocity is not",
        "labels.frame": "is not the topic map's",
        "imu.time_offset": "stamps lag the wheels by 1",  # 100–199 ms
        "robot.urdf": "is not this robot's",
    }
    assert markers[what] not in log_text, log_text


def test_time_offset_applied_measures_zero(defect_bags, tmp_path, capsys):
    """IMU stamps 150 ms late: the printed offset, applied, leaves less than 20 ms (measured again)."""
    ex = defect_bags["imu-lag"]
    tm = _user_map(ex.topic_map, {"imu.time_offset_s": None})
    _, printed, _, _ = run_import(capsys, tmp_path, ex.path, tm, None, "lag")
    (fix,) = [f for f in (fixes.parse(line) for line in printed) if f]
    assert fix["imu.time_offset_s"] == pytest.approx(-0.15, abs=0.015)
    tm, _ = fixes.apply(tm, None, fix)
    _, printed, log_text, _ = run_import(capsys, tmp_path, ex.path, tm, None, "lag2")
    line = next(x for x in log_text.splitlines() if "the IMU's stamps" in x)
    assert int(line.split(" by ")[1].split(" ms")[0]) < 20, line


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

"""`odomlearn calibrate SOURCE`: estimate a robot description and a topic map from the robot's data.

    odomlearn calibrate BAG [--topic-map MAP] -o robot.yaml --topic-map-out map.yaml
    odomlearn calibrate fused.mcap -o robot.yaml             # a fused MCAP (odomlearn import/record)
    odomlearn calibrate ros2 --duration 120 -o robot.yaml     # live ROS 2 topics (rmw_zenoh)

Drive the robot for a few minutes with turns both ways, accelerations and stops (and the labels
running). The estimates (common/io/calibration.py): IMU mount and accelerometer convention, the
effective track, the wheel-speed and label scales, the IMU's and the labels' time offsets. The data
is fused again with the result and checked: what remains is printed. Without -o/--topic-map-out
the YAML is printed. Errors end with one line on stderr and exit code 2. See docs/ros2.md.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
from pathlib import Path

from odomlearn.common.io import calibration
from odomlearn.common.io.bags import BagError, open_bag, propose
from odomlearn.common.io.topic_map import TopicMap, load_topic_map
from odomlearn.common.odometry.robot import RobotDescription
from odomlearn.common.runtime import cli

log = logging.getLogger("odomlearn.calibrate")
MAX_PASSES = 3


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser("odomlearn calibrate", __doc__.splitlines()[0])  # the Zenoh flags are for SOURCE ros2
    p.add_argument("source", help="bag (folder, .bag, .mcap, .db3), fused MCAP file, or 'ros2' for live topics")
    p.add_argument("--topic-map", metavar="FILE", help="start from this topic map (default: the proposal)")
    p.add_argument("-o", "--output", metavar="FILE", help="write the calibrated robot description (YAML)")
    p.add_argument("--topic-map-out", metavar="FILE", help="write the calibrated topic map (YAML)")
    p.add_argument("--name", help="name of the calibrated robot (default: <description>_calibrated)")
    p.add_argument(
        "--force", action="store_true", help="write even values the plausibility checks refuse (they are still printed)"
    )
    cli.add_robot_description(p)
    g = p.add_argument_group("live ROS 2 (SOURCE ros2)")
    g.add_argument("--duration", type=float, default=120.0, help="seconds of data to capture")
    from odomlearn.common.ros2.cli import add_ros2_input_args

    add_ros2_input_args(g)
    return p


def main(argv: list[str] | None = None) -> int:
    args = cli.parse_args(build_parser(), argv)
    try:
        return run(args, cli.robot_from(args))
    except BagError as exc:
        print(f"odomlearn calibrate: error: {exc}", file=sys.stderr)
        return 2


def _emit(text: str, path: str | None, what: str, flag: str) -> None:
    """Write one result file, or print it to stdout with a header saying how to use it."""
    if path:
        Path(path).write_text(text)
        print(f"wrote {path} ({what}: use {flag} {path})")
    else:
        print(f"\n# --- {what} (save it and pass {flag} FILE)\n" + text)


def run(args, robot: RobotDescription) -> int:
    if args.source == "ros2":
        from odomlearn.common.ros2.source import capture_from_args

        with capture_from_args(args, args.duration) as bag:
            cal = calibrate_bag(bag, args.topic_map, robot, args.name)
    elif _is_fused_mcap(args.source):
        cal = calibrate_fused_file(args.source, robot, args.name)
    else:
        with open_bag(args.source) as bag:
            cal = calibrate_bag(bag, args.topic_map, robot, args.name)
    report(cal, args)
    return 0


def _is_fused_mcap(path: str) -> bool:
    from odomlearn.common.io.fused import FUSED_TOPIC

    p = Path(path)
    if p.suffix != ".mcap" or not p.is_file() or (p.parent / "metadata.yaml").exists():
        return False
    try:
        with open_bag(p) as bag:
            return FUSED_TOPIC in bag.topics
    except BagError:
        return False


def calibrate_bag(bag, topic_map: str | None, robot: RobotDescription, name: str | None) -> calibration.Calibration:
    """Import with the map (or the proposal), analyse, correct the map, repeat until it holds still;
    then the robot description from the final analysis, and a verifying import with both. A
    recording's URDF (/robot_description, /tf_static) gives the wheel radius and track first."""
    if topic_map:
        tm = load_topic_map(topic_map)
    else:
        prop = propose(bag, robot)
        if prop.blocking or not prop.complete:
            raise BagError("no topic map given and the proposal is incomplete: " + "; ".join(prop.blocking[:3]))
        tm = prop.topic_map()
        log.info("no --topic-map: starting from the proposed map")
    first: tuple[calibration.consistency.Analysis, TopicMap] | None = None
    given, geometry = robot, list[str]()
    for i in range(MAX_PASSES):
        fused, stats = _import(bag, tm, robot)
        if i == 0:
            robot, geometry = calibration.with_urdf_geometry(robot, stats.robot_model)
            for line in geometry:
                log.info("robot geometry: %s", line)
            if geometry:
                fused, stats = _import(bag, tm, robot)
        a = calibration.analyze_fused(fused, robot, tm, stats)
        first = first or (a, tm)
        hard = [f for f in a.refusals if not calibration.fixable(f)]
        if hard:
            raise BagError(f"{hard[0].message} (cannot be calibrated away)")
        new_tm = calibration.corrected_map(tm, robot, a)
        log.info("pass %d: %d findings, %d refused", i + 1, len(a.findings), len(a.refusals))
        if not a.refusals and _converged(tm, new_tm, robot):
            break
        tm = new_tm
    if a.refusals:
        raise BagError(f"{a.refusals[0].message} (still inconsistent after {MAX_PASSES} passes)")
    new_robot = calibration.corrected_robot(robot, a, name, tm)
    final_tm = calibration.corrected_map(tm, robot, a)
    fused, stats = _import(bag, final_tm, new_robot)
    after = calibration.analyze_fused(fused, new_robot, final_tm, stats)
    assert first is not None  # MAX_PASSES ≥ 1
    cal = calibration.Calibration(new_robot, final_tm, first[0], after, source=bag.describe())
    cal.rows = calibration.rows(given, new_robot, first[1], final_tm, a)
    cal.notes = geometry
    return cal


def _import(bag, tm: TopicMap, robot: RobotDescription):
    """A bag object already open (a file bag or a live capture): read, fuse, no checks."""
    from odomlearn.common.io.bags import read_streams
    from odomlearn.common.io.fusion import FusionError, fuse

    streams, stats = read_streams(bag, tm, robot)
    try:
        fused = fuse(streams, tm.fusion_config())
    except FusionError as exc:
        raise BagError(f"{bag.path}: {exc}") from None
    if len(fused) < 250:
        raise BagError(f"{bag.path}: only {len(fused)} fused samples: drive for a few minutes to calibrate")
    return fused, stats


def _converged(tm: TopicMap, new: TopicMap, robot: RobotDescription) -> bool:
    import numpy as np

    R0 = (tm.imu.rotation or robot.imu_mount).matrix()
    R1 = (new.imu.rotation or robot.imu_mount).matrix()
    angle = float(np.degrees(np.arccos(np.clip((np.trace(R0.T @ R1) - 1) / 2, -1, 1))))
    off = abs(tm.imu.time_offset_s - new.imu.time_offset_s)
    if (tm.imu.gyro_scale, tm.wheels.field, tm.wheels.joints, tm.wheels.mirror) != (
        new.imu.gyro_scale,
        new.wheels.field,
        new.wheels.joints,
        new.wheels.mirror,
    ):
        return False
    if tm.labels is not None and new.labels is not None and tm.labels.rotation != new.labels.rotation:
        return False
    if tm.labels is not None and new.labels is not None:
        off = max(off, abs(tm.labels.time_offset_s - new.labels.time_offset_s))
        if abs(new.labels.scale / tm.labels.scale - 1) > 0.01:
            return False
    return angle < 0.5 and off < 0.005 and tm.imu.accel_scale == new.imu.accel_scale


def calibrate_fused_file(path: str, robot: RobotDescription, name: str | None) -> calibration.Calibration:
    """A fused MCAP: wheel scale, track and a mount correction relative to its base frame (its IMU
    rotation is unknown, so no topic map)."""
    from odomlearn.common.io.fused import read_fused, to_arrays

    try:
        arr = to_arrays(read_fused(path))
    except (OSError, ValueError) as exc:
        raise BagError(f"{path}: {exc}") from None
    a = calibration.analyze_fused(arr, robot, None)
    new_robot = calibration.corrected_robot(robot, a, name, None)
    cal = calibration.Calibration(new_robot, None, a, None, source=path)
    cal.rows = calibration.rows(robot, new_robot, None, None, a)
    return cal


def report(cal: calibration.Calibration, args) -> None:
    source = cal.source or args.source
    print(f"calibrated from {source}:")
    for line in cal.notes:
        print(f"  robot geometry: {line}")
    print(cal.table())
    findings = cal.after.findings if cal.after is not None else cal.before.findings
    print("checks with the calibration applied:" if cal.after is not None else "checks:")
    for f in findings:
        print(f"  {f.level}: {f.message}")
    problems = calibration.implausible(cal.robot, cal.topic_map)
    for level, line in problems:
        print(f"  {'refuse' if level == 'refuse' else 'warn'}: plausibility: {line}")
    refused = [line for level, line in problems if level == "refuse"]
    if refused and not getattr(args, "force", False):
        raise BagError(f"refusing to write an implausible calibration: {refused[0]} (--force writes it anyway)")
    ekf, copy_to = calibration.ekf_reference(cal.robot, args.output)
    if copy_to is not None:
        src = cal.robot.ekf_path()
        assert src is not None
        shutil.copyfile(src, copy_to)
        print(f"wrote {copy_to} (the EKF noise of {Path(src).name}, beside the robot description)")
    elif cal.robot.ekf is not None and ekf is None:
        log.warning("the EKF noise file %s does not exist: the calibrated description has none", cal.robot.ekf_path())
    _emit(
        calibration.robot_yaml(cal.robot, source, ekf),
        args.output,
        f"robot description {cal.robot.name}",
        "--robot-description",
    )
    if cal.topic_map is not None:
        _emit(calibration.topic_map_yaml(cal.topic_map, source), args.topic_map_out, "topic map", "--topic-map")
    if any(f.level == "refuse" for f in findings):
        log.error("the calibrated data still fails a check: see above")


if __name__ == "__main__":
    raise SystemExit(main())

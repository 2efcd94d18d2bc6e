"""`odomlearn tune-ekf`: tune the EKF baseline's noise on training data only, write a JSON file.

By default the training data is the simulator's random teleoperation (a seed distinct from every
test and demo seed) with the robot description's calibration; the result is the EKF file the
description names, unless that is a file shipped with the package (deploy/robots/jackal.ekf.json
for the Jackal): then it is written beside, in the current directory, and the shipped one stays as
it is (-o names that file to replace it on purpose).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from pathlib import Path

from odomlearn import deploy
from odomlearn.common.odometry.ekf import tune_ekf
from odomlearn.common.odometry.gyro_bias import GyroBiasConfig, estimate_bias
from odomlearn.common.odometry.robot import RobotDescription
from odomlearn.common.runtime import cli

log = logging.getLogger("odomlearn.tune_ekf")
TRAINING_SEED = 1000  # never used by a test sequence or the demo


def build_parser() -> argparse.ArgumentParser:
    p = cli.tool_parser("odomlearn tune-ekf", __doc__.splitlines()[0])
    p.add_argument(
        "-o",
        "--output",
        default=None,
        help="JSON file to write (default: the robot description's EKF file; for a shipped description, "
        "a file of that name in the current directory)",
    )
    p.add_argument("--duration", type=float, default=1800.0, help="seconds of simulated teleoperation")
    p.add_argument("--seed", type=int, default=TRAINING_SEED, help="simulator seed of the training drive")
    cli.add_robot_description(p)
    return p


def is_shipped(path: str) -> bool:
    """A file installed with the package (deploy/): a default never writes over one."""
    return Path(path).resolve().is_relative_to(Path(deploy.path()).resolve())


def default_output(robot: RobotDescription) -> str:
    """The EKF file the robot description names, or, when that is shipped with the package, the same
    name in the current directory."""
    named = robot.ekf_path()
    if named is None:
        cli.fail(f"robot description {robot.name} names no EKF file: give -o FILE")
    if not is_shipped(named):
        return named
    beside = os.path.basename(named)
    log.info(
        "%s is shipped with odomlearn: writing %s here instead (-o %s replaces the shipped one); a robot "
        "description of your own uses it with ekf: %s",
        named,
        beside,
        named,
        beside,
    )
    return beside


def tune_to_dict(u, labels, valid, robot: RobotDescription, source: dict) -> dict:
    """Tune on the samples as the inference service feeds its EKF: wz minus the shared gyro-bias
    estimate (common/odometry/gyro_bias.py; standstill and VIO heading, labels being training data)."""
    track = estimate_bias(u, labels[:, 2], valid, cfg=GyroBiasConfig())
    noise, report = tune_ekf(track.compensated(u), labels, valid, track_eff=robot.track_eff, gyro_bias=0.0)
    return {
        "noise": noise.to_dict(),
        "gyro_bias": 0.0,
        "inputs": "bias_compensated",
        "robot": robot.name,
        "source": source,
        "tuning": {k: report[k] for k in ("default_score", "best_score", "n_windows", "seconds") if k in report},
    }


def main(argv: list[str] | None = None) -> int:
    args = cli.parse_args(build_parser(), argv)
    robot = cli.robot_from(args)
    output = args.output or default_output(robot)
    from odomlearn.common.sim.simulator import SIMULATOR_VERSION, JackalParams, simulate

    t0 = time.monotonic()
    trace = simulate("teleop", args.duration, seed=args.seed, params=JackalParams(robot=robot))
    log.info("simulated %d samples in %.1f s; tuning", len(trace.t), time.monotonic() - t0)
    out = tune_to_dict(
        trace.u,
        trace.label,
        trace.label_valid,
        robot,
        {
            "kind": "simulator",
            "profile": "teleop",
            "seed": args.seed,
            "duration_s": args.duration,
            "simulator_version": SIMULATOR_VERSION,
        },
    )
    with open(output, "w") as f:
        json.dump(out, f, indent=2)
        f.write("\n")
    log.info(
        "wrote %s (score %.4f → %.4f)",
        output,
        out["tuning"].get("default_score", float("nan")),
        out["tuning"].get("best_score", float("nan")),
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

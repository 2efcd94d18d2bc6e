"""`odomlearn <command>`: one entry point for every service and tool.

Each command is a module with a ``main(argv)``; this only dispatches, so `odomlearn trainer ...`
and `python -m odomlearn.services.trainer ...` are the same program.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "router": ("odomlearn.services.router.node", "run a Zenoh router (Python session in router mode)"),
    "bridge": ("odomlearn.services.sensor_bridge.node", "publish fused samples (simulated Jackal by default)"),
    "trainer": ("odomlearn.services.trainer.node", "train the model online, publish weight snapshots"),
    "inference": ("odomlearn.services.inference.node", "publish corrected odometry and the wheel/EKF baselines"),
    "metrics": ("odomlearn.services.metrics.node", "rolling Segment Error and m-ATE against VIO"),
    "up": ("odomlearn.tools.launcher", "run router + four services under supervisor until interrupted"),
    "demo": ("odomlearn.tools.launcher", "30 simulated minutes, accelerated, then print the metrics table"),
    "tune-ekf": ("odomlearn.tools.tune_ekf", "tune the EKF baseline's noise on simulated training data"),
    "eval": ("odomlearn.tools.evaluation.cli", "reproduce the paper's Table 1 and figures offline (report folder)"),
    "import": ("odomlearn.tools.bag_import", "convert a ROS 1/ROS 2 bag to a fused 25 Hz MCAP stream"),
    "record": ("odomlearn.services.recorder.node", "record the Zenoh streams to MCAP (ROS 2 nav_msgs/Odometry)"),
    "export": ("odomlearn.tools.export", "export trajectories in TUM format for evo"),
    "keygen": ("odomlearn.tools.keygen", "make the Ed25519 key pair that signs weight snapshots"),
    "view": ("odomlearn.tools.view", "live view in rerun: paths, covariance, outages, errors, service health"),
    "status": ("odomlearn.tools.status", "alive services, counters, shed, gaps, snapshot, latency (one robot or all)"),
    "calibrate": (
        "odomlearn.tools.calibrate",
        "estimate a robot description and topic map from a bag or live ROS 2 data",
    ),
}
ALIASES = {"sensor_bridge": "bridge", "sensor-bridge": "bridge"}
#: The import names of requirements/full.txt, which the robot install (requirements/robot.txt) leaves out.
FULL_ONLY = frozenset({"torch", "supervisor", "matplotlib", "tqdm", "rerun", "foxglove"})


def usage() -> str:
    width = max(map(len, COMMANDS))
    lines = [
        "usage: odomlearn <command> [options]   (odomlearn <command> --help for its options)",
        "",
        "Online learning of wheel-inertial odometry correction over Zenoh.",
        "",
        "commands:",
    ]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "Every networked command takes --connect/--listen/--config FILE (zenoh), --robot NAME, --prefix."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    name = ALIASES.get(argv[0], argv[0])
    if name not in COMMANDS:
        print(f"odomlearn: unknown command {argv[0]!r}\n\n{usage()}", file=sys.stderr)
        return 2
    prog = f"odomlearn {name}"
    try:
        module = importlib.import_module(COMMANDS[name][0])
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] not in FULL_ONLY:
            raise
        print(
            f"{prog}: error: needs {exc.name}, which this install lacks: the robot install (requirements/robot.txt) "
            "has no torch, supervisor, matplotlib, tqdm, rerun-sdk or foxglove-sdk; run it where everything is "
            "installed: pip install odomlearn (from a checkout: pip install ., or make test's .venv)",
            file=sys.stderr,
        )
        return 2
    try:
        if name in ("up", "demo"):
            return module.main(argv[1:], command=name)
        return module.main(argv[1:])
    except SystemExit as exc:
        if not isinstance(exc.code, str):
            raise
        # A one-line error raised as SystemExit("...") says it as every command does, with exit status 2.
        message = exc.code.removeprefix(f"{prog}: ").removeprefix("error: ")
        print(f"{prog}: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())

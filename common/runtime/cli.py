"""The argparse pieces and the logging set-up every command shares, so `odomlearn X --help` and
`python -m odomlearn.services.X --help` agree and every program logs the same way."""

from __future__ import annotations

import argparse
import logging
import os
import sys

from odomlearn.common.odometry.robot import DEFAULT_ROBOT_DESCRIPTION, RobotDescription, RobotError, load_robot
from odomlearn.common.runtime import zconf

log = logging.getLogger(__name__)
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


def tool_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """A command's parser with --log-level (env ODOMLEARN_LOG); offline tools start from this."""
    p = argparse.ArgumentParser(
        prog=prog, description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument(
        "--log-level",
        default=os.environ.get("ODOMLEARN_LOG", "INFO"),
        choices=LOG_LEVELS,
        help="logging level (env ODOMLEARN_LOG)",
    )
    return p


def parser(prog: str, description: str, default_mode: str = "client") -> argparse.ArgumentParser:
    """A networked command's parser: tool_parser() plus the Zenoh flags and --robot/--prefix."""
    p = tool_parser(prog, description)
    zconf.add_common_args(p, default_mode=default_mode)
    return p


def parse_args(p: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """Parses argv and sets up logging at its --log-level: the first thing every main() does."""
    args = p.parse_args(argv)
    setup_logging(args.log_level)
    return args


def setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(
        level=getattr(logging, level, logging.INFO), format="%(asctime)s %(levelname)-7s %(name)s: %(message)s"
    )
    try:  # zenoh's own Rust log goes through RUST_LOG; keep it quiet unless asked.
        import zenoh

        zenoh.init_log_from_env_or("error")
    except Exception:  # already initialised
        pass


def add_robot_description(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--robot-description",
        metavar="NAME|FILE",
        default=os.environ.get("ODOMLEARN_ROBOT_DESCRIPTION", DEFAULT_ROBOT_DESCRIPTION),
        help="robot geometry and stock calibration: a deploy/robots name or a YAML file "
        "(env ODOMLEARN_ROBOT_DESCRIPTION)",
    )


def robot_from(args: argparse.Namespace) -> RobotDescription:
    """The --robot-description of a command, or exit 2 with one line saying what is wrong."""
    try:
        robot = load_robot(args.robot_description)
    except RobotError as exc:
        raise SystemExit(f"error: {exc}") from None
    log.info(
        "robot description %s (%s): effective track %.4f m, wheel radius %.4f m",
        robot.name,
        robot.path,
        robot.track_eff,
        robot.wheel_radius,
    )
    return robot


def add_stream_key(p: argparse.ArgumentParser) -> None:
    from odomlearn.common.wire.streamkey import ENV_STREAM_KEY

    p.add_argument(
        "--stream-key",
        metavar="FILE",
        default=os.environ.get(ENV_STREAM_KEY),
        help="the run's stream key (32 random bytes, hex, mode 0600): every sample and odometry is sent with "
        "its MAC and accepted only with a valid one (`odomlearn up`/`demo` make one per run; "
        f"`odomlearn keygen --stream -o DIR` for services started by hand; env {ENV_STREAM_KEY})",
    )


def stream_key_from(args: argparse.Namespace, prog: str):
    """The --stream-key of a command (a StreamKey), None without one (logged: what that leaves open), or
    exit 2 with one line if the file cannot be used."""
    from odomlearn.common.wire.signing import KeyFileError
    from odomlearn.common.wire.streamkey import StreamKey

    if not args.stream_key:
        log.warning(
            "no stream key: samples and odometry are neither sent with nor checked for a MAC, so any client "
            "of the router can feed this service (fine on a loopback router of your own; docs/reliability.md)"
        )
        return None
    try:
        key = StreamKey.from_file(args.stream_key)
    except KeyFileError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    log.info("stream key %s: samples and odometry carry and need a MAC", args.stream_key)
    return key

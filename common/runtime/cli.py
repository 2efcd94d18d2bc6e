"""The argparse pieces and the logging set-up every command shares, so `odomlearn X --help` and
`python -m odomlearn.services.X --help` agree and every program logs the same way."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import re
import socket
import sys
from typing import NoReturn

import zenoh

from odomlearn.common.odometry.robot import DEFAULT_ROBOT_DESCRIPTION, RobotDescription, RobotError, load_robot
from odomlearn.common.runtime import zconf

log = logging.getLogger(__name__)
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
_SAYS_DEFAULT = re.compile(r"\bdefault\b", re.IGNORECASE)
#: The program name of the running command (set by parse_args), for fail()'s one line.
_prog = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else "odomlearn"


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """`--help` with each default said once: "(default: X)" is added only where the help text does not
    already say its default, and only for a default worth reading (not None, False, "" or [])."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if _SAYS_DEFAULT.search(text) or action.default in (None, False, "", [], argparse.SUPPRESS):
            return text
        return super()._get_help_string(action)


def fail(message: str) -> NoReturn:
    """A user error: one line on stderr naming the cause and the fix (``<prog>: error: ...``, as
    argparse says it), exit status 2, no traceback."""
    print(f"{_prog}: error: {message}", file=sys.stderr, flush=True)
    raise SystemExit(2)


def tool_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """A command's parser with --log-level (env ODOMLEARN_LOG); offline tools start from this."""
    p = argparse.ArgumentParser(prog=prog, description=description, formatter_class=HelpFormatter)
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


def parse_args(p: argparse.ArgumentParser, argv: list[str] | None, zenoh_log: str = "error") -> argparse.Namespace:
    """Parses argv and sets up logging at its --log-level: the first thing every main() does.
    zenoh_log: the level of zenoh's own Rust log (RUST_LOG overrides it); "off" for a command that
    says in its own words what a failed connection means (connect())."""
    global _prog
    _prog = p.prog
    args = p.parse_args(argv)
    setup_logging(args.log_level, zenoh_log)
    return args


def setup_logging(level: str = "INFO", zenoh_log: str = "error") -> None:
    logging.basicConfig(
        level=getattr(logging, level, logging.INFO), format="%(asctime)s %(levelname)-7s %(name)s: %(message)s"
    )
    # zenoh's own Rust log goes through RUST_LOG; keep it quiet unless asked (raises once initialised).
    with contextlib.suppress(Exception):
        zenoh.init_log_from_env_or(zenoh_log)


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
        fail(str(exc))
    log.info(
        "robot description %s (%s): effective track %.4f m, wheel radius %.4f m",
        robot.name,
        robot.path,
        robot.track_eff,
        robot.wheel_radius,
    )
    return robot


def _listening(endpoint: str, timeout: float = 1.0) -> bool | None:
    """Whether something accepts TCP connections at a tcp/ or tls/ endpoint (None: cannot tell)."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.split("#", 1)[0].rpartition(":")
    if proto not in ("tcp", "tls") or not port.isdigit():
        return None
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            return True
    except OSError:
        return False


def connect_error(conf: zenoh.Config) -> str:
    """What a refused client session means, for fail(): nothing listens at the endpoint, or a router
    does and refused this client (its credentials or its TLS certificates)."""
    try:
        endpoints = [str(e) for e in json.loads(conf.get_json("connect/endpoints")) or []]
    except (zenoh.ZError, ValueError):
        endpoints = []
    where = ", ".join(endpoints) or "(no endpoint)"
    listening = [e for e in endpoints if _listening(e)]
    if not listening:
        return f"no router at {where}: start one (odomlearn up), or give its address with --connect ENDPOINT"
    user = os.environ.get("ODOMLEARN_ZENOH_USER")
    creds = (
        f"user {user!r}: is the password right?"
        if user
        else "a router of `odomlearn up --secure` needs ODOMLEARN_ZENOH_USER=viewer and ODOMLEARN_ZENOH_PASSWORD "
        "from RUN_DIR/credentials"
    )
    if any(e.startswith("tls/") for e in listening):
        why = (
            "over TLS it needs --config with the CA that signed its certificate and, for mutual TLS, a client "
            "certificate (odomlearn keygen --tls writes both and the configs)" + (f"; or {creds}" if user else "")
        )
    else:
        why = creds
    return f"the router at {', '.join(listening)} refused this client: {why}"


def connect(conf: zenoh.Config) -> zenoh.Session:
    """zenoh.open for a command that needs its router now (status, tools): a refused session is one line
    naming the cause and the fix (fail(), exit 2), not zenoh's traceback."""
    try:
        return zenoh.open(conf)
    except zenoh.ZError:
        fail(connect_error(conf))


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


NO_STREAM_KEY = (
    "no stream key: samples and odometry are neither sent with nor checked for a MAC, so any client "
    "of the router can feed this service (fine on a loopback router of your own; docs/reliability.md)"
)


def stream_key_from(args: argparse.Namespace, prog: str, warn: bool = True):
    """The --stream-key of a command (a StreamKey), None without one (logged, unless warn is False:
    what that leaves open, NO_STREAM_KEY), or exit 2 with one line if the file cannot be used."""
    from odomlearn.common.wire.signing import KeyFileError
    from odomlearn.common.wire.streamkey import StreamKey

    if not args.stream_key:
        if warn:
            log.warning(NO_STREAM_KEY)
        return None
    try:
        key = StreamKey.from_file(args.stream_key)
    except KeyFileError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    log.info("stream key %s: samples and odometry carry and need a MAC", args.stream_key)
    return key

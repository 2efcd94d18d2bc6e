"""Command-line flags → zenoh.Config, shared by every odomlearn command (zenoh-python examples style)."""

from __future__ import annotations

import argparse
import json
import os

import zenoh

from odomlearn.common.wire.keys import DEFAULT_PREFIX, DEFAULT_ROBOT, Keys

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def add_common_args(parser: argparse.ArgumentParser, default_mode: str = "client") -> None:
    g = parser.add_argument_group("zenoh")
    g.add_argument(
        "--mode",
        "-m",
        choices=("client", "peer", "router"),
        default=default_mode,
        help=f"zenoh session mode (default: {default_mode})",
    )
    g.add_argument(
        "--connect",
        "-e",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"endpoint to connect to, repeatable (default for clients: {DEFAULT_ENDPOINT})",
    )
    g.add_argument(
        "--listen",
        "-l",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint to listen on, repeatable (default for routers: " + DEFAULT_ENDPOINT + ")",
    )
    g.add_argument(
        "--config",
        "-c",
        default=os.environ.get("ODOMLEARN_ZENOH_CONFIG"),
        metavar="FILE",
        help="zenoh JSON5 config file; flags override it (env ODOMLEARN_ZENOH_CONFIG)",
    )
    g = parser.add_argument_group("odomlearn")
    g.add_argument(
        "--robot",
        default=os.environ.get("ODOMLEARN_ROBOT", DEFAULT_ROBOT),
        help=f"robot name in every key (default: {DEFAULT_ROBOT}, env ODOMLEARN_ROBOT)",
    )
    g.add_argument(
        "--prefix",
        default=os.environ.get("ODOMLEARN_PREFIX", DEFAULT_PREFIX),
        help=f"key prefix (default: {DEFAULT_PREFIX})",
    )


def config(
    mode: str = "client",
    *,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    file: str | None = None,
    wait_for_router: bool = True,
) -> zenoh.Config:
    """A zenoh.Config: every session of odomlearn (services, tools, tests, benchmarks) is built here.

    With a config file, only mode, endpoints and credentials are put on top of it; without one,
    clients default to tcp/127.0.0.1:7447 and routers listen there. wait_for_router=False: a client
    that tries its router once (and fails at once) instead of retrying forever.
    """
    conf = zenoh.Config.from_file(file) if file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if connect is None and mode == "client" and not file:
        connect = [DEFAULT_ENDPOINT]
    if listen is None and mode == "router" and not file:
        listen = [DEFAULT_ENDPOINT]
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    auth = {
        k: os.environ[v]
        for k, v in (
            ("user", "ODOMLEARN_ZENOH_USER"),
            ("password", "ODOMLEARN_ZENOH_PASSWORD"),
            ("dictionary_file", "ODOMLEARN_ZENOH_DICTIONARY"),
        )
        if os.environ.get(v)
    }
    if auth:  # secrets come from the environment, never from a file in the repo
        conf.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    if not file:
        # No multicast scouting: parallel test runs on one host must never find each other.
        conf.insert_json5("scouting/multicast/enabled", "false")
        if mode == "client" and wait_for_router:
            # Retry forever: a service may start before its router (else it fails within ~10 ms).
            conf.insert_json5("connect/timeout_ms", "-1")
            conf.insert_json5("connect/exit_on_failure", "false")
    if mode == "client" and not wait_for_router:
        # A tool that asks once (status) fails at once when refused, whatever the file says (the shipped
        # client configs retry forever, as a service should).
        conf.insert_json5("connect/timeout_ms", "0")
        conf.insert_json5("connect/exit_on_failure", "true")
    return conf


def make_config(args: argparse.Namespace) -> zenoh.Config:
    """config() from a command's --mode/--connect/--listen/--config flags."""
    return config(args.mode, connect=args.connect, listen=args.listen, file=args.config)


def keys_from(args: argparse.Namespace) -> Keys:
    return Keys(robot=args.robot, prefix=args.prefix)

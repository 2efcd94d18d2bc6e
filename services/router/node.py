"""`odomlearn router`: a zenoh session in router mode, kept open until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import logging
import time

import zenoh

from odomlearn.common.runtime import cli, zconf
from odomlearn.common.runtime.lifecycle import run_node

log = logging.getLogger("odomlearn.router")


class Router:
    """Nothing to do but exist: the session routes; run_node keeps it open."""

    def __init__(self, session: zenoh.Session, listen: str) -> None:
        log.info("router %s listening on %s", session.zid(), listen)

    def spin_once(self) -> None:
        time.sleep(0.2)  # idle; run_node checks for SIGINT/SIGTERM between spins

    def close(self) -> None:
        log.info("router stopped")


def build_parser() -> argparse.ArgumentParser:
    return cli.parser(
        "odomlearn router", "Run a Zenoh router (listens on tcp/127.0.0.1:7447 by default).", default_mode="router"
    )


def main(argv: list[str] | None = None) -> int:
    args = cli.parse_args(build_parser(), argv)
    listen = zconf.make_config(args).get_json("listen/endpoints")
    return run_node(args, lambda session: Router(session, listen))

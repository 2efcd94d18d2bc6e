"""`odomlearn router`: a zenoh session in router mode, kept open until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import logging

import zenoh

from odomlearn.common.runtime import zconf
from odomlearn.common.runtime.cli import parser as base_parser
from odomlearn.common.runtime.node import install_stop_handlers

log = logging.getLogger("odomlearn.router")


def build_parser() -> argparse.ArgumentParser:
    return base_parser("odomlearn router", "Run a Zenoh router (listens on tcp/127.0.0.1:7447 by default).",
                       default_mode="router")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    zconf.setup_logging(args.log_level)
    stop = install_stop_handlers()
    conf = zconf.make_config(args)
    with zenoh.open(conf) as session:
        log.info("router %s listening on %s", session.zid(), conf.get_json("listen/endpoints"))
        while not stop.wait(0.2):
            pass
    log.info("router stopped")
    return 0

"""The sensor bridge: publishes FusedSamples on <prefix>/<robot>/sensors/fused at 25 Hz × --speed.

The source is the simulated Jackal by default; every sample carries a stream id (random per start)
and a sequence number so subscribers can reject duplicates and count gaps.
"""

from __future__ import annotations

import argparse
import logging
import secrets
import time
from typing import Iterable

import zenoh

from common import zconf
from common.cliutil import parser as base_parser
from common.keys import Keys
from common.messages import FusedSample
from common.node import Counters, Every, Publisher, install_stop_handlers

from .simulator import PROFILES
from .sources import Row, sim_rows

log = logging.getLogger("odomlearn.bridge")


class Bridge:
    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.keys = keys
        self.stream = secrets.randbits(62)
        self.pub = Publisher(session, keys.fused, FusedSample)
        self.token = session.liveliness().declare_token(keys.alive("sensor_bridge"))
        self.counters = Counters()
        self.seq = 0

    def sample(self, stamp_ns: int, u, label) -> FusedSample:
        return FusedSample.from_row(self.keys.robot, self.stream, self.seq, stamp_ns, u, label)

    def run(self, rows: Iterable[Row], speed: float, stop, start_ns: int | None = None) -> None:
        """Publishes rows paced at speed × real time (speed 0: as fast as the subscribers take them)."""
        start_ns = time.time_ns() if start_ns is None else start_ns
        t0 = time.monotonic()
        status = Every(10.0, lambda: log.info("published %d samples (%.0f s of data) | %s",
                                              self.seq, t, self.counters))
        t = 0.0
        for t, u, label in rows:
            if stop.is_set():
                break
            if speed > 0:
                delay = t0 + t / speed - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    break
            self.pub.put(self.sample(start_ns + int(round(t * 1e9)), u, label))
            self.counters.add("published")
            self.seq += 1
            status()
        log.info("source finished: %d samples, %.1f s of data in %.1f s", self.seq, t, time.monotonic() - t0)

    def close(self) -> None:
        self.token.undeclare()
        self.pub.undeclare()


def build_parser() -> argparse.ArgumentParser:
    p = base_parser("odomlearn bridge", "Publish fused wheel + IMU (+ VIO label) samples at 25 Hz.")
    p.add_argument("--source", choices=("sim",), default="sim", help="sample source")
    p.add_argument("--profile", choices=PROFILES, default="teleop", help="simulated drive profile")
    p.add_argument("--seed", type=int, default=0, help="simulator seed")
    p.add_argument("--duration", type=float, default=None,
                   help="seconds of data to publish, then exit (default: run forever)")
    p.add_argument("--speed", type=float, default=1.0, help="playback speed factor (0: as fast as possible)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    zconf.setup_logging(args.log_level)
    stop = install_stop_handlers()
    rows = sim_rows(args.profile, args.seed, args.duration)
    with zenoh.open(zconf.make_config(args)) as session:
        bridge = Bridge(session, zconf.keys_from(args))
        log.info("bridge up: %s profile %r seed %d at %gx on %s", args.source, args.profile, args.seed,
                 args.speed, bridge.keys.fused)
        try:
            bridge.run(rows, args.speed, stop)
            # Let the last samples leave before the session closes.
            stop.wait(0.5)
        finally:
            bridge.close()
    return 0

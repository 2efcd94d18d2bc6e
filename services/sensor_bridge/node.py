"""The sensor bridge: publishes FusedSamples on <prefix>/<robot>/sensors/fused at 25 Hz × --speed.

The source is the simulated Jackal by default; every sample carries a stream id (random per start)
and a sequence number so subscribers can reject duplicates and count gaps.
"""

from __future__ import annotations

import argparse
import logging
import secrets
import sys
import time
from typing import Iterable

import zenoh

from odomlearn.common.runtime import zconf
from odomlearn.common.runtime.cli import parser as base_parser
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import FusedSample
from odomlearn.common.runtime.node import Counters, Every, Publisher, install_stop_handlers, open_session

from odomlearn.common.sim.simulator import PROFILES
from odomlearn.common.io.bags import BagError
from odomlearn.common.io.sources import Row, bag_source, mcap_source, sim_rows

log = logging.getLogger("odomlearn.bridge")


class Bridge:
    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.keys = keys
        self.stream = secrets.randbits(62)
        self.pub = Publisher(session, keys.fused, FusedSample)
        self.token = session.liveliness().declare_token(keys.alive("sensor_bridge"))
        self.counters = Counters()
        self.published = 0

    def run(self, items: Iterable[tuple[int, Row]], speed: float, stop, start_ns: int | None = None) -> None:
        """Publishes (seq, row) items paced at speed × real time (speed 0: as fast as the subscribers
        take them). seq is the sample's index on the 25 Hz grid: a recording's skipped samples stay
        visible downstream as seq gaps instead of being renumbered away."""
        start_ns = time.time_ns() if start_ns is None else start_ns
        t0 = time.monotonic()
        status = Every(10.0, lambda: log.info("published %d samples (%.0f s of data) | %s",
                                              self.published, t, self.counters))
        t = 0.0
        for seq, (t, u, label) in items:
            if stop.is_set():
                break
            if speed > 0:
                delay = t0 + t / speed - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    break
            self.pub.put(FusedSample.from_row(self.keys.robot, self.stream, seq, start_ns + int(round(t * 1e9)),
                                              u, label))
            self.counters.add("published")
            self.published += 1
            status()
        log.info("source finished: %d samples, %.1f s of data in %.1f s", self.published, t,
                 time.monotonic() - t0)

    def close(self) -> None:
        self.token.undeclare()
        self.pub.undeclare()


def build_parser() -> argparse.ArgumentParser:
    p = base_parser("odomlearn bridge", "Publish fused wheel + IMU (+ VIO label) samples at 25 Hz.")
    p.add_argument("--source", choices=("sim", "bag", "mcap"), default="sim",
                   help="sim: the simulated Jackal; bag: replay a ROS 1/ROS 2 bag (PATH); "
                        "mcap: replay a fused MCAP stream (PATH, from odomlearn import/record)")
    p.add_argument("path", nargs="?", metavar="PATH", help="bag folder/file (--source bag) or fused MCAP (--source mcap)")
    p.add_argument("--topic-map", metavar="FILE",
                   help="--source bag: YAML/TOML topic map (default: print the proposed map and use it if complete)")
    p.add_argument("--stamps", choices=("bag", "now"), default="bag",
                   help="--source bag/mcap: keep the recording's sensor time, or shift it to start now")
    p.add_argument("--profile", choices=PROFILES, default="teleop", help="simulated drive profile")
    p.add_argument("--seed", type=int, default=0, help="simulator seed")
    p.add_argument("--duration", type=float, default=None,
                   help="seconds of data to publish, then exit (default: run forever)")
    p.add_argument("--speed", type=float, default=1.0, help="playback speed factor (0: as fast as possible)")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    zconf.setup_logging(args.log_level)
    start_ns, recorded = None, None
    if args.source == "sim":
        if args.path:
            parser.error("PATH is only for --source bag or --source mcap")
        items = enumerate(sim_rows(args.profile, args.seed, args.duration))
    else:
        if not args.path:
            parser.error(f"--source {args.source} needs a PATH")
        try:
            recorded = bag_source(args.path, args.topic_map) if args.source == "bag" else mcap_source(args.path)
        except BagError as exc:
            print(f"odomlearn bridge: error: {exc}", file=sys.stderr)
            return 2
        start_ns = recorded.start_ns if args.stamps == "bag" else None
    stop = install_stop_handlers()
    session = open_session(zconf.make_config(args), stop)
    if session is None:
        return 0
    with session:
        bridge = Bridge(session, zconf.keys_from(args))
        if recorded is not None:
            log.info("bridge up: replaying %s at %gx on %s", recorded.description, args.speed, bridge.keys.fused)
            items = recorded.rows(args.duration)
        else:
            log.info("bridge up: %s profile %r seed %d at %gx on %s", args.source, args.profile, args.seed,
                     args.speed, bridge.keys.fused)
        try:
            bridge.run(items, args.speed, stop, start_ns=start_ns)
            # Let the last samples leave before the session closes.
            stop.wait(0.5)
        finally:
            bridge.close()
    return 0

"""The sensor bridge: publishes FusedSamples on <prefix>/<robot>/sensors/fused at 25 Hz × --speed.

The source is the simulated Jackal by default, a recording (common/io/sources.py), or live ROS 2
topics (common/ros2/source.py: the same topic map, conversion and fusion as a bag); every sample
carries a stream id (random per start) and a sequence number so subscribers can reject duplicates
and count gaps.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from collections.abc import Iterable, Iterator

import zenoh

from odomlearn.common.io.bags import BagError
from odomlearn.common.io.label_faults import LabelFault, LabelFaults, parse_fault
from odomlearn.common.io.sources import Row, bag_source, mcap_source, sim_rows
from odomlearn.common.ros2.cli import add_ros2_input_args
from odomlearn.common.runtime import cli, zconf
from odomlearn.common.runtime.lifecycle import run_node
from odomlearn.common.runtime.node import Counters, Every, Publisher, StatusResponder, new_stream_id
from odomlearn.common.sim.simulator import PROFILES
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import FusedSample
from odomlearn.common.wire.streamkey import StreamKey
from odomlearn.services.sensor_bridge.pacing import Pacer

log = logging.getLogger("odomlearn.bridge")


class Bridge:
    """Publishes (seq, row) items paced at speed × real time (speed 0: as fast as the subscribers take
    them). seq is the sample's index on the 25 Hz grid: a recording's skipped samples stay visible
    downstream as seq gaps instead of being renumbered away."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        items: Iterable[tuple[int, Row]],
        speed: float,
        start_ns: int | None = None,
        stream_key: StreamKey | None = None,
        max_lead: float | None = None,
        pace_stall: float = 5.0,
    ) -> None:
        self.keys, self.speed = keys, speed
        self.stream = new_stream_id()
        # A replay waits for inference rather than outrun it (pacing.py); None: never (a live source).
        self.pacer = None if max_lead is None else Pacer(session, keys, self.stream, max_lead, pace_stall, stream_key)
        self.pub = Publisher(session, keys.fused, FusedSample, auth=stream_key)
        self.token = session.liveliness().declare_token(keys.alive("sensor_bridge"))
        # The stream's own token: subscribers admit this stream id only while it exists and the
        # previous stream's token is gone (runtime/node.SequenceGuard), so nobody else can take over.
        self.stream_token = session.liveliness().declare_token(keys.stream_alive(self.stream))
        self.counters = Counters()
        self.published = 0
        # Its counters like every service's, so that `odomlearn status` hears from everyone alive.
        self.status = StatusResponder(session, keys.status("sensor_bridge"), self.counters, self._status_extra)
        self.items: Iterator[tuple[int, Row]] = iter(items)
        self.start_ns = time.time_ns() if start_ns is None else start_ns
        self.t0 = time.monotonic()
        self.t = 0.0  # data time of the last published sample [s]
        self.next: tuple[int, Row] | None = next(self.items, None)
        self._status = Every(
            10.0, lambda: log.info("published %d samples (%.0f s of data) | %s", self.published, self.t, self.counters)
        )

    def _status_extra(self) -> dict:
        return {"stream": self.stream, "data_s": self.t, "held_s": 0.0 if self.pacer is None else self.pacer.held}

    def spin_once(self, max_wait: float = 0.05) -> bool:
        """Publishes every sample that is due, then waits (at most max_wait) for the next one, or for
        inference while the replay is ahead of it. Returns False once the source is exhausted."""
        self.status.poll()
        while self.next is not None:
            seq, (t, u, label) = self.next
            if self.pacer is not None and self.pacer.ahead(seq):
                # The schedule moves with the wait: after it, the replay goes on at --speed, no burst.
                self.t0 += self.pacer.hold(max_wait)
                return True
            if self.speed > 0:
                delay = self.t0 + t / self.speed - time.monotonic()
                if delay > 0:
                    time.sleep(min(delay, max_wait))  # pacing; run_node checks for a stop between spins
                    return True
            self._publish(seq, self.start_ns + int(round(t * 1e9)), u, label)
            self.t = t
            self._status()
            self.next = next(self.items, None)
        held = 0.0 if self.pacer is None else self.pacer.held
        log.info(
            "source finished: %d samples, %.1f s of data in %.1f s (held back %.1f s waiting for inference)",
            self.published,
            self.t,
            time.monotonic() - self.t0 + held,
            held,
        )
        return False

    def _publish(self, seq: int, stamp_ns: int, u, label) -> None:
        self.pub.put(FusedSample.from_row(self.keys.robot, self.stream, seq, stamp_ns, u, label))
        self.counters.add("published")
        self.published += 1

    def close(self) -> None:
        # No wait for the last samples: closing the session flushes what was put (measured: 20,000
        # samples published back-to-back, then close, all arrive at a subscriber behind the router).
        self.stream_token.undeclare()
        self.token.undeclare()
        self.status.undeclare()
        self.pub.undeclare()
        if self.pacer is not None:
            self.pacer.undeclare()


class LiveBridge(Bridge):
    """Publishes a live source's samples as soon as they are fused: the sensors set the pace. A
    source whose clock was reset starts a new stream (seq restarts)."""

    def __init__(self, session: zenoh.Session, keys: Keys, source, stream_key: StreamKey | None = None) -> None:
        super().__init__(session, keys, [], speed=0.0, start_ns=0, stream_key=stream_key)
        self.session, self.source = session, source
        self._status = Every(10.0, lambda: log.info("published %d samples | %s", self.published, source.status_line()))

    def spin_once(self, max_wait: float = 0.05) -> bool:
        self.status.poll()
        for seq, stamp_ns, u, label in self.source.poll(max_wait):
            if self.source.restarted:  # a new stream id, and its token in place of the old one's
                self.source.restarted = False
                self.stream_token.undeclare()
                self.stream = new_stream_id()
                self.stream_token = self.session.liveliness().declare_token(self.keys.stream_alive(self.stream))
            self._publish(seq, stamp_ns, u, label)
        self._status()
        return True

    def close(self) -> None:
        log.info("published %d samples | %s", self.published, self.source.status_line())
        self.source.close()
        super().close()


def make_ros2_bridge(session: zenoh.Session, args, stream_key: StreamKey | None = None) -> LiveBridge:
    """--source ros2: the topic map (given, or proposed from the ROS graph and a few seconds of its
    data), the subscriptions, the bridge."""
    from odomlearn.common.io.bags import use_proposal
    from odomlearn.common.io.proposal import propose
    from odomlearn.common.io.topic_map import load_topic_map
    from odomlearn.common.ros2 import cli as ros2cli
    from odomlearn.common.ros2.node import graph, topics
    from odomlearn.common.ros2.source import Ros2Capture, Ros2Source

    robot = cli.robot_from(args)
    layout = ros2cli.layout(args)
    if args.topic_map:
        tm = load_topic_map(args.topic_map)
    else:
        log.info("no --topic-map: proposing one from the ROS graph and %g s of its data", args.propose_window)
        capture = Ros2Capture(session, layout, args.propose_window)
        tm = use_proposal(propose(capture, robot, args.propose_window), sys.stdout, "odomlearn bridge")
    known = {}
    if layout.kind == "ros2dds":  # no type in the keys: the bridge's tokens say it, or the bytes do
        known = {t: sorted(ts)[0] for t, ts in topics(graph(session, layout)).items()}
    source = Ros2Source(session, tm, robot, layout, check=not args.no_check, known_types=known)
    bridge = LiveBridge(session, zconf.keys_from(args), source, stream_key)
    if stream_key is None:
        log.warning(cli.NO_STREAM_KEY)
    log.info("bridge up: %s → %s", source.description, bridge.keys.fused)
    return bridge


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser("odomlearn bridge", "Publish fused wheel + IMU (+ VIO label) samples at 25 Hz.")
    p.add_argument(
        "--source",
        choices=("sim", "bag", "mcap", "ros2"),
        default="sim",
        help="sim: the simulated Jackal; bag: replay a ROS 1/ROS 2 bag (PATH); "
        "mcap: replay a fused MCAP stream (PATH, from odomlearn import/record); "
        "ros2: live ROS 2 topics over rmw_zenoh (or zenoh-bridge-ros2dds keys)",
    )
    p.add_argument(
        "path", nargs="?", metavar="PATH", help="bag folder/file (--source bag) or fused MCAP (--source mcap)"
    )
    p.add_argument(
        "--topic-map",
        metavar="FILE",
        help="--source bag/ros2: YAML/TOML topic map (default: print the proposed map and use it if complete)",
    )
    p.add_argument(
        "--no-check",
        action="store_true",
        help="publish even what the physical consistency checks refuse (an inverted axis, swapped wheels, ...)",
    )
    p.add_argument(
        "--stamps",
        choices=("bag", "now"),
        default="bag",
        help="--source bag/mcap: keep the recording's sensor time, or shift it to start now",
    )
    p.add_argument("--profile", choices=PROFILES, default="teleop", help="simulated drive profile")
    p.add_argument("--seed", type=int, default=0, help="simulator seed")
    p.add_argument(
        "--duration", type=float, default=None, help="seconds of data to publish, then exit (default: run forever)"
    )
    p.add_argument("--speed", type=float, default=1.0, help="playback speed factor (0: as fast as possible)")
    p.add_argument(
        "--max-lead",
        type=float,
        default=1.0,
        metavar="S",
        help="sim/bag/mcap: hold a sample while it would lead inference's newest fused estimate by more than "
        "S seconds of data, so a loaded machine replays slower instead of losing output (0: never hold)",
    )
    p.add_argument(
        "--pace-stall",
        type=float,
        default=5.0,
        metavar="S",
        help="stop holding for an inference that has published nothing for S seconds (gone or stalled)",
    )
    g = p.add_argument_group("VIO outages and faults put into the labels (sim, bag, mcap; off by default)")
    g.add_argument(
        "--vio-outage",
        action="append",
        default=[],
        type=outage_spec,
        metavar="START:DURATION",
        help="no VIO from START for DURATION seconds of data (repeatable)",
    )
    g.add_argument(
        "--vio-fault",
        action="append",
        default=[],
        type=fault_spec,
        metavar="START:DURATION:KIND",
        help="a lying VIO from START for DURATION s of data: scale=F (motion ×F), freeze (pose repeated), "
        "jump=D (D m at START); repeatable",
    )
    g.add_argument("--vio-outage-rate", type=float, default=0.0, help="simulator: random dark rooms per hour (0: none)")
    g.add_argument(
        "--vio-outage-range",
        type=outage_spec,
        default=(30.0, 120.0),
        metavar="MIN:MAX",
        help="duration range of the random ones [s]",
    )
    g.add_argument(
        "--vio-outage-after", type=float, default=300.0, help="no random dark room in the first seconds of data"
    )
    cli.add_robot_description(p)
    cli.add_stream_key(p)
    g = p.add_argument_group("ROS 2 input (--source ros2)")
    add_ros2_input_args(g)
    g.add_argument(
        "--propose-window",
        type=float,
        default=15.0,
        metavar="S",
        help="without --topic-map: seconds of the graph's data the proposal looks at",
    )
    return p


def outage_spec(text: str) -> tuple[float, float]:
    """ "A:B" → (A, B) in seconds, both finite and ≥ 0."""
    try:
        a, b = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected two numbers A:B (seconds)") from None
    if not (math.isfinite(a) and math.isfinite(b) and a >= 0 and b > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: expected A ≥ 0 and B > 0 seconds")
    return a, b


def fault_spec(text: str) -> LabelFault:
    try:
        return parse_fault(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def label_faults(args: argparse.Namespace) -> LabelFaults | None:
    """The scheduled outages and faults for the labels of any source (None: none)."""
    faults = [LabelFault(a, d) for a, d in args.vio_outage] + list(args.vio_fault)
    return LabelFaults(faults) if faults else None


def outage_params(args: argparse.Namespace) -> dict:
    """The simulator's random long-outage parameters from the command line ({} when off: default output)."""
    out: dict = {}
    if args.vio_outage_rate > 0:
        lo, hi = args.vio_outage_range
        if lo > hi:
            raise SystemExit("error: --vio-outage-range MIN:MAX needs MIN ≤ MAX")
        out.update(
            vio_outage_rate=args.vio_outage_rate / 3600.0,
            vio_outage_min=lo,
            vio_outage_max=hi,
            vio_outage_first_after=args.vio_outage_after,
        )
    return out


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = cli.parse_args(parser, argv)
    start_ns = None
    if args.source != "sim" and args.vio_outage_rate > 0:
        parser.error("--vio-outage-rate draws random dark rooms in the simulator: only with --source sim")
    if args.source == "ros2":
        if args.path:
            parser.error("--source ros2 takes no PATH (the topic map names the topics)")
        # Without a key, said once the ROS graph has been found (a refusal before that stays one line).
        stream_key = cli.stream_key_from(args, "odomlearn bridge", warn=False)
        try:
            return run_node(args, lambda session: make_ros2_bridge(session, args, stream_key), user_errors=(BagError,))
        except BagError as exc:
            print(f"odomlearn bridge: error: {exc}", file=sys.stderr)
            return 2
    if args.source == "sim":
        if args.path:
            parser.error("PATH is only for --source bag or --source mcap")
        outages = outage_params(args)
        items: Iterable[tuple[int, Row]] = enumerate(
            sim_rows(args.profile, args.seed, args.duration, robot=cli.robot_from(args), **outages)
        )
        what = f"simulating profile {args.profile!r} seed {args.seed}"
        if outages:
            what += f" with random VIO outages {outages}"
    else:
        if not args.path:
            parser.error(f"--source {args.source} needs a PATH")
        try:
            robot = cli.robot_from(args)
            recorded = (
                bag_source(args.path, args.topic_map, robot=robot, check=not args.no_check)
                if args.source == "bag"
                else mcap_source(args.path, robot=robot, check=not args.no_check)
            )
        except BagError as exc:
            print(f"odomlearn bridge: error: {exc}", file=sys.stderr)
            return 2
        start_ns = recorded.start_ns if args.stamps == "bag" else None
        items, what = recorded.rows(args.duration), f"replaying {recorded.description}"

    faults = label_faults(args)
    if faults is not None:
        items = faults.rows(items)
        what += " with label faults " + ", ".join(f"{f.kind} {f.start:g}+{f.duration:g} s" for f in faults.faults)
    stream_key = cli.stream_key_from(args, "odomlearn bridge")

    def make(session: zenoh.Session) -> Bridge:
        lead = args.max_lead if args.max_lead > 0 else None
        bridge = Bridge(session, zconf.keys_from(args), items, args.speed, start_ns, stream_key, lead, args.pace_stall)
        log.info("%s at %gx on %s", what, args.speed, bridge.keys.fused)
        return bridge

    return run_node(args, make)

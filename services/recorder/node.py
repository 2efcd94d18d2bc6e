"""`odomlearn record -o out.mcap`: the fused stream and the four odometries into one MCAP file.

Subscribes to <prefix>/<robot>/sensors/fused and odom/{fused,corrected,wheel,ekf}; every payload is
decoded and validated by common/wire/codec (through Inbox) and checked for order (SequenceGuard), like
in every service. The file is written by common/io/recording.RecordingWriter: the fused samples
in the common/io/fused.py format, the odometries as ROS 2 nav_msgs/msg/Odometry (ros2msg + cdr) on
/odomlearn/odom/{fused,corrected,wheel,ekf}, so Foxglove and `ros2 bag info` open it.

Log and publish times are the samples' sensor stamps (not the receive time): a recording of a bag
replay (with `bridge --stamps bag`) lines up with the bag itself in Foxglove.

SIGINT/SIGTERM: drain what has arrived, write the summary and footer, exit 0. A crash loses at most
the chunk being filled (--chunk-size, 256 KiB ≈ 4 s at 25 Hz); `odomlearn export` reads such a file
up to its last complete chunk, and `--recover` rewrites it (a finished recording is left alone).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

import zenoh

from odomlearn.common.io.recording import RecordingWriter
from odomlearn.common.ros2.msgs import TOPICS
from odomlearn.common.runtime import cli, zconf
from odomlearn.common.runtime.lifecycle import run_node
from odomlearn.common.runtime.node import (
    Counters,
    Every,
    Inbox,
    SequenceGuard,
    StatusResponder,
    StreamLiveness,
    source_is,
)
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import FusedSample, Odometry
from odomlearn.common.wire.streamkey import StreamKey

log = logging.getLogger("odomlearn.recorder")


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser("odomlearn record", "Record the fused stream and the fused/corrected/wheel/EKF odometry to MCAP.")
    p.add_argument(
        "--recover",
        metavar="PATH",
        default=None,
        help="rewrite a recording cut short (SIGKILL, power loss) so standard readers open it, then exit; "
        "a file is rewritten in place (the original kept as PATH.cut), a rosbag2 folder gets its "
        "metadata.yaml; a finished recording is left alone",
    )
    p.add_argument(
        "-o",
        "--output",
        help="NAME.mcap: one MCAP file (overwritten); any other NAME: a rosbag2 folder "
        "NAME/NAME_0.mcap + metadata.yaml, for ros2 bag and rosbags",
    )
    p.add_argument(
        "--chunk-size",
        type=int,
        default=256,
        metavar="KIB",
        help="MCAP chunk size in KiB: a crash loses at most the chunk being filled",
    )
    p.add_argument(
        "--fused",
        choices=("jsonschema", "schemaless", "off"),
        default=None,
        help="fused channel: with its JSON Schema (common/io/fused.py format; default for a .mcap "
        "file), without a schema record (default for a folder: rosbags refuses JSON Schema), "
        "or not recorded",
    )
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds (wall clock)")
    cli.add_stream_key(p)
    return p


class Recorder:
    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        writer: RecordingWriter,
        duration: float | None = None,
        stream_key: StreamKey | None = None,
    ) -> None:
        self.keys, self.writer = keys, writer
        self.deadline = None if duration is None else time.monotonic() + duration
        self._report = Every(10.0, lambda: log.info("written %s | %s", writer.counts, self.counters))
        log.info(
            "recording %s/{sensors/fused,odom/*} to %s (fused channel: %s)", keys.base, writer.path, writer.fused_mode
        )
        self.counters = Counters()
        live = StreamLiveness(session, keys)
        signed = stream_key is not None
        samples = SequenceGuard(self.counters, "fused:", liveness=live, authenticated=signed)  # "fused": also an odom
        self.guards = {
            "samples": samples,
            # odometry is bounded by the samples it is computed from: gaps left by shedding are no jumps
            **{
                src: SequenceGuard(
                    self.counters, f"odom/{src}:", liveness=live, ceiling=samples.ceiling, authenticated=signed
                )
                for src in TOPICS
            },
        }
        self.fused = Inbox(
            FusedSample, self.counters, name="fused", robot=keys.robot, guard=self.guards["samples"], auth=stream_key
        )
        self.odom = {
            src: Inbox(
                Odometry,
                self.counters,
                name=f"odom/{src}",
                robot=keys.robot,
                guard=self.guards[src],
                check=source_is(src),
                auth=stream_key,
            )
            for src in TOPICS
        }
        self.subs = [session.declare_subscriber(keys.fused, self.fused)]
        self.subs += [session.declare_subscriber(keys.odom(src), self.odom[src]) for src in TOPICS]
        self.token = session.liveliness().declare_token(keys.alive("recorder"))
        self.status = StatusResponder(
            session,
            keys.status("recorder"),
            self.counters,
            extra=lambda: {"written": dict(self.writer.counts), "path": self.writer.path},
        )

    def drain(self) -> int:
        n = 0
        for s in self.fused.drain():  # in order and admitted (the inbox's guard)
            self.writer.write_fused(s)
            n += 1
        for inbox in self.odom.values():
            for o in inbox.drain():
                self.writer.write_odometry(o)
                n += 1
        if n:
            self.writer.flush()  # finished chunks reach the OS: a crash loses only the open chunk
        return n

    def spin_once(self, period: float = 0.1) -> bool:
        time.sleep(period)  # batch what arrived: one flush per batch (recording is not latency-critical)
        self.drain()
        self.status.poll()
        self._report()
        return self.deadline is None or time.monotonic() < self.deadline

    def close(self, quiet: float = 0.1, limit: float = 2.0) -> None:
        for sub in self.subs:
            sub.undeclare()
        # Samples already queued in Zenoh still reach the inboxes after the undeclare: drain until
        # nothing has arrived for `quiet` seconds (bounded by `limit`).
        t_quiet = time.monotonic()
        while time.monotonic() - t_quiet < quiet and time.monotonic() - t_quiet < limit:
            if self.drain():
                t_quiet = time.monotonic()
            else:
                time.sleep(0.01)
        self.status.undeclare()
        self.token.undeclare()


def finished_counts(path: str) -> dict[str, int] | None:
    """Messages per topic of a recording that was closed properly (summary and footer readable; a
    rosbag2 folder also has its metadata.yaml), else None: nothing to recover in the first case."""
    from mcap.reader import make_reader

    p = Path(path)
    if p.is_dir():
        files = sorted(p.glob("*.mcap"))
        if not files or not (p / "metadata.yaml").exists():
            return None
        p = files[0]
    try:
        with open(p, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # no footer, a torn record: mcap raises several types
        return None
    if summary is None or summary.statistics is None:
        return None
    counts = summary.statistics.channel_message_counts
    return {summary.channels[c].topic: n for c, n in counts.items() if c in summary.channels}


def recover_command(path: str) -> int:
    """--recover: leaves a finished recording alone; rewrites a cut one, the original kept beside it."""
    from odomlearn.common.io.recording import recover

    if not os.path.exists(path):
        cli.fail(f"{path}: no such file or folder")
    done = finished_counts(path)
    if done is not None:
        kept = ", ".join(f"{t} {n}" for t, n in sorted(done.items())) or "no message"
        print(f"{path} is a finished recording ({kept}): nothing to recover, left as it is")
        return 0
    try:
        report = recover(path)
    except (OSError, ValueError) as exc:
        cli.fail(str(exc))
    kept = ", ".join(f"{t} {n}" for t, n in sorted(report["messages"].items())) or "no message"
    print(f"recovered {report['path']}: {kept}" + (f" (cut at: {report['torn']})" if report["torn"] else ""))
    print(f"the file as it was is kept as {report['path']}.cut: delete it once the recovered one reads well")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = cli.parse_args(parser, argv)
    if args.recover:
        return recover_command(args.recover)
    if not args.output:
        parser.error("-o/--output is required (or --recover PATH)")
    keys = zconf.keys_from(args)
    stream_key = cli.stream_key_from(args, "odomlearn record")
    out_dir = os.path.dirname(os.path.abspath(args.output))
    if not os.path.isdir(out_dir):
        print(f"odomlearn record: error: directory {out_dir} does not exist", file=sys.stderr)
        return 2
    meta = {
        "robot": keys.robot,
        "prefix": keys.prefix,
        "started_ns": str(time.time_ns()),
        "keys": ", ".join([keys.fused] + [keys.odom(s) for s in TOPICS]),
    }
    try:
        writer = RecordingWriter(args.output, chunk_size=args.chunk_size * 1024, fused=args.fused, metadata=meta)
    except OSError as exc:
        print(f"odomlearn record: error: {exc}", file=sys.stderr)
        return 2
    try:
        return run_node(args, lambda session: Recorder(session, keys, writer, args.duration, stream_key))
    finally:
        writer.close()
        log.info("closed %s: %s", args.output, writer.counts)

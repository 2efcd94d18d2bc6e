"""The metrics service loop.

Joins each odometry stream with the VIO labels by sample sequence number, keeps the last
--window seconds of joined poses per source for the rolling Segment Error and running sums for
m-ATE since start (both from common/odometry/metrics.py), publishes a MetricsReport at 1 Hz and logs a
compact table.

Outages are read from the fused odometry: a stretch of its messages not driven by VIO. The report
counts the time in outage and lists, for every outage of at least --outage-min seconds, the error of
every source against the first VIO pose after it (and its normalised error squared under the
source's own covariance).
"""

from __future__ import annotations

import argparse
import collections
import logging
import time

import numpy as np
import pydantic
import zenoh

from odomlearn.common.odometry import metrics
from odomlearn.common.odometry.metrics import DEFAULT_LENGTHS
from odomlearn.common.odometry.se2 import compose_scalar, relative_scalar, wrap_scalar
from odomlearn.common.odometry.tables import format_outages, format_table
from odomlearn.common.runtime import cli, zconf
from odomlearn.common.runtime.lifecycle import run_node
from odomlearn.common.runtime.node import (
    Counters,
    Every,
    Inbox,
    Publisher,
    SequenceGuard,
    StatusResponder,
    StreamLiveness,
    source_is,
    undeclare,
)
from odomlearn.common.wire.keys import ODOM_SOURCES, Keys
from odomlearn.common.wire.messages import (
    FusedSample,
    MetricsReport,
    Odometry,
    OutageError,
    OutageReport,
    SourceMetrics,
)
from odomlearn.common.wire.streamkey import StreamKey

log = logging.getLogger("odomlearn.metrics")
PENDING_LIMIT = 5000  # unmatched poses kept waiting for their partner (samples)
MAX_OUTAGES = 64  # outages listed in a report (the latest)


class Outages:
    """Outages as the fused odometry lived them, and every source's dead-reckoning error across each.

    An outage runs from the last VIO-driven fused sample before it (`begin`) to the first after it
    (`end`). Each source is scored as if it had dead-reckoned from VIO's pose at `begin`: its own motion
    from begin to end, composed on that pose, against VIO's pose at `end` — what the fused odometry
    does, and a fair measure for the open-loop sources too (their error since the start of the drive
    would mostly be older drift). The fused one is scored as published (it starts from VIO's pose,
    unless a correction was still pending), with its NEES under its covariance, which describes
    exactly that error.
    """

    def __init__(self, min_s: float) -> None:
        self.min_s = min_s
        self.total_s = 0.0  # time not driven by VIO
        self.n = 0  # outages ended
        self.done: collections.deque[OutageReport] = collections.deque(maxlen=MAX_OUTAGES)
        # (begin seq, end seq, begin stamp, end stamp, distance) of outages to score
        self.waiting: list[tuple[int, int, int, int, float]] = []
        self.anchors: dict[int, dict[str, tuple]] = {}  # begin seq → its label ("vio") and every source's pose
        self.last_vio: tuple[int, int] | None = None  # (seq, stamp) of the last VIO-driven fused sample
        self.prev_stamp: int | None = None
        self.begin: tuple[int, int] | None = None  # the current outage's begin (seq, stamp)
        self.distance = 0.0

    def fused(self, o: Odometry) -> None:
        """A fused message, in order."""
        if self.prev_stamp is not None and o.driven_by != "vio":
            self.total_s += max(o.stamp - self.prev_stamp, 0) * 1e-9
        self.prev_stamp = o.stamp
        if o.driven_by != "vio":
            if self.begin is None:
                self.begin = self.last_vio or (o.seq, o.stamp)
                self.anchors.setdefault(self.begin[0], {})
                self.distance = 0.0
            self.distance += float(np.hypot(o.delta.x, o.delta.y))
            return
        if self.begin is not None:
            self.n += 1
            if (o.stamp - self.begin[1]) * 1e-9 >= self.min_s:
                self.waiting.append((self.begin[0], o.seq, self.begin[1], o.stamp, self.distance))
            else:
                self.anchors.pop(self.begin[0], None)
            self.begin = None
        self.last_vio = (o.seq, o.stamp)

    def resolve(self, labels: dict, recent: dict[str, dict[int, tuple]], horizon: int) -> None:
        """Outages whose labels and poses (at begin and end) have all arrived, or can no longer arrive,
        are reported."""
        for b, anchor in self.anchors.items():  # keep the begin poses: an outage may outlast `recent`
            if b in labels:
                anchor.setdefault("vio", labels[b])
            for src, r in recent.items():
                if b in r:
                    anchor.setdefault(src, r[b][0])
        still = []
        for begin, end, t0, t1, dist in self.waiting:
            anchor = self.anchors.get(begin, {})
            gt = labels.get(end)
            have = {src: r[end] for src, r in recent.items() if end in r and src in anchor}
            if gt is None or "vio" not in anchor or len(have) < len(recent):
                if end >= horizon:
                    still.append((begin, end, t0, t1, dist))
                    continue
                if gt is None or "vio" not in anchor:
                    self.anchors.pop(begin, None)
                    continue  # its labels are gone: the outage cannot be scored
            errors = {
                src: _outage_error(gt, pose, cov)  # the fused odometry: as published
                if src == "fused"
                else _outage_error(gt, compose_scalar(anchor["vio"], relative_scalar(anchor[src], pose)))
                for src, (pose, cov) in have.items()
            }
            self.done.append(
                OutageReport(start=t0, end=t1, duration_s=(t1 - t0) * 1e-9, distance_m=min(dist, 1e7), errors=errors)
            )
            self.anchors.pop(begin, None)
        self.waiting = still


def _outage_error(gt: tuple, pose: tuple, cov=None) -> OutageError:
    """Error of pose against the VIO pose gt, and its NEES under cov if given."""
    e = np.array([gt[0] - pose[0], gt[1] - pose[1], wrap_scalar(gt[2] - pose[2])])
    nees = None
    if cov is not None:
        P = np.asarray(cov, dtype=float).reshape(3, 3)
        try:
            v = float(e @ np.linalg.solve(P, e))
            nees = v if np.isfinite(v) and 0 <= v <= 1e9 else None
        except np.linalg.LinAlgError:
            nees = None
    return OutageError(xy=min(float(np.hypot(e[0], e[1])), 1e7), theta=abs(float(e[2])), nees=nees)


class SourceTrack:
    """One odometry source joined with the labels: rolling window and m-ATE sums."""

    def __init__(self) -> None:
        self.window: collections.deque[tuple[int, tuple, tuple]] = collections.deque()  # (stamp, gt, est)
        self.sum_xy = 0.0
        self.sum_th = 0.0
        self.n = 0

    def add(self, stamp: int, gt: tuple, est: tuple) -> None:
        self.window.append((stamp, gt, est))
        self.sum_xy += float(np.hypot(gt[0] - est[0], gt[1] - est[1]))
        self.sum_th += abs(wrap_scalar(gt[2] - est[2]))
        self.n += 1

    def trim(self, newest_stamp: int, window_ns: int) -> None:
        while self.window and self.window[0][0] < newest_stamp - window_ns:
            self.window.popleft()

    def report(self, lengths) -> SourceMetrics:
        if self.n == 0:
            return SourceMetrics()
        since_start = dict(mate_xy=self.sum_xy / self.n, mate_theta=self.sum_th / self.n, n_total=self.n)
        if not self.window:  # the source went quiet for a whole window: no SE, the m-ATE stands
            return SourceMetrics(**since_start)
        gt = np.array([w[1] for w in self.window])
        est = np.array([w[2] for w in self.window])
        se_xy, se_th, n_seg = metrics.segment_error_count(gt, est, lengths)
        fin = lambda v: None if v is None or not np.isfinite(v) else float(v)  # noqa: E731
        return SourceMetrics(
            se_xy=fin(se_xy), se_theta=fin(se_th), n_window=len(self.window), n_segments=int(n_seg), **since_start
        )


class Metrics:
    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        *,
        window_s: float = 60.0,
        lengths=DEFAULT_LENGTHS,
        table_every: float = 10.0,
        rate: float = 1.0,
        outage_min: float = 5.0,
        stream_key: StreamKey | None = None,
    ) -> None:
        self.keys, self.window_s, self.lengths = keys, window_s, tuple(lengths)
        self.outage_min = outage_min
        self.counters = Counters()
        # Every stream id is a bridge's FusedSample stream (odometry copies it): admitted by its token.
        live = StreamLiveness(session, keys)
        signed = stream_key is not None
        self.fused_guard = SequenceGuard(self.counters, "fused:", liveness=live, authenticated=signed)
        # Counters per odometry as odom/<source>: one source is called "fused", like the sample stream.
        # Odometry exists only for samples that exist: its seq is bounded by the sample stream's, so
        # the gaps inference leaves when it sheds load are not jumps (runtime/node.SequenceGuard).
        self.odom_guards = {
            s: SequenceGuard(
                self.counters, f"odom/{s}:", liveness=live, ceiling=self.fused_guard.ceiling, authenticated=signed
            )
            for s in ODOM_SOURCES
        }
        self.fused = Inbox(
            FusedSample, self.counters, "fused", robot=keys.robot, guard=self.fused_guard, auth=stream_key
        )
        self.odom = {
            s: Inbox(
                Odometry,
                self.counters,
                f"odom/{s}",
                robot=keys.robot,
                guard=self.odom_guards[s],
                check=source_is(s),
                auth=stream_key,
            )
            for s in ODOM_SOURCES
        }
        self.stream: int | None = None  # the fused stream being scored
        self.subs = [session.declare_subscriber(keys.fused, self.fused)]
        self.subs += [session.declare_subscriber(keys.odom(s), self.odom[s]) for s in ODOM_SOURCES]
        self.pub = Publisher(session, keys.metrics, MetricsReport, self.counters, "metrics")
        self.token = session.liveliness().declare_token(keys.alive("metrics"))
        self.report_seq = 0
        self.last_report: MetricsReport | None = None
        self.status = StatusResponder(
            session,
            keys.status("metrics"),
            self.counters,
            lambda: {
                # What has been ingested (a demo waits for the last sample before its final table).
                "last_seq": {
                    "samples": self.fused_guard.seq,
                    **{f"odom/{s}": g.seq for s, g in self.odom_guards.items()},
                },
                "report_seq": self.report_seq,
                **self._summary(),
            },
        )
        self.model_version = -1
        self._table = Every(table_every, self.log_table)
        self._publish = Every(1.0 / rate, self.publish)
        self._publish.next = time.monotonic()  # the first report at once: a restarted service is back at once
        self.reset()

    def reset(self) -> None:
        self.labels: dict[int, tuple] = {}
        self.pending: dict[str, dict[int, tuple]] = {s: {} for s in ODOM_SOURCES}
        self.tracks = {s: SourceTrack() for s in ODOM_SOURCES}
        self.recent: dict[str, dict[int, tuple]] = {s: {} for s in ODOM_SOURCES}  # seq → (pose, covariance)
        self.outages = Outages(self.outage_min)
        self.newest_stamp = 0
        self.newest_seq = -1

    def _join(self, src: str, seq: int) -> None:
        gt, est = self.labels.get(seq), self.pending[src].get(seq)
        if gt is not None and est is not None:
            del self.pending[src][seq]
            self.tracks[src].add(est[0], gt, est[1])

    def ingest(self) -> int:
        n = 0
        for s in self.fused.drain():  # in order and admitted (the inbox's guard)
            if s.stream != self.stream:
                if self.stream is not None:
                    self.reset()  # a restarted bridge: old poses would be joined with new labels
                self.stream = s.stream
            n += 1
            self.newest_stamp, self.newest_seq = s.stamp, s.seq
            label = s.label_pose()
            if label is not None:
                self.labels[s.seq] = label
                for src in ODOM_SOURCES:
                    self._join(src, s.seq)
        for src, inbox in self.odom.items():
            for o in inbox.drain():
                if self.stream is not None and o.stream != self.stream:
                    # Computed from another bridge stream (in flight across a bridge restart): its seqs
                    # would be joined with the new stream's labels of the same numbers.
                    self.counters.add(f"odom/{src}:rejected:other_stream")
                    continue
                if src == "model" and not o.fallback:
                    self.model_version = o.model_version
                pose = (o.pose.x, o.pose.y, o.pose.theta)
                self.pending[src][o.seq] = (o.stamp, pose)
                self.recent[src][o.seq] = (pose, o.covariance)
                if src == "fused":
                    self.outages.fused(o)
                self._join(src, o.seq)
        # Forget what can no longer be joined, so memory stays bounded on a long run.
        horizon = self.newest_seq - PENDING_LIMIT
        self.outages.resolve(self.labels, self.recent, horizon)
        for d in (self.labels, *self.pending.values(), *self.recent.values()):
            while d and (oldest := next(iter(d))) < horizon:  # dicts keep arrival (= seq) order
                del d[oldest]
        self.status.poll()
        window_ns = int(self.window_s * 1e9)
        for t in self.tracks.values():
            t.trim(self.newest_stamp, window_ns)
        return n

    def _summary(self) -> dict:
        """The last report in brief, for an operator's fleet view (`odomlearn status --robot '*'`)."""
        rep = self.last_report
        if rep is None:
            return {}
        return {
            "se_xy": {s: m.se_xy for s, m in rep.sources.items()},
            "outage_s": rep.outage_s,
            "n_outages": rep.n_outages,
        }

    def report(self) -> MetricsReport:
        self.report_seq += 1
        rep = MetricsReport(
            robot=self.keys.robot,
            seq=self.report_seq,
            stamp=self.newest_stamp,
            window_s=self.window_s,
            segment_lengths=list(self.lengths),
            sources={s: t.report(self.lengths) for s, t in self.tracks.items()},
            model_version=self.model_version,
            outage_s=self.outages.total_s,
            n_outages=self.outages.n,
            outage_min_s=self.outage_min,
            outages=list(self.outages.done),
        )
        self.last_report = rep
        return rep

    def publish(self) -> None:
        try:
            rep = self.report()
        except pydantic.ValidationError as exc:  # a value outside the schema: counted, never a crash
            self.counters.add("metrics:dropped:invalid")
            log.warning("not publishing an invalid report: %s", str(exc).splitlines()[:2])
            return
        self.pub.put(rep)
        self._table()

    def log_table(self) -> None:
        if self.last_report is not None:
            log.info("\n%s\n%s\n%s", format_table(self.last_report), format_outages(self.last_report), self.counters)

    def spin_once(self, period: float = 0.02) -> None:
        time.sleep(period)  # metrics are not latency-critical: batch whatever arrived
        self.ingest()
        self._publish()

    def close(self) -> None:
        self.ingest()
        self.log_table()
        undeclare(*self.subs, self.token, self.status)


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser("odomlearn metrics", "Rolling Segment Error and m-ATE of every odometry source vs VIO.")
    p.add_argument("--window", type=float, default=60.0, help="rolling window for SE, seconds of sensor time")
    p.add_argument(
        "--segment-lengths",
        default=",".join(f"{L:g}" for L in DEFAULT_LENGTHS),
        help="comma-separated segment lengths in metres",
    )
    p.add_argument("--rate", type=float, default=1.0, help="reports per second (wall clock)")
    p.add_argument("--table-every", type=float, default=10.0, help="seconds between logged tables")
    p.add_argument(
        "--outage-min", type=float, default=5.0, help="outages at least this long (s) are listed with their end errors"
    )
    cli.add_stream_key(p)
    return p


def parse_lengths(text: str) -> tuple[float, ...]:
    lengths = tuple(float(v) for v in text.split(",") if v.strip())
    if not lengths or min(lengths) <= 0:
        raise argparse.ArgumentTypeError("segment lengths must be positive metres")
    return lengths


def main(argv: list[str] | None = None) -> int:
    args = cli.parse_args(build_parser(), argv)
    stream_key = cli.stream_key_from(args, "odomlearn metrics")
    return run_node(
        args,
        lambda session: Metrics(
            session,
            zconf.keys_from(args),
            window_s=args.window,
            lengths=parse_lengths(args.segment_lengths),
            table_every=args.table_every,
            rate=args.rate,
            outage_min=args.outage_min,
            stream_key=stream_key,
        ),
    )

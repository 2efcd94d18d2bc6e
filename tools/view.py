"""`odomlearn view`: a live picture of one robot in rerun (docs/view.md).

Subscribes to the fused samples (their VIO labels are the reference path), the four odometries and
the metrics reports through validated Inboxes (bounded, drops counted, MAC-checked with
--stream-key, order-checked like every other consumer), asks inference for its status about once a
second, and logs to rerun: the paths in the odom frame with the current poses, the fused odometry's
95 % covariance ellipse, each outage's stretch highlighted with its end-of-outage errors, and time
series of every source's error against VIO, the rolling SE, the model version and inference's
shed/late counters and latency. A native viewer opens where there is a display; otherwise the web
viewer is served on localhost and its URL printed; --save writes the session to an .rrd file.

The Zenoh callbacks only validate and enqueue (Inbox), and the inboxes shed their oldest message
when full: a slow viewer loses view updates, never slows the services.
"""

from __future__ import annotations

import argparse
import collections
import logging
import math
import os
import threading
import time
import urllib.parse
from typing import Annotated

import numpy as np
import pydantic
import rerun as rr
import rerun.blueprint as rrb
import zenoh
from pydantic import BaseModel, ConfigDict, Field

from odomlearn.common.runtime import cli, zconf
from odomlearn.common.runtime.client import query_status
from odomlearn.common.runtime.lifecycle import run_node
from odomlearn.common.runtime.node import Counters, Every, Inbox, SequenceGuard, StreamLiveness, source_is
from odomlearn.common.wire.keys import ODOM_NAMES, ODOM_SOURCES, Keys, check_chunk
from odomlearn.common.wire.messages import FusedSample, MetricsReport, Odometry
from odomlearn.common.wire.streamkey import StreamKey

log = logging.getLogger("odomlearn.view")

APP_ID = "odomlearn-view"
#: χ²(2 DOF) at 95 %: the x–y ellipse that holds 95 % of a Gaussian position error.
CHI2_2D_95 = 5.991
# Colours per path (RGB); VIO is near-white since the viewer's background is dark.
COLORS = {
    "vio": (235, 235, 235),
    "fused": (44, 190, 44),
    "corrected": (50, 140, 230),
    "ekf": (230, 60, 60),
    "wheel": (160, 160, 160),
    "outage": (255, 150, 0),
}
PATHS = ("vio", *(ODOM_NAMES[s] for s in ODOM_SOURCES))
# Heights above the plane [m], so that seen from above the fused path is drawn over VIO (which it follows
# exactly while VIO is healthy) and the outage stretches over both.
Z = {"vio": 0.0, "wheel": 0.002, "ekf": 0.004, "corrected": 0.006, "fused": 0.008, "outage": 0.012}
BACKGROUND = (32, 32, 36)  # the paths panel's, in the light theme too: VIO is drawn near-white
DEFAULT_WEB_PORT, DEFAULT_GRPC_PORT = 9090, 9876


def web_url(web_port: int, grpc_port: int, host: str = "127.0.0.1") -> str:
    """The web viewer's address, told where its data comes from (the relay the view logs to)."""
    return f"http://{host}:{web_port}/?url={urllib.parse.quote(relay_uri(grpc_port, host), safe='')}"


def relay_uri(grpc_port: int, host: str = "127.0.0.1") -> str:
    return f"rerun+http://{host}:{grpc_port}/proxy"


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def viewer_mode(requested: str) -> str:
    """auto → native with a display, else web."""
    if requested != "auto":
        return requested
    return "native" if has_display() else "web"


class Polyline:
    """A path thinned as it grows: a point is kept when it is ``min_step`` from the last kept one; past
    ``cap`` points every other one is dropped and the step doubles. Each log of the whole path then
    costs at most ``cap`` points however long the drive, and the newest pose is drawn separately."""

    def __init__(self, min_step: float = 0.02, cap: int = 4000) -> None:
        self.min_step, self.cap = min_step, cap
        self.pts: list[tuple[float, float]] = []
        self.dirty = False

    def add(self, x: float, y: float) -> None:
        if self.pts:
            lx, ly = self.pts[-1]
            if math.hypot(x - lx, y - ly) < self.min_step:
                return
        self.pts.append((x, y))
        self.dirty = True
        if len(self.pts) > self.cap:
            last = self.pts[-1]
            self.pts = self.pts[::2]
            if self.pts[-1] != last:
                self.pts.append(last)
            self.min_step *= 2.0

    def array3(self, z: float = 0.0) -> np.ndarray:
        a = np.full((len(self.pts), 3), z, dtype=np.float32)
        if self.pts:
            a[:, :2] = self.pts
        return a


def wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def ellipse_points(cx: float, cy: float, cov_xy: tuple[float, float, float], n: int = 48) -> np.ndarray:
    """The closed 95 % ellipse of a 2×2 covariance (xx, xy, yy) around (cx, cy), as n+1 points (z = 0)."""
    xx, xy, yy = cov_xy
    vals, vecs = np.linalg.eigh(np.array([[xx, xy], [xy, yy]], dtype=float))
    radii = np.sqrt(np.clip(vals, 0.0, None) * CHI2_2D_95)
    t = np.linspace(0.0, 2.0 * math.pi, n + 1)
    circle = np.stack([np.cos(t) * radii[0], np.sin(t) * radii[1]])
    pts = (vecs @ circle).T + (cx, cy)
    return np.column_stack([pts, np.zeros(n + 1)]).astype(np.float32)


class _Status(BaseModel):
    """The part of inference's status answer the view plots; any other field is ignored, and one of these
    with the wrong type or out of bounds makes the whole answer unused (it is a network input too)."""

    model_config = ConfigDict(extra="ignore", allow_inf_nan=False, strict=True)
    samples: dict[str, Annotated[int, Field(ge=0, le=2**63 - 1)]] = {}
    model_version: Annotated[int, Field(ge=-1, le=2**63 - 1)] = -1
    model_latency: dict[str, Annotated[float, Field(ge=0.0, le=1e9)] | None] | None = None
    step_time: dict[str, Annotated[float, Field(ge=0.0, le=1e9)] | None] | None = None


def parse_status(body: dict | None) -> _Status | None:
    if body is None:
        return None
    try:
        return _Status.model_validate(body)
    except pydantic.ValidationError as exc:
        log.debug("unusable inference status: %s", exc.errors()[0].get("msg"))
        return None


class ViewLogger:
    """Turns validated messages of one robot into rerun logs; no Zenoh in here, so it is driven
    directly by tests. ``clock`` is wall time (the ``wall`` timeline, and what the path and pose
    updates are throttled by); the ``stamp`` timeline is the samples' sensor time in seconds."""

    def __init__(
        self,
        rec: rr.RecordingStream,
        robot: str,
        *,
        path_every: float = 1.0,
        pose_every: float = 0.2,
        series_every: float = 0.5,
        ellipse_every: float = 1.0,
        path_cap: int = 4000,
        clock=time.time,
    ) -> None:
        self.rec, self.robot, self.clock, self.series_every = rec, robot, clock, series_every
        self.path_every, self.pose_every, self.ellipse_every, self.path_cap = (
            path_every,
            pose_every,
            ellipse_every,
            path_cap,
        )
        self.world, self.plots, self.logs = f"world/{robot}", f"plots/{robot}", f"log/{robot}"
        self.counts: collections.Counter[str] = collections.Counter()
        self.stream: int | None = None
        self.resets = 0
        self._styled: set[str] = set()
        self._reset_state()
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    # -- state ------------------------------------------------------------------------------
    def _reset_state(self) -> None:
        self.paths = {name: Polyline(cap=self.path_cap) for name in PATHS}
        self.poses: dict[str, tuple[float, float, float]] = {}
        self.labels: collections.OrderedDict[int, tuple[float, float, float]] = collections.OrderedDict()
        self.pending: dict[str, collections.OrderedDict[int, tuple[int, tuple[float, float, float]]]] = {
            name: collections.OrderedDict() for name in PATHS[1:]
        }
        self.newest_seq = -1
        self.stamp_s = 0.0
        self.series: dict[str, list[tuple[float, float, float]]] = collections.defaultdict(list)
        self.cov: tuple[float, float, float] | None = None
        self.in_outage = False
        self.outages: list[Polyline] = []
        self.outage_ends: list[dict] = []  # {"end_stamp", "x", "y", "label"}
        self.outage_dirty = False
        self.reported: set[tuple[int, int]] = set()
        self.outage_no = 0
        self._next_path = self._next_pose = self._next_series = 0.0
        self._next_ellipse_stamp = 0.0

    def _admit_stream(self, stream: int) -> bool:
        """A newer stream id (a restarted bridge: ids grow with its start time) resets the robot's
        picture; a message of an older one, still queued in another inbox, is left out."""
        if self.stream is None:
            self.stream = stream
            return True
        if stream == self.stream:
            return True
        if stream < self.stream:
            self.counts["stale_stream"] += 1
            return False
        log.info("%s: new stream %d (was %d): the paths start again", self.robot, stream, self.stream)
        self.flush(force=True)
        self.stream = stream
        self.resets += 1
        self._reset_state()
        self._set_time(0.0)
        for entity in self.entities():  # one flat clear each (recursive clears are deprecated in rerun)
            self.rec.log(entity, rr.Clear(recursive=False))
        return True

    def entities(self) -> list[str]:
        """The spatial entities of the robot, which a new stream clears."""
        w = self.world
        return [
            *(f"{w}/path/{p}" for p in PATHS),
            *(f"{w}/pose/{p}" for p in PATHS),
            f"{w}/ellipse/fused",
            f"{w}/outages",
            f"{w}/outage_ends",
        ]

    def _set_time(self, stamp_s: float | None = None) -> float:
        now = self.clock()
        self.rec.set_time("wall", timestamp=now)
        self.rec.set_time("stamp", duration=self.stamp_s if stamp_s is None else stamp_s)
        return now

    def _scalar(self, entity: str, value: float, color: tuple[int, int, int] | None = None, name: str = "") -> None:
        if entity not in self._styled:
            self._styled.add(entity)
            self.rec.log(entity, rr.SeriesLines(colors=[color or (200, 200, 200)], names=[name or entity]), static=True)
        self.series[entity].append((self.clock(), self.stamp_s, value))

    # -- inputs ------------------------------------------------------------------------------
    def on_sample(self, s: FusedSample) -> None:
        if not self._admit_stream(s.stream):
            return
        self.counts["samples"] += 1
        self.stamp_s = s.stamp * 1e-9
        self.newest_seq = max(self.newest_seq, s.seq)
        pose = s.label_pose()
        if pose is None:
            return
        self.labels[s.seq] = pose
        while len(self.labels) > 2000:  # odometry arrives within a few samples of its own
            self.labels.popitem(last=False)
        self.paths["vio"].add(pose[0], pose[1])
        self.poses["vio"] = pose
        for name, waiting in self.pending.items():
            if (hit := waiting.pop(s.seq, None)) is not None:
                self._error(name, pose, hit[1])

    def on_odometry(self, o: Odometry) -> None:
        if not self._admit_stream(o.stream):
            return
        name = ODOM_NAMES[o.source]
        self.counts[name] += 1
        pose = (o.pose.x, o.pose.y, o.pose.theta)
        prev = self.poses.get(name)
        self.paths[name].add(pose[0], pose[1])
        self.poses[name] = pose
        label = self.labels.get(o.seq)
        if label is not None:
            self._error(name, label, pose)
        elif o.seq > self.newest_seq:  # its sample has not arrived yet: join when it does
            waiting = self.pending[name]
            waiting[o.seq] = (o.seq, pose)
            while len(waiting) > 200:
                waiting.popitem(last=False)
        if o.source == "fused":
            self._on_fused(o, pose, prev)

    def _on_fused(self, o: Odometry, pose: tuple[float, float, float], prev: tuple[float, float, float] | None) -> None:
        c = o.covariance
        self.cov = (c[0], c[1], c[4])
        outage = o.driven_by != "vio"
        if outage and not self.in_outage:
            line = Polyline(min_step=0.01, cap=self.path_cap)
            if prev is not None:  # the pose before it, so the stretch joins the path
                line.add(prev[0], prev[1])
            self.outages.append(line)
        if outage:
            self.outages[-1].add(pose[0], pose[1])
            self.outage_dirty = True
        elif self.in_outage:
            # Unlabelled until the metrics report gives its errors; one shorter than its --outage-min stays so.
            self.outage_ends.append({"end_stamp": o.stamp, "x": pose[0], "y": pose[1], "label": ""})
            self.outage_dirty = True
        self.in_outage = outage
        self._scalar(f"{self.plots}/vio_age", o.vio_age or 0.0, COLORS["outage"], "fused: s since VIO")
        if o.stamp * 1e-9 >= self._next_ellipse_stamp:  # every second of sensor time
            self._next_ellipse_stamp = o.stamp * 1e-9 + self.ellipse_every
            self._set_time(o.stamp * 1e-9)
            self.rec.log(
                f"{self.world}/ellipse/fused",
                rr.LineStrips3D(
                    [ellipse_points(pose[0], pose[1], self.cov)],
                    colors=[COLORS["fused"]],
                    radii=rr.Radius.ui_points(1.5),
                ),
            )

    def _error(self, name: str, label: tuple[float, float, float], pose: tuple[float, float, float]) -> None:
        self._scalar(
            f"{self.plots}/error_xy/{name}", math.hypot(pose[0] - label[0], pose[1] - label[1]), COLORS[name], name
        )
        self._scalar(f"{self.plots}/error_theta/{name}", abs(wrap(pose[2] - label[2])), COLORS[name], name)

    def on_metrics(self, r: MetricsReport) -> None:
        self.counts["metrics"] += 1
        for src, m in r.sources.items():
            name = ODOM_NAMES[src]
            if m.se_xy is not None:
                self._scalar(f"{self.plots}/se_xy/{name}", m.se_xy, COLORS[name], name)
            if m.se_theta is not None:
                self._scalar(f"{self.plots}/se_theta/{name}", m.se_theta, COLORS[name], name)
        self._scalar(f"{self.plots}/model_version", float(r.model_version), (200, 120, 255), "model version")
        self._scalar(f"{self.plots}/outage_s", r.outage_s, COLORS["outage"], "time in outage [s]")
        for out in r.outages:
            key = (out.start, out.end)
            if key in self.reported:
                continue
            self.reported.add(key)
            # In the order of the demo's outage lines (common/odometry/tables.py).
            errs = ", ".join(
                f"{ODOM_NAMES[s]} {out.errors[s].xy:.3f} m/{out.errors[s].theta:.3f} rad"
                for s in ("fused", "ekf", "wheel", "model")
                if s in out.errors
            )
            nees = out.errors.get("fused")
            held = "" if nees is None or nees.nees is None else f"; fused NEES {nees.nees:.1f}"
            self.outage_no += 1  # the report lists only outages ≥ outage_min_s: numbered as the view saw them
            text = f"outage {self.outage_no}: {out.duration_s:.1f} s, {out.distance_m:.1f} m: {errs}{held}"
            self._set_time(out.end * 1e-9)
            self.rec.log(f"{self.logs}/outages", rr.TextLog(text, level="INFO"))
            # The label goes to the end of the matching outage on the map (its first VIO pose after).
            end = min(self.outage_ends, key=lambda e: abs(e["end_stamp"] - out.end), default=None)
            if end is not None and abs(end["end_stamp"] - out.end) < 2e9:
                end["label"] = text
                self.outage_dirty = True

    def on_status(self, st: _Status) -> None:
        self.counts["status"] += 1
        smp = st.samples
        for k in ("shed", "late", "unpublished"):
            if k in smp:
                self._scalar(f"{self.plots}/inference/{k}", float(smp[k]), None, f"inference samples {k}")
        lat = st.model_latency or {}
        for k in ("p50_ms", "p99_ms"):
            if lat.get(k) is not None:
                self._scalar(f"{self.plots}/latency/model_{k}", float(lat[k]), None, f"model {k}")  # type: ignore[arg-type]
        step = st.step_time or {}
        if step.get("p99_ms") is not None:
            self._scalar(f"{self.plots}/latency/step_p99_ms", float(step["p99_ms"]), None, "step p99_ms")  # type: ignore[arg-type]

    def on_view_counters(self, counters: dict[str, int]) -> None:
        """The view's own inboxes: what it shed and rejected (never the services' loss)."""
        shed = sum(v for k, v in counters.items() if k.endswith(":shed"))
        rejected = sum(v for k, v in counters.items() if ":rejected:" in k)
        self._scalar(f"{self.plots}/view/shed", float(shed), None, "view shed")
        self._scalar(f"{self.plots}/view/rejected", float(rejected), None, "view rejected")

    # -- output ------------------------------------------------------------------------------
    def flush(self, force: bool = False) -> None:
        """Sends what has accumulated: time series every call (one batch per entity), the paths and
        poses when their period has passed (or force)."""
        now = self.clock()
        # Batched: each send is one chunk in the viewer, and thousands of tiny chunks make it lag.
        if not force and now < self._next_series:
            return self._spatial(now, force)
        self._next_series = now + self.series_every
        for entity, rows in self.series.items():
            if rows:
                a = np.asarray(rows, dtype=float)
                self.rec.send_columns(
                    entity,
                    indexes=[rr.TimeColumn("wall", timestamp=a[:, 0]), rr.TimeColumn("stamp", duration=a[:, 1])],
                    columns=rr.Scalars.columns(scalars=a[:, 2]),
                )
                rows.clear()
        self._spatial(now, force)

    def _spatial(self, now: float, force: bool) -> None:
        if force or now >= self._next_pose:
            self._next_pose = now + self.pose_every
            self._log_poses()
        if force or now >= self._next_path:
            self._next_path = now + self.path_every
            self._log_paths()

    def _log_poses(self) -> None:
        if not self.poses:
            return
        self._set_time()
        for name, (x, y, th) in self.poses.items():
            self.rec.log(
                f"{self.world}/pose/{name}",
                rr.Arrows3D(
                    origins=[[x, y, Z[name]]],
                    vectors=[[0.5 * math.cos(th), 0.5 * math.sin(th), 0.0]],
                    colors=[COLORS[name]],
                    radii=rr.Radius.ui_points(3.0),
                ),
            )

    def _log_paths(self) -> None:
        self._set_time()
        for name, line in self.paths.items():
            if line.dirty:
                line.dirty = False
                width = 2.5 if name in ("vio", "fused") else 1.5
                self.rec.log(
                    f"{self.world}/path/{name}",
                    rr.LineStrips3D([line.array3(Z[name])], colors=[COLORS[name]], radii=rr.Radius.ui_points(width)),
                )
        if self.outage_dirty:
            self.outage_dirty = False
            if self.outages:
                self.rec.log(
                    f"{self.world}/outages",
                    rr.LineStrips3D(
                        [o.array3(Z["outage"]) for o in self.outages],
                        colors=[COLORS["outage"]],
                        radii=rr.Radius.ui_points(5.0),
                    ),
                )
            if self.outage_ends:
                self.rec.log(
                    f"{self.world}/outage_ends",
                    rr.Points3D(
                        [[e["x"], e["y"], Z["outage"]] for e in self.outage_ends],
                        colors=[COLORS["outage"]],
                        radii=rr.Radius.ui_points(6.0),
                        labels=[e["label"] for e in self.outage_ends],
                    ),
                )


def blueprint(robots: str | list[str], window_s: float = 120.0) -> rrb.Blueprint:
    """The first screen: the paths seen from above on the left, the time series of the last window_s
    seconds (wall clock) on the right; one tab per robot when there are several."""
    if isinstance(robots, str):
        return rrb.Blueprint(robot_layout(robots, window_s), collapse_panels=True)
    return rrb.Blueprint(rrb.Tabs(*(robot_layout(r, window_s) for r in robots)), collapse_panels=True)


def robot_layout(robot: str, window_s: float = 120.0) -> rrb.Horizontal:
    p = f"plots/{robot}"
    recent = rrb.VisibleTimeRange(
        "wall",
        start=rrb.TimeRangeBoundary.cursor_relative(seconds=-window_s),
        end=rrb.TimeRangeBoundary.cursor_relative(),
    )

    def series(name: str, origin: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(name=name, origin=origin, time_ranges=recent)

    return rrb.Horizontal(
        rrb.Vertical(
            rrb.Spatial3DView(
                name=f"{robot}: paths in odom (VIO white, fused green, corrected blue, EKF red, wheel grey)",
                origin="world",
                contents=f"world/{robot}/**",
                # From above, y up on screen, following the fused pose: the odom frame as a map about 12 m across.
                eye_controls=rrb.EyeControls3D(
                    position=[0.0, -0.01, 10.0],
                    look_target=[0, 0, 0],
                    eye_up=[0, 1, 0],
                    tracking_entity=f"world/{robot}/pose/fused",
                ),
                line_grid=rrb.LineGrid3D(visible=True, spacing=1.0, color=(70, 70, 76)),
                background=BACKGROUND,
            ),
            rrb.TextLogView(name="outages: error at their end (metrics)", origin=f"log/{robot}"),
            row_shares=[5, 1],
        ),
        rrb.Vertical(
            series("position error vs VIO [m]", f"{p}/error_xy"),
            series("heading error vs VIO [rad]", f"{p}/error_theta"),
            series("rolling SE_xy [m] (metrics)", f"{p}/se_xy"),
            series("rolling SE_θ [rad] (metrics)", f"{p}/se_theta"),
            rrb.Horizontal(
                series("model version", f"{p}/model_version"),
                series("inference shed/late/unpublished", f"{p}/inference"),
                series("inference latency [ms]", f"{p}/latency"),
            ),
        ),
        column_shares=[3, 2],
        name=robot,
    )


class StatusPoller:
    """Asks inference for its status about once a second on its own thread: a query that waits for a
    restarting service must not hold the loop that drains the inboxes."""

    def __init__(self, session: zenoh.Session, keys: Keys, every: float = 1.0) -> None:
        self.session, self.keys, self.every = session, keys, every
        self.latest: _Status | None = None
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="view-status", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.wait(self.every):
            try:
                st = parse_status(query_status(self.session, self.keys, "inference", timeout=0.8))
            except zenoh.ZError:  # the session is closing
                return
            if st is not None:
                with self.lock:
                    self.latest = st

    def take(self) -> _Status | None:
        with self.lock:
            st, self.latest = self.latest, None
        return st

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2.0)


class View:
    """The node: the inboxes of one robot, drained into a ViewLogger (and a Foxglove server) each spin."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        logger: ViewLogger,
        stream_key: StreamKey | None = None,
        *,
        status_every: float = 1.0,
        duration: float | None = None,
        maxsize: int = 2000,
        extra_sinks: list | None = None,
        subscribe: bool = True,
    ) -> None:
        self.keys, self.logger = keys, logger
        self.sinks = extra_sinks or []
        self.counters = Counters()
        self.deadline = None if duration is None else time.monotonic() + duration
        live = StreamLiveness(session, keys)
        signed = stream_key is not None
        samples = SequenceGuard(self.counters, "fused:", liveness=live, authenticated=signed)
        # "newest": a view that falls behind sheds its oldest messages (counted), it never pushes back.
        self.fused = Inbox(
            FusedSample,
            self.counters,
            name="fused",
            robot=keys.robot,
            maxsize=maxsize,
            policy="newest",
            guard=samples,
            auth=stream_key,
        )
        self.odom = {
            src: Inbox(
                Odometry,
                self.counters,
                name=f"odom/{src}",
                robot=keys.robot,
                maxsize=maxsize,
                policy="newest",
                guard=SequenceGuard(
                    self.counters, f"odom/{src}:", liveness=live, ceiling=samples.ceiling, authenticated=signed
                ),
                check=source_is(src),
                auth=stream_key,
            )
            for src in ODOM_SOURCES
        }
        # Metrics reports carry no MAC (the metrics service signs nothing): validated, robot-checked.
        self.metrics = Inbox(
            MetricsReport, self.counters, name="metrics", robot=keys.robot, maxsize=100, policy="newest"
        )
        self.subs = []
        if subscribe:  # else a MultiView feeds the inboxes from its wildcard subscriptions
            self.subs = [session.declare_subscriber(keys.fused, self.fused)]
            self.subs += [session.declare_subscriber(keys.odom(s), self.odom[s]) for s in ODOM_SOURCES]
            self.subs.append(session.declare_subscriber(keys.metrics, self.metrics))
        self.token = session.liveliness().declare_token(keys.alive("view"))
        self.status = StatusPoller(session, keys, status_every)
        self._counters_every = Every(1.0, lambda: self.logger.on_view_counters(self.counters.snapshot()))
        self._report = Every(30.0, lambda: log.info("view: %s | %s", dict(self.logger.counts), self.counters))
        self.first_path_at: float | None = None
        self._started, self._cpu0 = time.monotonic(), time.process_time()

    def handlers(self):
        """Every consumer of the validated messages: the rerun logger and any extra sink (Foxglove)."""
        return [self.logger, *self.sinks]

    def drain(self) -> int:
        n = 0
        sinks = self.handlers()
        for s in self.fused.drain():
            for h in sinks:
                h.on_sample(s)
            n += 1
        for inbox in self.odom.values():
            for o in inbox.drain():
                for h in sinks:
                    h.on_odometry(o)
                n += 1
        for r in self.metrics.drain():
            for h in sinks:
                h.on_metrics(r)
        if (st := self.status.take()) is not None:
            for h in sinks:
                h.on_status(st)
        return n

    def spin_once(self, period: float = 0.1) -> bool:
        time.sleep(period)  # batch 100 ms of messages per rerun log: cheaper than one log per message
        return self.step()

    def step(self) -> bool:
        self.drain()
        self._counters_every()
        for h in self.handlers():
            h.flush()
        if self.first_path_at is None and any(p.pts for p in self.logger.paths.values()):
            self.first_path_at = time.monotonic()
            log.info("first trajectory logged%s", "" if self.subs else f" ({self.keys.robot})")
        self._report()
        return self.deadline is None or time.monotonic() < self.deadline

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        self.status.close()
        self.drain()
        for h in self.handlers():
            h.flush(force=True)
        for sink in self.sinks:
            sink.close()
        self.token.undeclare()
        wall, cpu = time.monotonic() - self._started, time.process_time() - self._cpu0
        log.info(
            "view closed after %.0f s, %.1f s of CPU (%.1f %% of one core): %s | %s",
            wall,
            cpu,
            100.0 * cpu / max(wall, 1e-9),
            dict(self.logger.counts),
            self.counters,
        )


class MultiView:
    """`--robot '*'`: one View per robot that shows up on the wildcard keys (at most ``max_robots``), each
    with its own entity tree, inboxes, guards and status queries. A new robot's View is made in the loop
    (it declares a token and starts a thread: never inside a Zenoh callback); the messages that arrive
    before it are left out, counted ``new_robot``."""

    def __init__(
        self,
        session: zenoh.Session,
        prefix: str,
        rec: rr.RecordingStream,
        stream_key: StreamKey | None = None,
        *,
        status_every: float = 1.0,
        duration: float | None = None,
        path_cap: int = 2000,
        max_robots: int = 16,
    ) -> None:
        self.session, self.prefix, self.rec, self.stream_key = session, prefix, rec, stream_key
        self.status_every, self.path_cap, self.max_robots = status_every, path_cap, max_robots
        self.counters = Counters()
        self.deadline = None if duration is None else time.monotonic() + duration
        self.views: dict[str, View] = {}
        self._seen: set[str] = set()
        self._lock = threading.Lock()
        source_of = {name: src for src, name in ODOM_NAMES.items()}
        n = len(prefix.split("/"))

        def route(kind: str):
            def callback(sample: zenoh.Sample) -> None:
                parts = str(sample.key_expr).split("/")
                robot = parts[n]
                v = self.views.get(robot)
                if v is None:
                    self._admit(robot)
                    return
                if kind == "fused":
                    v.fused(sample)
                elif kind == "metrics":
                    v.metrics(sample)
                elif (src := source_of.get(parts[-1])) is not None:
                    v.odom[src](sample)

            return callback

        self.subs = [
            session.declare_subscriber(f"{prefix}/*/sensors/fused", route("fused")),
            session.declare_subscriber(f"{prefix}/*/odom/*", route("odom")),
            session.declare_subscriber(f"{prefix}/*/metrics/se", route("metrics")),
        ]

    def _admit(self, robot: str) -> None:
        """In the Zenoh callback: note a robot for the loop to add (a valid key chunk, within the cap)."""
        try:
            check_chunk(robot, "robot")
        except ValueError:
            self.counters.add("rejected:robot_name")
            return
        with self._lock:
            if robot in self._seen or len(self._seen) < self.max_robots:
                self._seen.add(robot)
                self.counters.add("new_robot")
            else:
                self.counters.add("rejected:too_many_robots")

    def spin_once(self, period: float = 0.1) -> bool:
        time.sleep(period)
        with self._lock:
            new = sorted(self._seen - set(self.views))
        for robot in new:
            keys = Keys(robot=robot, prefix=self.prefix)
            logger = ViewLogger(self.rec, robot, path_cap=self.path_cap)
            self.views[robot] = View(
                self.session, keys, logger, self.stream_key, status_every=self.status_every, subscribe=False
            )
            log.info("robot %s: its own entity tree world/%s, plots/%s", robot, robot, robot)
        if new:  # one tab per robot; sending it again makes it the active layout
            self.rec.send_blueprint(blueprint(sorted(self.views)))
        for v in list(self.views.values()):
            v.step()
        return self.deadline is None or time.monotonic() < self.deadline

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        for v in self.views.values():
            v.close()
        log.info("view of %d robots closed | %s", len(self.views), self.counters)


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser("odomlearn view", "Live view of one robot's paths, errors and service health in rerun.")
    p.add_argument(
        "--viewer",
        choices=("auto", "native", "web", "none"),
        default="auto",
        help="auto: the native viewer with a display (DISPLAY/WAYLAND_DISPLAY), else the web viewer on "
        "--bind; none: only --save (default: auto)",
    )
    p.add_argument("--save", metavar="FILE.rrd", default=None, help="also write the session to this rerun file")
    p.add_argument("--bind", default="127.0.0.1", help="address the web viewer and its data relay listen on")
    p.add_argument("--web-port", type=int, default=DEFAULT_WEB_PORT, help="web viewer HTTP port")
    p.add_argument("--grpc-port", type=int, default=DEFAULT_GRPC_PORT, help="rerun data relay (gRPC) port")
    p.add_argument("--memory-limit", default="1GiB", help="the relay's buffer for late-joining web viewers")
    p.add_argument("--status-every", type=float, default=1.0, help="seconds between inference status queries")
    p.add_argument("--path-points", type=int, default=2000, help="points per path before it is thinned")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds (wall clock)")
    p.add_argument("--foxglove", action="store_true", help="also serve the streams on a Foxglove WebSocket")
    p.add_argument("--foxglove-port", type=int, default=8765, help="Foxglove WebSocket port")
    cli.add_stream_key(p)
    return p


def open_recording(args: argparse.Namespace, robot: str | list[str]) -> tuple[rr.RecordingStream, str]:
    """The recording stream and its sinks; returns what to tell the user."""
    rec = rr.RecordingStream(APP_ID)
    sinks: list = []
    mode = viewer_mode(args.viewer)
    said = ""
    if mode == "native":
        rr.spawn(port=args.grpc_port, connect=False, memory_limit=args.memory_limit, hide_welcome_screen=True)
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{args.grpc_port}/proxy"))
        said = "native viewer opened"
    elif mode == "web":
        sinks.append(rr.RelayServerSink(args.bind, args.grpc_port, server_memory_limit=args.memory_limit))
        rr.serve_web_viewer(bind_ip=args.bind, web_port=args.web_port, open_browser=False)
        said = f"live view: {web_url(args.web_port, args.grpc_port, args.bind)}"
    if args.save:
        sinks.append(rr.FileSink(args.save))
        said += ("; " if said else "") + f"saving to {args.save}"
    if not sinks:
        cli.fail("--viewer none needs --save FILE.rrd (nothing would see the view)")
    rec.set_sinks(*sinks, default_blueprint=blueprint(robot))
    rec.send_blueprint(blueprint(robot))
    return rec, said


def main(argv: list[str] | None = None) -> int:
    args = cli.parse_args(build_parser(), argv)
    every_robot = args.robot == "*"
    keys = Keys(prefix=args.prefix) if every_robot else zconf.keys_from(args)
    if every_robot and args.foxglove:
        cli.fail("--foxglove serves one robot: give --robot NAME")
    stream_key = cli.stream_key_from(args, "odomlearn view")
    if args.save and not os.path.isdir(os.path.dirname(os.path.abspath(args.save))):
        cli.fail(f"directory of --save {args.save} does not exist")
    rec, said = open_recording(args, [] if every_robot else keys.robot)
    print(said, flush=True)
    if every_robot:
        try:
            return run_node(
                args,
                lambda session: MultiView(
                    session,
                    args.prefix,
                    rec,
                    stream_key,
                    status_every=args.status_every,
                    duration=args.duration,
                    path_cap=args.path_points,
                ),
            )
        finally:
            rec.flush()
            rec.disconnect()
    logger = ViewLogger(rec, keys.robot, path_cap=args.path_points)
    extra: list = []
    if args.foxglove:
        from odomlearn.tools.view_foxglove import FoxgloveSink

        sink = FoxgloveSink(keys.robot, args.foxglove_port, args.bind, path_cap=args.path_points)
        extra.append(sink)
        print(f"foxglove: ws://{args.bind}:{sink.port} (layout: deploy/foxglove-layout.json)", flush=True)
    try:
        return run_node(
            args,
            lambda session: View(
                session,
                keys,
                logger,
                stream_key,
                status_every=args.status_every,
                duration=args.duration,
                extra_sinks=extra,
            ),
        )
    finally:
        rec.flush()
        rec.disconnect()  # writes the file's footer


if __name__ == "__main__":
    raise SystemExit(main())

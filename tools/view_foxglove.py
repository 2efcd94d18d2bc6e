"""`odomlearn view --foxglove`: the view's streams on a Foxglove WebSocket (foxglove-sdk), standard schemas.

Topics, for robot R (deploy/foxglove-layout.json arranges them):

/R/pose/<path>    foxglove.PoseInFrame, frame "odom": VIO and each odometry, every message
/R/scene          foxglove.SceneUpdate, about 1 Hz: the paths (line strips), the outage stretches, the fused
                  odometry's 95 % covariance ellipse (a line loop) and the outages' end errors (text)
/R/errors         JSON {xy: {source: m}, theta: {source: rad}}: each source against VIO, joined by seq
/R/metrics        JSON {se_xy, se_theta: {source: ...}, model_version, outage_s}: each metrics report
/R/inference      JSON {shed, late, unpublished, model_p50_ms, model_p99_ms}: inference's status, ~1 Hz

The sink gets the same validated messages as the rerun logger (tools/view.py View.drain); the SDK sends
a channel's messages only to clients subscribed to it.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import time

import foxglove
from foxglove.channels import PoseInFrameChannel, SceneUpdateChannel
from foxglove.messages import (
    Color,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    PoseInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from odomlearn.common.wire.keys import ODOM_NAMES
from odomlearn.common.wire.messages import FusedSample, MetricsReport, Odometry
from odomlearn.tools.view import COLORS, PATHS, Polyline, ellipse_points, wrap

log = logging.getLogger("odomlearn.view")

# The JSON channels: plain numbers, nested by name (the Plot panel's message paths, e.g. /R/errors.xy.ekf).
NUMBERS_SCHEMA = foxglove.Schema(
    name="odomlearn.Numbers",
    encoding="jsonschema",
    data=json.dumps({"type": "object", "additionalProperties": True}).encode(),
)
LAYOUT_ROBOT = "jackal"  # deploy/foxglove-layout.json is for the default robot: write_layout() for another


def _hex(name: str) -> str:
    r, g, b = COLORS[name]
    return f"#{r:02x}{g:02x}{b:02x}"


def layout(robot: str = LAYOUT_ROBOT):
    """The Foxglove layout of the view's topics: the 3D panel from above (paths, poses, ellipse, outages)
    beside plots of the errors against VIO, the rolling SE and inference's counters."""
    import foxglove.layouts as fl

    base = f"/{robot}"
    names = [ODOM_NAMES[s] for s in ("model", "wheel", "ekf", "fused")]

    def plot(title: str, topic: str, field: str, keys: list[str]) -> fl.SplitItem:
        series = [
            fl.PlotSeries(
                value=f"{topic}.{field}.{k}" if field else f"{topic}.{k}",
                label=k,
                enabled=True,
                color=_hex(k) if k in COLORS else None,
            )
            for k in keys
        ]
        return fl.SplitItem(content=fl.PlotPanel(title=title, config=fl.PlotConfig(paths=series, show_legend=True)))

    topics: dict[str, fl.BaseRendererTopicSettings] = {
        f"{base}/pose/{p}": fl.BaseRendererPoseTopicSettings(visible=True, type="arrow", color=_hex(p)) for p in PATHS
    }
    topics[f"{base}/scene"] = fl.BaseRendererSceneUpdateTopicSettings(visible=True)
    three = fl.ThreeDeePanel(
        title=f"{robot}: paths in odom",
        config=fl.ThreeDeeConfig(
            topics=topics,
            follow_tf="odom",
            camera_state=fl.ThreeDeeCameraState(distance=20.0, perspective=False, phi=0.0, target=(0.0, 0.0, 0.0)),
        ),
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(proportion=3, content=three),
                fl.SplitItem(
                    proportion=2,
                    content=fl.SplitContainer(
                        direction="column",
                        items=[
                            plot("position error vs VIO [m]", f"{base}/errors", "xy", names),
                            plot("heading error vs VIO [rad]", f"{base}/errors", "theta", names),
                            plot("rolling SE_xy [m]", f"{base}/metrics", "se_xy", names),
                            plot("model version", f"{base}/metrics", "", ["model_version"]),
                            plot("inference", f"{base}/inference", "", ["shed", "late", "unpublished", "model_p99_ms"]),
                        ],
                    ),
                ),
            ],
        )
    )


def write_layout(path: str, robot: str = LAYOUT_ROBOT) -> None:
    data = json.loads(layout(robot).to_json())
    with open(path, "w") as f:
        f.write(json.dumps(data, indent=2, sort_keys=True) + "\n")


def _color(name: str, a: float = 1.0) -> Color:
    r, g, b = COLORS[name]
    return Color(r=r / 255.0, g=g / 255.0, b=b / 255.0, a=a)


def _stamp(ns: int) -> Timestamp:
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _pose(x: float, y: float, theta: float) -> Pose:
    return Pose(
        position=Vector3(x=x, y=y, z=0.0),
        orientation=Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2.0), w=math.cos(theta / 2.0)),
    )


class FoxgloveSink:
    """A Foxglove WebSocket server fed with the view's validated messages."""

    def __init__(
        self, robot: str, port: int = 8765, host: str = "127.0.0.1", scene_every: float = 1.0, path_cap: int = 4000
    ) -> None:
        self.robot, self.scene_every, self.path_cap = robot, scene_every, path_cap
        self.ctx = foxglove.Context()
        self.server = foxglove.start_server(name=f"odomlearn view {robot}", host=host, port=port, context=self.ctx)
        self.port = self.server.port
        base = f"/{robot}"
        self.poses = {p: PoseInFrameChannel(f"{base}/pose/{p}", context=self.ctx) for p in PATHS}
        self.scene = SceneUpdateChannel(f"{base}/scene", context=self.ctx)
        self.errors = foxglove.Channel(
            f"{base}/errors", schema=NUMBERS_SCHEMA, message_encoding="json", context=self.ctx
        )
        self.metrics = foxglove.Channel(
            f"{base}/metrics", schema=NUMBERS_SCHEMA, message_encoding="json", context=self.ctx
        )
        self.inference = foxglove.Channel(
            f"{base}/inference", schema=NUMBERS_SCHEMA, message_encoding="json", context=self.ctx
        )
        self.stream: int | None = None
        self._reset()
        log.info("foxglove: ws://%s:%d (layout: deploy/foxglove-layout.json)", host, self.port)

    def _reset(self) -> None:
        self.paths = {p: Polyline(cap=self.path_cap) for p in PATHS}
        self.labels: collections.OrderedDict[int, tuple[float, float, float]] = collections.OrderedDict()
        self.outages: list[Polyline] = []
        self.in_outage = False
        self.ends: list[tuple[float, float, str]] = []
        self.cov: tuple[float, float, float] | None = None
        self.fused: tuple[float, float, float] | None = None
        self.stamp = 0
        self._next_scene = 0.0
        self.reported: set[tuple[int, int]] = set()

    def _admit(self, stream: int) -> bool:
        """As the rerun logger: a newer stream starts the picture again, an older one is left out."""
        if self.stream is None or stream > self.stream:
            if self.stream is not None:
                self._reset()
            self.stream = stream
        return stream == self.stream

    def on_sample(self, s: FusedSample) -> None:
        if not self._admit(s.stream):
            return
        self.stamp = s.stamp
        pose = s.label_pose()
        if pose is None:
            return
        self.labels[s.seq] = pose
        while len(self.labels) > 2000:
            self.labels.popitem(last=False)
        self.paths["vio"].add(pose[0], pose[1])
        self.poses["vio"].log(PoseInFrame(timestamp=_stamp(s.stamp), frame_id="odom", pose=_pose(*pose)))

    def on_odometry(self, o: Odometry) -> None:
        if not self._admit(o.stream):
            return
        name = ODOM_NAMES[o.source]
        pose = (o.pose.x, o.pose.y, o.pose.theta)
        self.paths[name].add(pose[0], pose[1])
        self.poses[name].log(PoseInFrame(timestamp=_stamp(o.stamp), frame_id="odom", pose=_pose(*pose)))
        label = self.labels.get(o.seq)
        if label is not None:
            self.errors.log(
                {
                    "stamp": o.stamp * 1e-9,
                    "xy": {name: math.hypot(pose[0] - label[0], pose[1] - label[1])},
                    "theta": {name: abs(wrap(pose[2] - label[2]))},
                }
            )
        if o.source == "fused":
            c = o.covariance
            self.cov, self.fused = (c[0], c[1], c[4]), pose
            outage = o.driven_by != "vio"
            if outage and not self.in_outage:
                self.outages.append(Polyline(min_step=0.01, cap=self.path_cap))
            if outage:
                self.outages[-1].add(pose[0], pose[1])
            elif self.in_outage:
                self.ends.append((pose[0], pose[1], ""))  # labelled when the metrics report gives its errors
            self.in_outage = outage

    def on_metrics(self, r: MetricsReport) -> None:
        names = {src: ODOM_NAMES[src] for src in r.sources}
        msg = {
            "stamp": r.stamp * 1e-9,
            "se_xy": {names[s]: m.se_xy for s, m in r.sources.items() if m.se_xy is not None},
            "se_theta": {names[s]: m.se_theta for s, m in r.sources.items() if m.se_theta is not None},
            "model_version": r.model_version,
            "outage_s": r.outage_s,
        }
        self.metrics.log(msg)
        for out in r.outages:
            if (out.start, out.end) in self.reported:
                continue
            self.reported.add((out.start, out.end))
            text = ", ".join(
                f"{ODOM_NAMES[s]} {out.errors[s].xy:.3f} m"
                for s in ("fused", "ekf", "wheel", "model")
                if s in out.errors
            )
            if self.ends and not self.ends[-1][2]:
                x, y, _ = self.ends[-1]
                self.ends[-1] = (x, y, f"{out.duration_s:.0f} s outage: {text}")

    def on_status(self, st) -> None:
        lat = st.model_latency or {}
        self.inference.log(
            {
                **{k: st.samples[k] for k in ("shed", "late", "unpublished") if k in st.samples},
                **{f"model_{k}": lat[k] for k in ("p50_ms", "p99_ms") if lat.get(k) is not None},
            }
        )

    def flush(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now < self._next_scene:
            return
        self._next_scene = now + self.scene_every
        ts = _stamp(self.stamp)
        entities = [
            SceneEntity(
                timestamp=ts,
                frame_id="odom",
                id=f"path/{name}",
                lines=[self._line(line.pts, name, 0.04 if name in ("vio", "fused") else 0.025)],
            )
            for name, line in self.paths.items()
            if len(line.pts) > 1
        ]
        if self.outages:
            entities.append(
                SceneEntity(
                    timestamp=ts,
                    frame_id="odom",
                    id="outages",
                    lines=[self._line(o.pts, "outage", 0.08) for o in self.outages if len(o.pts) > 1],
                    texts=[
                        TextPrimitive(
                            pose=_pose(x, y, 0.0),
                            billboard=True,
                            font_size=14.0,
                            scale_invariant=True,
                            text=t,
                            color=_color("outage"),
                        )
                        for x, y, t in self.ends
                        if t
                    ],
                )
            )
        if self.cov is not None and self.fused is not None:
            pts = ellipse_points(self.fused[0], self.fused[1], self.cov)
            entities.append(
                SceneEntity(
                    timestamp=ts,
                    frame_id="odom",
                    id="ellipse/fused",
                    lines=[self._line([(float(p[0]), float(p[1])) for p in pts], "fused", 0.02, loop=True)],
                )
            )
        if entities:
            self.scene.log(SceneUpdate(entities=entities))

    @staticmethod
    def _line(pts, name: str, thickness: float, loop: bool = False) -> LinePrimitive:
        return LinePrimitive(
            type=LinePrimitiveLineType.LineLoop if loop else LinePrimitiveLineType.LineStrip,
            pose=_pose(0.0, 0.0, 0.0),
            thickness=thickness,
            points=[Point3(x=x, y=y, z=0.0) for x, y in pts],
            color=_color(name),
        )

    def close(self) -> None:
        self.server.stop()

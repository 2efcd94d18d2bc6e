"""`odomlearn view` (tools/view.py): the message → rerun logic on its own, a real run saved to an .rrd
and read back with the rerun SDK, and the web viewer rendered by a headless Chromium."""

from __future__ import annotations

import collections
import contextlib
import importlib.util
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

rr = pytest.importorskip("rerun", reason="odomlearn view needs rerun-sdk (requirements/full.txt)")

from odomlearn.common.wire.keys import Keys  # noqa: E402
from odomlearn.common.wire.messages import (  # noqa: E402
    MetricsReport,
    OutageError,
    OutageReport,
    Pose2D,
    SourceMetrics,
)
from odomlearn.tools import view  # noqa: E402
from tests.conftest import ROOT, Collector, _free_port, alive, make_fused, make_odom, wait_for  # noqa: E402

PERIOD_NS = 40_000_000
#: Every entity the view logs for a robot that drives, loses VIO and is scored by metrics and inference.
ENTITIES = (
    [f"world/{{r}}/path/{p}" for p in view.PATHS]
    + [f"world/{{r}}/pose/{p}" for p in view.PATHS]
    + ["world/{r}/ellipse/fused", "world/{r}/outages", "world/{r}/outage_ends", "log/{r}/outages"]
    + [f"plots/{{r}}/error_{k}/{s}" for k in ("xy", "theta") for s in ("corrected", "wheel", "ekf", "fused")]
    + [f"plots/{{r}}/se_{k}/{s}" for k in ("xy", "theta") for s in ("corrected", "wheel", "ekf", "fused")]
    + ["plots/{r}/model_version", "plots/{r}/inference/shed", "plots/{r}/inference/late", "plots/{r}/vio_age"]
)


def entities(path: Path) -> collections.Counter[str]:
    """Rows per entity path of a saved view (rerun's own reader)."""
    import rerun.chunk

    rows: collections.Counter[str] = collections.Counter()
    for chunk in rerun.chunk.RrdReader(path).stream().to_chunks():
        rows[chunk.entity_path.lstrip("/")] += chunk.num_rows
    return rows


def scalars(path: Path, entity: str) -> list[float]:
    """The values of one time series of a saved view."""
    import rerun.chunk

    out: list[float] = []
    for chunk in rerun.chunk.RrdReader(path).stream().to_chunks():
        if chunk.entity_path.lstrip("/") != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        col = next(n for n in batch.schema.names if n.endswith("Scalars:scalars"))
        out += [v[0] for v in batch.column(col).to_pylist() if v]
    return out


def drive(logger: view.ViewLogger, n: int, stream: int = 7, outage=range(80, 120), wheel_drift: float = 0.002):
    """n samples of a straight drive at 1.25 m/s along x, VIO missing in `outage`; the wheel odometry
    drifts sideways by wheel_drift per sample, every other source follows VIO."""
    for i in range(n):
        dark = i in outage
        stamp = i * PERIOD_NS
        label = None if dark else Pose2D(x=0.05 * i, y=0.0, theta=0.0)
        logger.on_sample(make_fused(stream=stream, seq=i, stamp=stamp, label=label, label_valid=not dark))
        for src in ("model", "ekf"):
            logger.on_odometry(
                make_odom(stream=stream, seq=i, stamp=stamp, source=src, pose=Pose2D(x=0.05 * i, y=0.0, theta=0.0))
            )
        wheel = Pose2D(x=0.05 * i, y=wheel_drift * i, theta=0.0)
        logger.on_odometry(make_odom(stream=stream, seq=i, stamp=stamp, source="wheel", pose=wheel))
        fused = dict(driven_by="learned", vio_age=0.04 * (i - outage.start)) if dark else {}
        if not dark:
            fused = dict(driven_by="vio", vio_age=0.0, correction_pending=Pose2D(x=0.0, y=0.0, theta=0.0))
        cov = [1e-3, 2e-4, 0.0, 2e-4, 4e-3, 0.0, 0.0, 0.0, 1e-3]
        logger.on_odometry(
            make_odom(
                stream=stream,
                seq=i,
                stamp=stamp,
                source="fused",
                pose=Pose2D(x=0.05 * i, y=0.0, theta=0.0),
                covariance=cov,
                **fused,
            )
        )
        if i % 10 == 9:
            logger.flush()


def report(outage: tuple[int, int] | None = None) -> MetricsReport:
    sources = {
        s: SourceMetrics(se_xy=0.01, se_theta=0.002, n_window=10, n_segments=3, n_total=10) for s in view.ODOM_SOURCES
    }
    outages = []
    if outage is not None:
        errors = {s: OutageError(xy=0.1, theta=0.02, nees=1.5) for s in view.ODOM_SOURCES}
        outages = [
            OutageReport(
                start=outage[0] * PERIOD_NS, end=outage[1] * PERIOD_NS, duration_s=1.6, distance_m=2.0, errors=errors
            )
        ]
    return MetricsReport(
        robot="jackal",
        seq=1,
        stamp=200 * PERIOD_NS,
        window_s=60.0,
        segment_lengths=[1.0],
        sources=sources,
        model_version=4,
        outage_s=1.6,
        n_outages=len(outages),
        outages=outages,
    )


def saved_logger(path: Path, **kw) -> tuple[rr.RecordingStream, view.ViewLogger, list[float]]:
    rec = rr.RecordingStream("test-view")
    rec.set_sinks(rr.FileSink(str(path)))
    clock = [1_000_000.0]
    logger = view.ViewLogger(rec, "jackal", clock=lambda: clock[0], **kw)
    return rec, logger, clock


def memory_logger() -> view.ViewLogger:
    """A logger whose recording stays in memory (rerun's in-memory sink)."""
    rec = rr.RecordingStream("test-view")
    rr.memory_recording(recording=rec)
    return view.ViewLogger(rec, "jackal")


def close(rec: rr.RecordingStream, logger: view.ViewLogger) -> None:
    logger.flush(force=True)
    rec.flush()
    rec.disconnect()


def test_messages_become_paths_errors_outages_and_series(tmp_path):
    path = tmp_path / "view.rrd"
    rec, logger, _ = saved_logger(path)
    drive(logger, 200)
    logger.on_metrics(report(outage=(80, 120)))
    logger.on_status(view.parse_status({"samples": {"shed": 2, "late": 5}, "model_latency": {"p50_ms": 0.4}}))
    close(rec, logger)
    rows = entities(path)
    missing = [e.format(r="jackal") for e in ENTITIES if e.format(r="jackal") not in rows]
    assert not missing, (missing, sorted(rows))
    # Joined by seq with the VIO labels: the wheel's sideways drift is its error; no error while VIO is out.
    wheel = scalars(path, "plots/jackal/error_xy/wheel")
    assert len(wheel) == 160
    assert wheel[-1] == pytest.approx(0.002 * 199)
    assert max(scalars(path, "plots/jackal/error_xy/ekf")) == pytest.approx(0.0)
    assert scalars(path, "plots/jackal/inference/late") == [5.0]
    assert scalars(path, "plots/jackal/latency/model_p50_ms") == [pytest.approx(0.4)]
    assert scalars(path, "plots/jackal/model_version") == [4.0]
    # The outage: one highlighted stretch, its end labelled with the errors the metrics report gives.
    assert len(logger.outages) == 1 and len(logger.outages[0].pts) >= 40
    (end,) = logger.outage_ends
    assert end["x"] == pytest.approx(0.05 * 120)
    assert end["label"].startswith("outage 1: 1.6 s, 2.0 m: fused 0.100 m/0.020 rad, ekf")
    assert "fused NEES 1.5" in end["label"]


def test_an_outage_report_is_shown_once():
    logger = memory_logger()
    drive(logger, 130)
    logger.on_metrics(report(outage=(80, 120)))
    logger.on_metrics(report(outage=(80, 120)))
    assert logger.outage_no == 1


def test_a_newer_stream_starts_the_paths_again_an_older_one_is_left_out(tmp_path):
    rec, logger, _ = saved_logger(tmp_path / "v.rrd")
    drive(logger, 50, stream=7, outage=range(0))
    assert len(logger.paths["vio"].pts) == 50
    drive(logger, 5, stream=9, outage=range(0))
    assert logger.resets == 1 and logger.stream == 9
    assert len(logger.paths["vio"].pts) == 5 and len(logger.paths["wheel"].pts) == 5
    logger.on_odometry(make_odom(stream=7, seq=60, source="wheel", pose=Pose2D(x=9.0, y=9.0, theta=0.0)))
    assert logger.counts["stale_stream"] == 1 and logger.poses["wheel"][0] != 9.0
    close(rec, logger)


def test_odometry_before_its_sample_is_joined_when_the_sample_comes():
    logger = memory_logger()
    logger.on_odometry(make_odom(seq=3, source="wheel", pose=Pose2D(x=1.0, y=2.3, theta=0.6)))
    assert not logger.series
    logger.on_sample(make_fused(seq=3))  # label (1, 2, 0.5)
    rows = logger.series["plots/jackal/error_xy/wheel"]
    assert [r[2] for r in rows] == [pytest.approx(0.3)]
    assert [r[2] for r in logger.series["plots/jackal/error_theta/wheel"]] == [pytest.approx(0.1)]


def test_the_ellipse_holds_95_percent():
    pts = view.ellipse_points(1.0, 2.0, (4.0, 0.0, 1.0))
    r = pts[:, :2] - (1.0, 2.0)
    assert np.max(np.abs(r[:, 0])) == pytest.approx(math.sqrt(view.CHI2_2D_95 * 4.0), rel=1e-3)
    assert np.max(np.abs(r[:, 1])) == pytest.approx(math.sqrt(view.CHI2_2D_95 * 1.0), rel=1e-2)
    assert np.allclose(pts[0], pts[-1])  # closed


def test_a_long_path_is_thinned_to_its_cap():
    line = view.Polyline(min_step=0.01, cap=100)
    for i in range(10_000):
        line.add(0.01 * i, 0.0)
    assert len(line.pts) <= 101 and line.pts[0] == (0.0, 0.0)
    assert 99.99 - line.pts[-1][0] < line.min_step  # the newest point lags by less than one step


def test_a_status_answer_is_validated_before_use():
    assert view.parse_status({"samples": {"shed": 1}, "anything": "else"}).samples == {"shed": 1}
    assert view.parse_status({"samples": {"shed": "1"}}) is None  # a string is not a count
    assert view.parse_status({"samples": {"shed": -1}}) is None
    assert view.parse_status({"model_latency": {"p50_ms": float("nan")}}) is None
    assert view.parse_status(None) is None


def test_the_blueprint_and_the_web_address():
    assert isinstance(view.blueprint("jackal"), rr.blueprint.Blueprint)
    assert view.web_url(9090, 9876) == "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy"


# ---------------------------------------------------------------------------------------------
# Real runs: router, inference, metrics and a simulated bridge (no trainer: the corrected odometry
# runs on its gyro-wheel fallback, which is all the view needs), with the run's stream key.
# ---------------------------------------------------------------------------------------------


def start_system(services, outage: str = "8:4", duration: str = "30", speed: str = "4") -> None:
    services.start("inference")
    services.start("metrics", "--window", "30", "--segment-lengths", "0.5,1", "--outage-min", "2")
    services.start("sensor_bridge", "--duration", duration, "--speed", speed, "--vio-outage", outage)


def start_view(services, *args: str):
    return services.start("view", *args, module="odomlearn.tools.view")


@pytest.mark.integration
def test_a_saved_real_run_holds_every_entity(services, client, tmp_path, stream_key):
    rrd = tmp_path / "run.rrd"
    fox = _free_port()
    start_view(services, "--viewer", "none", "--save", str(rrd), "--foxglove", "--foxglove-port", str(fox))
    keys = Keys(services.robot)
    wait_for(lambda: "view" in alive(client, keys), 30, what="the view's token")
    reports = Collector(client, keys.metrics, MetricsReport)
    start_system(services)
    wait_for(lambda: any(r.outages for r in reports.all()), 40, interval=0.2, what="a report with the outage")
    time.sleep(1.5)  # the view's next batch and status poll
    if importlib.util.find_spec("foxglove") is not None:  # --foxglove beside it: the robot's topics advertised
        import json

        from websockets.sync.client import connect

        with connect(f"ws://127.0.0.1:{fox}", subprotocols=["foxglove.sdk.v1"]) as ws:
            topics: set[str] = set()
            while f"/{services.robot}/scene" not in topics:
                msg = json.loads(ws.recv(timeout=10))
                topics |= {c["topic"] for c in msg.get("channels", [])}
        assert f"/{services.robot}/pose/vio" in topics
    assert services.stop("view") == 0, services.log("view")
    rows = entities(rrd)
    r = services.robot
    missing = [e.format(r=r) for e in ENTITIES if e.format(r=r) not in rows]
    assert not missing, (missing, sorted(rows), services.log("view")[-2000:])
    assert rows[f"plots/{r}/error_xy/wheel"] > 100
    assert "rejected" not in services.log("view").split("view closed after")[-1], services.log("view")[-1500:]


def panel_pixels(img, left: float = 0.55, top: float = 0.1, bottom: float = 0.75) -> tuple[int, int, int]:
    """(samples, of the panel's dark background, of the saturated path colours: fused, corrected, EKF)
    inside the paths panel (the blueprint's left column, above the outage log), every other row and
    column: the plots' legends and lines, and the light page of a viewer still starting, do not count."""
    px, (w, h) = img.load(), img.size
    colors = [view.COLORS[p] for p in ("fused", "corrected", "ekf")]

    def near(p, c, tol=30):
        return all(abs(p[k] - c[k]) < tol for k in range(3))

    n = bg = paths = 0
    for x in range(0, int(w * left), 2):
        for y in range(int(h * top), int(h * bottom), 2):
            p = px[x, y]
            n += 1
            bg += near(p, view.BACKGROUND, 12)
            paths += any(near(p, c) for c in colors)
    return n, bg, paths


def paths_drawn(img) -> bool:
    n, bg, paths = panel_pixels(img)
    return bg > n // 2 and paths > 10


class Chromium:
    """Headless Chromium driven over the DevTools protocol (websockets), software WebGL (SwiftShader)."""

    def __init__(self, profile: Path, size: str = "1280,720") -> None:
        self.port = _free_port()
        cmd = [
            CHROMIUM,
            "--headless",
            "--no-sandbox",  # tests may run as root, where Chromium's sandbox refuses to start
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--hide-scrollbars",
            f"--window-size={size}",
            f"--remote-debugging-port={self.port}",
            "--remote-allow-origins=*",
            f"--user-data-dir={profile}",
            "about:blank",
        ]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self._id = 0

    def __enter__(self) -> Chromium:
        import json
        import urllib.request

        from websockets.sync.client import connect

        def page() -> str | None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/json/list", timeout=2) as r:
                    pages = [p for p in json.load(r) if p.get("type") == "page"]
            except OSError:
                return None
            return pages[0]["webSocketDebuggerUrl"] if pages else None

        url = wait_for(page, 30, interval=0.2, what="chromium's DevTools")
        self.stack = contextlib.ExitStack()
        self.ws = self.stack.enter_context(connect(url, max_size=64 << 20))
        return self

    def call(self, method: str, **params) -> dict:
        import json

        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=30))
            if msg.get("id") == self._id:
                assert "error" not in msg, msg
                return msg["result"]

    def shoot_until(self, url: str, path: Path, done, timeout: float):
        """Opens url, screenshots it every second into path until done(image) or timeout; returns the
        last image and whether done."""
        import base64
        import io

        from PIL import Image

        self.call("Page.navigate", url=url)
        deadline = time.monotonic() + timeout
        while True:
            time.sleep(1.0)
            data = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
            path.write_bytes(data)
            img = Image.open(io.BytesIO(data)).convert("RGB")
            if done(img):
                return img, True
            if time.monotonic() > deadline:
                return img, False

    def __exit__(self, *exc) -> None:
        self.stack.close()
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


@pytest.mark.integration
def test_the_view_survives_the_system_restarting_under_it(tmp_path):
    """Router and bridge stop and come back (the bridge with a new stream id): the view reconnects and
    starts the robot's paths again, without a restart of its own."""
    from tests.conftest import Services

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    services = Services(endpoint, tmp_path, "restarts")

    def router():
        return services.start("router", "--listen", endpoint, module="odomlearn.services.router")

    try:
        router()
        start_view(services, "--viewer", "none", "--save", str(tmp_path / "v.rrd"))
        services.start("bridge1", "--duration", "4", "--speed", "4", module="odomlearn.services.sensor_bridge")
        wait_for(lambda: services.procs["bridge1"].poll() is not None, 30, what="the first drive")
        services.stop("router")
        router()
        services.start("bridge2", "--duration", "4", "--speed", "4", module="odomlearn.services.sensor_bridge")
        wait_for(lambda: "the paths start again" in services.log("view"), 30, interval=0.2, what="the view's reset")
        assert services.alive("view")
        assert services.stop("view") == 0
    finally:
        for p in services.procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    assert "samples" in services.log("view").split("view closed after")[-1]


@pytest.mark.integration
def test_every_robot_gets_its_own_entity_tree(services, client, tmp_path):
    """`--robot '*'`: two bridges of two robots, one view, each robot's paths under world/<robot>."""
    rrd = tmp_path / "fleet.rrd"
    start_view(services, "--robot", "*", "--viewer", "none", "--save", str(rrd))
    robots = [f"{services.robot}a", f"{services.robot}b"]
    wait_for(lambda: "multiview up" in services.log("view"), 30, what="the view")
    for r in robots:
        services.start(
            f"bridge_{r}", "--robot", r, "--duration", "6", "--speed", "3", module="odomlearn.services.sensor_bridge"
        )
    for r in robots:
        wait_for(lambda r=r: f"first trajectory logged ({r})" in services.log("view"), 30, what=f"{r}'s first path")
    for r in robots:
        wait_for(lambda r=r: services.procs[f"bridge_{r}"].poll() is not None, 30, what=f"{r}'s drive")
    assert services.stop("view") == 0, services.log("view")
    rows = entities(rrd)
    for r in robots:
        assert rows[f"world/{r}/path/vio"] > 0 and rows[f"world/{r}/pose/vio"] > 0, sorted(rows)
    assert "view of 2 robots closed" in services.log("view")


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


@pytest.mark.integration
@pytest.mark.skipif(CHROMIUM is None, reason="no chromium on this machine (apt-get install -y chromium)")
def test_a_headless_browser_renders_the_web_viewer(services, tmp_path):
    """The web viewer, served by `odomlearn view` during a short run, rendered by headless Chromium
    (software WebGL: SwiftShader): the screenshot is not blank."""
    web, grpc = _free_port(), _free_port()
    start_view(services, "--viewer", "web", "--web-port", str(web), "--grpc-port", str(grpc))
    # At 1×: the web viewer on software WebGL ingests slowly, and what it draws first is the start of the drive.
    start_system(services, outage="6:3", duration="60", speed="1")
    url = view.web_url(web, grpc)
    wait_for(lambda: f"live view: {url}" in services.log("view"), 30, what="the view's URL")
    out_dir = Path(os.environ.get("ODOMLEARN_SCREENSHOT_DIR", tmp_path))
    shot = out_dir / "view-web.png"
    print(f"screenshot of the web viewer: {shot}", file=sys.stderr)
    # Screenshots over the DevTools protocol until the paths are drawn: the viewer (WebAssembly) takes
    # a few real seconds to start on a loaded machine, which --screenshot's virtual time does not wait for.
    with Chromium(tmp_path / "chromium") as browser:
        img, drawn = browser.shoot_until(url, shot, paths_drawn, timeout=45.0)
    colors = img.getcolors(maxcolors=1 << 20) or []
    assert len(colors) > 50, f"{shot}: {len(colors)} colours, the page is blank"
    assert drawn, f"{shot}: no path drawn (samples, background, path colours: {panel_pixels(img)})"
    assert services.stop("view") == 0, services.log("view")


def test_view_help_and_cli_entry():
    done = subprocess.run(
        [sys.executable, "-m", "odomlearn.tools.cli", "view", "--help"], capture_output=True, text=True, cwd=ROOT
    )
    assert done.returncode == 0 and "--save FILE.rrd" in done.stdout and "--viewer" in done.stdout


# ---------------------------------------------------------------------------------------------
# Foxglove: the same messages on a Foxglove WebSocket (foxglove-sdk), read by a ws-protocol client
# ---------------------------------------------------------------------------------------------


def decoder(channel: dict):
    """payload → message for one advertised channel: protobuf from the schema the server sends, or JSON."""
    import base64
    import json

    if channel["encoding"] == "json":
        return json.loads
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    added: set[str] = set()
    pending = list(files.file)
    while pending:  # dependencies first, whatever order the set lists them in
        f = pending.pop(0)
        if all(d in added for d in f.dependency):
            pool.Add(f)
            added.add(f.name)
        else:
            pending.append(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"])).FromString


def test_foxglove_serves_every_stream_with_its_schema():
    import json
    import struct

    pytest.importorskip("foxglove", reason="odomlearn view --foxglove needs foxglove-sdk (requirements/full.txt)")
    from websockets.sync.client import connect

    from odomlearn.tools.view_foxglove import FoxgloveSink

    sink = FoxgloveSink("jackal", port=0, scene_every=0.0)
    try:
        with connect(f"ws://127.0.0.1:{sink.port}", subprotocols=["foxglove.sdk.v1"]) as ws:
            channels: dict[int, dict] = {}
            while len(channels) < 9:  # five poses, the scene, errors, metrics, inference
                msg = json.loads(ws.recv(timeout=10))
                if msg["op"] == "advertise":
                    channels.update({c["id"]: c for c in msg["channels"]})
            by_topic = {c["topic"]: c for c in channels.values()}
            wanted = ["/jackal/pose/fused", "/jackal/scene", "/jackal/errors", "/jackal/metrics", "/jackal/inference"]
            subs = [{"id": i, "channelId": by_topic[t]["id"]} for i, t in enumerate(wanted)]
            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            time.sleep(0.3)  # the server takes the subscription before the messages are logged
            drive(sink, 130)
            sink.on_metrics(report(outage=(80, 120)))
            sink.on_status(view.parse_status({"samples": {"shed": 0, "late": 3}, "model_latency": {"p99_ms": 0.9}}))
            sink.flush(force=True)
            got: dict[str, object] = {}
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:  # to the last message of each (the scene after the report)
                try:
                    frame = ws.recv(timeout=1.0)
                except TimeoutError:
                    break
                if isinstance(frame, str):
                    continue
                op, sub, _t = struct.unpack_from("<BIQ", frame)
                assert op == 1  # message data
                topic = wanted[sub]
                got[topic] = decoder(by_topic[topic])(frame[13:])
    finally:
        sink.close()
    assert by_topic["/jackal/pose/fused"]["schemaName"] == "foxglove.PoseInFrame"
    assert by_topic["/jackal/scene"]["schemaName"] == "foxglove.SceneUpdate"
    pose = got["/jackal/pose/fused"]
    assert pose.frame_id == "odom" and 0.0 <= pose.pose.position.x <= 0.05 * 129 + 1e-9 and pose.pose.orientation.w == 1
    scene = {e.id: e for e in got["/jackal/scene"].entities}
    assert {"path/vio", "path/fused", "path/wheel", "outages", "ellipse/fused"} <= set(scene)
    assert scene["outages"].texts[0].text.startswith("2 s outage: fused 0.100 m")
    assert "wheel" in got["/jackal/errors"]["xy"] or "fused" in got["/jackal/errors"]["xy"]
    assert got["/jackal/metrics"]["model_version"] == 4 and got["/jackal/metrics"]["se_xy"]["ekf"] == 0.01
    assert got["/jackal/inference"]["late"] == 3 and got["/jackal/inference"]["model_p99_ms"] == 0.9


def test_the_shipped_foxglove_layout_is_the_generated_one():
    import json

    pytest.importorskip("foxglove")
    from odomlearn.tools.view_foxglove import layout

    shipped = json.loads((ROOT / "deploy" / "foxglove-layout.json").read_text())
    assert shipped == json.loads(layout().to_json()), "regenerate it: python -c 'from odomlearn.tools.view_foxglove "
    'import write_layout; write_layout("deploy/foxglove-layout.json")\''

"""Reliability benchmarks (docs/reliability.md): what an outside client sees when things break.

    python benchmarks/reliability.py faults    # kill -9 of each program and of the router during `up`
    python benchmarks/reliability.py overload  # the bridge at 50× real time: memory, shed, lag
    python benchmarks/reliability.py flood     # malformed payloads on every key: RSS before/after
    python benchmarks/reliability.py attacks   # forged snapshot, hijacked stream, strangers' stream ids
    python benchmarks/reliability.py hijack    # the live stream kept 3 seqs ahead; an own stream across a restart
    python benchmarks/reliability.py hijack --keyless   # the same, services started by hand without a stream key
    python benchmarks/reliability.py versions  # trainer.ckpt deleted, trainer kill -9: a version published twice?
    python benchmarks/reliability.py qflood    # 1,000 silent queryables on weights and status: query times
    python benchmarks/reliability.py mac       # what the stream key costs per sample (HMAC, inbox, inference step)

Everything runs under `odomlearn up` on loopback (hijack --keyless: the same programs started one by
one, without supervisor), with an outside Zenoh client (this process) counting what arrives. Lines
are printed as `NAME: value` so a tool can read them; the machine is shared, so absolute times are
noisy (see docs/reliability.md).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
import xmlrpc.client
from pathlib import Path

import msgpack
import zenoh

from odomlearn.common.runtime import zconf
from odomlearn.common.runtime.client import alive_services, query_status
from odomlearn.common.wire import codec
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import WeightSnapshot

ROBOT = "bench"
KEYS = Keys(robot=ROBOT)


class Watch:
    """Arrival times (monotonic) of every message on the keys an operator cares about."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.times: dict[str, list[float]] = collections.defaultdict(list)
        self.snaps: list[tuple[float, str, str, int, int]] = []  # (t, trainer, lineage, version, step)
        self.fallback = 0
        self.subs = [
            session.declare_subscriber(KEYS.corrected, self._on("corrected")),
            session.declare_subscriber(KEYS.fused, self._on("fused")),
            session.declare_subscriber(KEYS.metrics, self._on("metrics")),
            session.declare_subscriber(KEYS.weights, self._on_weights),
        ]

    def _on(self, name: str):
        def cb(sample: zenoh.Sample) -> None:
            t = time.monotonic()
            with self.lock:
                self.times[name].append(t)
            if name == "corrected":
                try:
                    if msgpack.unpackb(sample.payload.to_bytes()).get("fallback"):
                        self.fallback += 1
                except Exception:
                    pass

        return cb

    def _on_weights(self, sample: zenoh.Sample) -> None:
        try:
            s = codec.decode(sample.payload.to_bytes(), str(sample.encoding), WeightSnapshot)
        except codec.DecodeError:
            return
        with self.lock:
            self.snaps.append((time.monotonic(), s.trainer, s.lineage, s.version, s.step))

    def gap(self, name: str, t0: float, t1: float) -> float:
        """The longest time without a message on `name` between t0 and t1."""
        with self.lock:
            ts = [t for t in self.times[name] if t0 <= t <= t1]
        if not ts:
            return t1 - t0
        ts = [t0, *ts]
        return max(b - a for a, b in zip(ts, ts[1:]))

    def count(self, name: str, t0: float = 0.0, t1: float = float("inf")) -> int:
        with self.lock:
            return sum(t0 <= t <= t1 for t in self.times[name])

    def rollbacks(self) -> int:
        """Snapshots published with a lower (version, step) than an earlier one of the same lineage."""
        best: dict[tuple[str, str], tuple[int, int]] = {}
        bad = 0
        with self.lock:
            for _, trainer, lineage, version, step in self.snaps:
                k = (trainer, lineage)
                if k in best and (version, step) <= best[k]:
                    bad += 1
                best[k] = max(best.get(k, (version, step)), (version, step))
        return bad


class Up:
    """`odomlearn up` in a temporary run directory, and its supervisord over XML-RPC."""

    def __init__(self, speed: float, duration: float, extra: list[str] | None = None) -> None:
        from supervisor.xmlrpc import SupervisorTransport

        self.run_dir = Path(tempfile.mkdtemp(prefix="odomlearn-bench-"))
        self.port = _free_port()
        cmd = [
            sys.executable, "-m", "odomlearn.tools.cli", "up", "--robot", ROBOT, "--port", str(self.port),
            "--run-dir", str(self.run_dir), "--speed", str(speed), "--duration", str(duration),
            "--trainer-args", "--publish-every 5 --warmup 64", *(extra or []),
        ]  # fmt: skip
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        url = "unix://" + str(self.run_dir / "supervisor.sock")
        self.rpc = xmlrpc.client.ServerProxy("http://127.0.0.1", transport=SupervisorTransport(None, None, url))
        self.endpoint = f"tcp/127.0.0.1:{self.port}"

    def pid(self, name: str) -> int:
        return int(self.rpc.supervisor.getProcessInfo(name)["pid"])

    def rss_mb(self, name: str) -> float:
        try:
            text = Path(f"/proc/{self.pid(name)}/status").read_text()
        except (OSError, xmlrpc.client.Error):
            return float("nan")
        return int(re.search(r"VmRSS:\s+(\d+)", text).group(1)) / 1024

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(90)
        except subprocess.TimeoutExpired:
            self.proc.kill()

    def log(self, name: str) -> str:
        return (self.run_dir / f"{name}.log").read_text(errors="replace")

    def kill(self, name: str) -> None:
        """SIGKILL one program; supervisor starts it again."""
        os.kill(self.pid(name), signal.SIGKILL)


class Direct:
    """The programs `up` runs, started one by one as a user would by hand: no stream key, no supervisor
    (kill() starts the program again itself, as supervisor would)."""

    MODULES = {
        "router": "router",
        "trainer": "trainer",
        "inference": "inference",
        "metrics": "metrics",
        "bridge": "sensor_bridge",
    }

    def __init__(self, speed: float, duration: float) -> None:
        from odomlearn.common.wire import signing, streamkey

        self.run_dir = Path(tempfile.mkdtemp(prefix="odomlearn-bench-direct-"))
        self.port = _free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        key, pub = signing.write_keypair(self.run_dir / "keys")
        self.env = {k: v for k, v in os.environ.items() if k != streamkey.ENV_STREAM_KEY}
        self.env.update({signing.ENV_SIGNING_KEY: str(key), signing.ENV_TRUSTED_KEYS: str(pub)})
        self.args = {
            "router": ["--listen", self.endpoint],
            "trainer": ["--publish-every", "5", "--warmup", "64", "--checkpoint", str(self.run_dir / "trainer.ckpt")],
            "inference": ["--no-ros2"],
            "metrics": [],
            "bridge": ["--speed", str(speed), "--duration", str(duration)],
        }
        self.procs: dict[str, subprocess.Popen] = {}
        for name in ("router", "trainer", "inference", "metrics", "bridge"):
            self._start(name)

    def _start(self, name: str) -> None:
        net = [] if name == "router" else ["--connect", self.endpoint, "--robot", ROBOT]
        cmd = [sys.executable, "-m", f"odomlearn.services.{self.MODULES[name]}", *net, *self.args[name]]
        log = open(self.run_dir / f"{name}.log", "a")  # noqa: SIM115 (the child process owns it)
        self.procs[name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=self.env)

    def pid(self, name: str) -> int:
        return self.procs[name].pid

    def rss_mb(self, name: str) -> float:
        return float("nan")

    def kill(self, name: str) -> None:
        self.procs[name].kill()
        self.procs[name].wait(10)
        self._start(name)

    def stop(self) -> None:
        for p in list(self.procs.values())[::-1]:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()

    def log(self, name: str) -> str:
        return (self.run_dir / f"{name}.log").read_text(errors="replace")


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait(pred, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.2)  # polling a benchmark's progress, not synchronising a test
    raise SystemExit(f"timed out waiting for {what}")


def session(up: Up | Direct) -> zenoh.Session:
    return zenoh.open(zconf.config("client", connect=[up.endpoint], wait_for_router=True))


def faults(args) -> None:
    up = Up(speed=args.speed, duration=100000)
    try:
        with session(up) as s:
            w = Watch(s)
            wait(lambda: {"trainer", "inference", "metrics", "sensor_bridge"} <= alive_services(s, KEYS), 120, "up")
            wait(lambda: len(w.snaps) >= 2 and w.count("corrected") > 200, 120, "a model")
            print(f"# fault matrix under `odomlearn up`, bridge at {args.speed:g}x, gaps at an outside client")
            for target, stream in (
                ("inference", "corrected"),
                ("trainer", "corrected"),
                ("metrics", "metrics"),
                ("bridge", "corrected"),
                ("router", "corrected"),
            ):
                time.sleep(args.settle)  # let the system run normally between faults
                before_fused = w.count("fused")
                t_kill = time.monotonic()
                os.kill(up.pid(target), signal.SIGKILL)
                time.sleep(args.observe)  # observe the recovery window
                gap = w.gap(stream, t_kill - 0.5, time.monotonic())
                lost = ""
                if target == "router":
                    expected = args.observe * 25 * args.speed
                    lost = f", fused samples seen {w.count('fused') - before_fused} of ~{expected:.0f} published"
                print(f"kill -9 {target}: gap {gap:.2f} s on {stream}{lost}")
            print(f"snapshot rollbacks (version or step going back within a lineage): {w.rollbacks()}")
            lineages = {(t, ln) for _, t, ln, _, _ in w.snaps}
            print(f"snapshots seen: {len(w.snaps)} in {len(lineages)} lineage(s)")
    finally:
        up.stop()


def overload(args) -> None:
    # A source that does not wait (as a live robot): a replay would otherwise hold for inference.
    up = Up(speed=args.speed, duration=100000, extra=["--bridge-args", "--max-lead 0"])
    names = ("router", "trainer", "inference", "metrics", "bridge")
    try:
        with session(up) as s:
            w = Watch(s)
            wait(lambda: {"trainer", "inference", "metrics", "sensor_bridge"} <= alive_services(s, KEYS), 120, "up")
            rss0 = {n: up.rss_mb(n) for n in names}
            t0 = time.monotonic()
            status_ms = []
            peak = dict(rss0)
            while time.monotonic() - t0 < args.duration:
                time.sleep(2.0)  # sampling period of the memory and status probes
                q0 = time.monotonic()
                st = query_status(s, KEYS, "trainer", timeout=5.0)
                status_ms.append((time.monotonic() - q0) * 1e3 if st else float("inf"))
                for n in names:
                    peak[n] = max(peak[n], up.rss_mb(n))
            t1 = time.monotonic()
            rss1 = {n: up.rss_mb(n) for n in names}
            inf = query_status(s, KEYS, "inference", timeout=5.0) or {"counters": {}}
            tr = query_status(s, KEYS, "trainer", timeout=5.0) or {"counters": {}}
        print(f"# overload: bridge at {args.speed:g}x for {args.duration:.0f} s under `odomlearn up`")
        n_f, n_c = w.count("fused", t0, t1), w.count("corrected", t0, t1)
        print(f"fused samples at the client: {n_f}; corrected: {n_c} ({100 * n_c / max(1, n_f):.0f} %)")
        c = inf["counters"]
        print(f"inference shed: {c.get('fused:shed', 0)} samples; backlog at the end: {inf.get('backlog')}")
        ct = tr["counters"]
        print(
            f"trainer shed: {ct.get('fused:shed', 0)} samples; pairs shed (oldest, training lagging): "
            f"{tr.get('pairs_shed')}; pending {tr.get('pending')}; steps {tr.get('steps')}"
        )
        ok = sorted(v for v in status_ms if v != float("inf"))
        print(
            f"trainer status query: {len(status_ms) - len(ok)} of {len(status_ms)} unanswered; "
            f"p50 {ok[len(ok) // 2] if ok else float('nan'):.0f} ms max {max(ok) if ok else float('nan'):.0f} ms"
        )
        for n in names:
            print(f"RSS {n}: {rss0[n]:.0f} -> {rss1[n]:.0f} MB (peak {peak[n]:.0f})")
    finally:
        up.stop()
    for n in ("trainer", "inference"):
        lines = [ln for ln in up.log(n).splitlines() if "shutdown:" in ln]
        print(f"at SIGTERM, {n}: {lines[-1].split('shutdown:', 1)[1].strip() if lines else 'nothing left over'}")


def flood(args) -> None:
    up = Up(speed=args.speed, duration=100000)
    names = ("router", "trainer", "inference", "metrics")
    garbage = [b"\xc1" * 64, msgpack.packb({"robot": ROBOT, "x": [1] * 50}), b"\x00" * 100_000, os.urandom(3000)]
    keys = [KEYS.fused, KEYS.weights, *(KEYS.odom(s) for s in ("model", "wheel", "ekf"))]
    try:
        with session(up) as s:
            w = Watch(s)
            wait(lambda: {"trainer", "inference", "metrics", "sensor_bridge"} <= alive_services(s, KEYS), 120, "up")
            wait(lambda: w.count("corrected") > 200, 120, "output")
            print(f"# malformed flood: {args.rounds} rounds of {args.count} payloads over {len(keys)} keys")
            print("RSS before: " + ", ".join(f"{n} {up.rss_mb(n):.0f} MB" for n in names))
            pubs = [s.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK) for k in keys]
            for r in range(args.rounds):
                t = time.monotonic()
                for i in range(args.count):
                    pubs[i % len(pubs)].put(garbage[i % len(garbage)])
                time.sleep(3.0)  # let the services drain before measuring
                gap = w.gap("corrected", t, time.monotonic())
                print(
                    f"after round {r + 1} ({time.monotonic() - t:.0f} s, largest corrected gap {gap:.2f} s): "
                    + ", ".join(f"{n} {up.rss_mb(n):.0f} MB" for n in names)
                )
            c = (query_status(s, KEYS, "inference") or {"counters": {}})["counters"]
            print("inference rejections: " + json.dumps({k: v for k, v in c.items() if ":rejected:" in k}))
    finally:
        up.stop()


def attacks(args) -> None:
    """The attack table of docs/reliability.md, rows 1–3, measured the same way: an attacker on the
    default router, outside subscribers counting what arrives."""
    import math

    from odomlearn.common.learning.snapshot import checksum, unsigned_fields
    from odomlearn.common.wire.messages import FusedSample, MetricsReport, Odometry

    up = Up(speed=args.speed, duration=100000)
    enc_w = zenoh.Encoding(codec.encoding_for(WeightSnapshot))
    enc_f = zenoh.Encoding(codec.encoding_for(FusedSample))
    win = args.window
    try:
        with session(up) as s:
            w = Watch(s)
            last: dict[str, object] = {}
            reports: list[MetricsReport] = []
            corr: list[tuple[float, Odometry]] = []

            def keep(cls, store):
                def cb(sample):
                    with contextlib.suppress(codec.DecodeError):
                        store(codec.decode(sample.payload.to_bytes(), str(sample.encoding), cls))

                return cb

            subs = [
                s.declare_subscriber(KEYS.weights, keep(WeightSnapshot, lambda m: last.__setitem__("snap", m))),
                s.declare_subscriber(KEYS.fused, keep(FusedSample, lambda m: last.__setitem__("fused", m))),
                s.declare_subscriber(KEYS.metrics, keep(MetricsReport, reports.append)),
                s.declare_subscriber(KEYS.corrected, keep(Odometry, lambda m: corr.append((time.monotonic(), m)))),
            ]
            wait(lambda: {"trainer", "inference", "metrics", "sensor_bridge"} <= alive_services(s, KEYS), 120, "up")
            wait(lambda: len(w.snaps) >= 3 and sum(not o.fallback for _, o in corr) > 100, 180, "a model")

            def inf() -> dict:
                return query_status(s, KEYS, "inference", timeout=5.0) or {"counters": {}}

            print(f"# attacks on the default router, bridge at {args.speed:g}x, windows of {win:g} s")
            # 1. forged snapshot: a real one, weights changed, checksum recomputed, version 2^63-1
            real = last["snap"]
            t0 = real.tensors[0]  # type: ignore[attr-defined]
            forged = real.model_copy(  # type: ignore[attr-defined]
                update={
                    "version": 2**63 - 1,
                    "tensors": [t0.model_copy(update={"data": bytes(len(t0.data))})] + real.tensors[1:],
                }  # type: ignore[attr-defined]
            )
            forged = forged.model_copy(update={"checksum": checksum(unsigned_fields(forged))})
            before = inf()["counters"]
            s.put(KEYS.weights, codec.encode(forged), encoding=enc_w)
            time.sleep(win)  # the measurement window
            after = inf()
            c = after["counters"]
            print(
                f"forged snapshot v2^63-1: loaded {c.get('weights:loaded', 0) - before.get('weights:loaded', 0)} "
                f"snapshots in {win:g} s, all real (loaded v{after['snapshot']['version']}); "
                f"bad_signature {c.get('weights:rejected:bad_signature', 0)}"
            )
            # 2. hijack: the live stream id, seq + 1e9, stamp 2^63-1
            live = last["fused"]
            t_h = time.monotonic()
            s.put(
                KEYS.fused,
                codec.encode(live.model_copy(update={"seq": live.seq + 10**9, "stamp": 2**63 - 1})),
                encoding=enc_f,
            )  # type: ignore[attr-defined]
            time.sleep(win)  # the measurement window
            n = w.count("corrected", t_h, time.monotonic())
            c = inf()["counters"]
            print(
                f"hijack sample (seq+1e9, stamp 2^63-1): {n} corrected messages in the next {win:g} s "
                f"({n / win:.1f}/s); inference rejected:jump {c.get('fused:rejected:jump', 0)}, "
                f"out_of_order {c.get('fused:rejected:out_of_order', 0)}"
            )
            # 3. new stream ids, 1/s, then 50 samples at 20 m/s on new ids
            t_s = time.monotonic()
            k = 0
            while time.monotonic() - t_s < win:
                live = last["fused"]
                s.put(KEYS.fused, codec.encode(live.model_copy(update={"stream": 10**6 + k})), encoding=enc_f)  # type: ignore[attr-defined]
                k += 1
                time.sleep(1.0)  # the attack's own rate: one new stream id per second
            window = [o for t, o in corr if t >= t_s]
            fb = sum(o.fallback for o in window) / max(1, len(window))
            m = query_status(s, KEYS, "metrics", timeout=5.0) or {"counters": {}}
            print(
                f"new stream ids 1/s for {win:g} s: {100 * fb:.1f} % of corrected output fell back; metrics resets "
                f"{m['counters'].get('fused:stream_restarts', 0)}; rejected foreign_stream "
                f"{inf()['counters'].get('fused:rejected:foreign_stream', 0)}"
            )
            mate0 = reports[-1].sources["model"].mate_xy if reports else float("nan")
            for i in range(50):
                live = last["fused"]
                s.put(
                    KEYS.fused,
                    codec.encode(live.model_copy(update={"stream": 2 * 10**6 + i, "v_l": 20.0, "v_r": 20.0})),
                    encoding=enc_f,
                )  # type: ignore[attr-defined]
            time.sleep(win)  # the measurement window
            mate1 = reports[-1].sources["model"].mate_xy if reports else float("nan")
            steps = [math.hypot(b.pose.x - a.pose.x, b.pose.y - a.pose.y) for (_, a), (_, b) in zip(corr, corr[1:])]
            print(
                f"50 samples at 20 m/s on new ids: corrected m-ATE_xy {mate0:.3f} -> {mate1:.3f} m; "
                f"largest corrected step {max(steps):.3f} m"
            )
            for e in subs:
                e.undeclare()
    finally:
        up.stop()


class Odoms:
    """Every Odometry on odom/corrected and odom/fused, decoded, with its arrival time."""

    def __init__(self, session: zenoh.Session) -> None:
        from odomlearn.common.wire.messages import Odometry

        self.lock = threading.Lock()
        self.got: dict[str, list[tuple[float, Odometry]]] = {"model": [], "fused": []}

        def on(src: str):
            def cb(sample: zenoh.Sample) -> None:
                with contextlib.suppress(codec.DecodeError):
                    o = codec.decode(sample.payload.to_bytes(), str(sample.encoding), Odometry)
                    with self.lock:
                        self.got[src].append((time.monotonic(), o))

            return cb

        self.subs = [session.declare_subscriber(KEYS.odom(src), on(src)) for src in self.got]

    def got_since(self, src: str, t0: float) -> list:
        with self.lock:
            return [(t, o) for t, o in self.got[src] if t >= t0]

    def between(self, src: str, t0: float, t1: float) -> list:
        with self.lock:
            return [o for t, o in self.got[src] if t0 <= t <= t1]

    def motion(self, src: str, t0: float, t1: float) -> tuple[float, float, float]:
        """(path length, largest step, start-to-end distance) of one source's poses arriving in [t0, t1] [m]."""
        import math

        poses = [(o.pose.x, o.pose.y) for o in self.between(src, t0, t1)]
        steps = [math.dist(a, b) for a, b in zip(poses, poses[1:])]
        return sum(steps), max(steps, default=0.0), math.dist(poses[0], poses[-1]) if poses else 0.0


class LiveSamples:
    """The bridge's latest FusedSample (not the attacker's own, which reach this session too)."""

    def __init__(self, session: zenoh.Session, mine) -> None:
        from odomlearn.common.wire.messages import FusedSample

        self.cv = threading.Condition()
        self.latest: FusedSample | None = None
        self.n = 0

        def cb(sample: zenoh.Sample) -> None:
            with contextlib.suppress(codec.DecodeError):
                m = codec.decode(sample.payload.to_bytes(), str(sample.encoding), FusedSample)
                if not mine(m):
                    with self.cv:
                        self.latest, self.n = m, self.n + 1
                        self.cv.notify_all()

        self.sub = session.declare_subscriber(KEYS.fused, cb)

    def next(self, timeout: float = 2.0):
        with self.cv:
            n = self.n
            self.cv.wait_for(lambda: self.n > n, timeout)
            return self.latest


def _counter_deltas(before: dict, after: dict, names: tuple[str, ...]) -> str:
    c0, c1 = before.get("counters", {}), after.get("counters", {})
    changed = [n for n in names if c1.get(n, 0) != c0.get(n, 0)]
    return ", ".join(f"{n.split(':', 1)[1]} {c1.get(n, 0) - c0.get(n, 0)}" for n in changed)


def hijack(args) -> None:
    """The live stream copied and kept 3 seqs ahead (matching stamps, 20 m/s), then a stream of the
    attacker's own with its own liveliness token while inference restarts (kill -9)."""
    from odomlearn.common.wire.messages import FusedSample

    up: Up | Direct = Direct(speed=1.0, duration=100000) if args.keyless else Up(speed=1.0, duration=100000)
    enc_f = zenoh.Encoding(codec.encoding_for(FusedSample))
    period = 40_000_000
    services = ("inference", "trainer", "metrics")
    watched = (
        "fused:rejected:out_of_order",
        "fused:rejected:jump",
        "fused:rejected:no_mac",
        "fused:rejected:bad_mac",
        "fused:rejected:foreign_stream",
        "fused:rejected:ambiguous_stream",
        "fused:rejected:unverified_stream",
        "fused:stream_restarts",
    )
    try:
        with session(up) as s:
            w = Watch(s)
            odo = Odoms(s)
            live = LiveSamples(s, mine=lambda m: m.v_l == 20.0)
            wait(lambda: {"trainer", "inference", "metrics", "sensor_bridge"} <= alive_services(s, KEYS), 120, "up")
            wait(lambda: len(w.snaps) >= 3 and w.count("corrected") > 300, 180, "a model")
            keyed = (up.run_dir / "keys" / "stream.key").exists()
            how = "services started by hand" if args.keyless else "`odomlearn up`"
            print(f"# stream hijack on the default router, {how}, stream key: {'yes' if keyed else 'no'}; bridge at 1x")
            before = {n: query_status(s, KEYS, n, timeout=5.0) or {} for n in services}
            t0 = time.monotonic()
            for _ in range(args.count):
                r = live.next()
                ahead = {"seq": r.seq + 3, "stamp": r.stamp + 3 * period, "v_l": 20.0, "v_r": 20.0}
                forged = r.model_copy(update=ahead)
                s.put(KEYS.fused, codec.encode(forged), encoding=enc_f)
            t1 = time.monotonic()
            time.sleep(2.0)  # let the last forged samples through the services
            after = {n: query_status(s, KEYS, n, timeout=5.0) or {} for n in services}
            print(f"{args.count} samples 3 seqs ahead of the live stream at 20 m/s over {t1 - t0:.1f} s:")
            for n in services:
                print(f"  {n}: " + (_counter_deltas(before[n], after[n], watched) or "no rejection counted"))
            for src, name in (("model", "corrected"), ("fused", "fused")):
                path, step, dist = odo.motion(src, t0, t1 + 1.0)
                print(
                    f"  {name} odometry over the attack: path {path:.2f} m, largest step {step:.3f} m, "
                    f"moved {dist:.2f} m"
                )
            # A stream of the attacker's own, with its own token, at 4x the bridge's rate (so that a restarted
            # service most likely sees it first), while inference is killed and restarted.
            for trial in range(args.restarts):
                own = 10**6 + trial
                token = s.liveliness().declare_token(KEYS.stream_alive(own))
                stop = threading.Event()

                def feed(own=own, stop=stop) -> None:
                    r0, k = live.next(), 0
                    while not stop.is_set():
                        m = r0.model_copy(
                            update={"stream": own, "seq": k, "stamp": r0.stamp + k * period, "v_l": 20.0, "v_r": 20.0}
                        )
                        s.put(KEYS.fused, codec.encode(m), encoding=enc_f)
                        k += 1
                        time.sleep(0.01)  # the attacker's rate: 100 samples/s

                th = threading.Thread(target=feed, daemon=True)
                th.start()
                time.sleep(2.0)  # the attacker's stream runs before the restart
                up.kill("inference")
                t_kill = time.monotonic()
                wait(lambda: "inference" not in alive_services(s, KEYS), 30, "inference gone")
                wait(lambda: query_status(s, KEYS, "inference", timeout=2.0), 120, "the restarted inference")
                t_up = time.monotonic()
                time.sleep(args.observe)  # the restarted inference's first seconds, the attacker still there
                outs = odo.between("model", t_up, time.monotonic())
                real = sum(o.stream != own for o in outs)
                st = query_status(s, KEYS, "inference", timeout=5.0) or {}
                c = st.get("counters", {})
                stop.set()
                th.join(5)
                token.undeclare()
                t_gone = time.monotonic()
                back = wait(
                    lambda t_gone=t_gone, own=own: [t for t, o in odo.got_since("model", t_gone) if o.stream != own],
                    60,
                    "the bridge's stream at inference",
                )[0]
                counted = ", ".join(f"{k.split(':', 1)[1]} {c[k]}" for k in watched if c.get(k)) or "nothing"
                print(
                    f"attacker's own token-backed stream (100/s, 20 m/s), inference kill -9 #{trial + 1}: back "
                    f"{t_up - t_kill:.1f} s after the kill; in its first {args.observe:g} s {real} corrected messages "
                    f"on the bridge's stream, {len(outs) - real} on the attacker's; it counted {counted}; "
                    f"after the attacker left, the bridge's stream at inference within {back - t_gone:.2f} s"
                )
    finally:
        up.stop()


def versions(args) -> None:
    """trainer.ckpt deleted, then the trainer killed: does a restarted trainer publish a version twice?"""
    up = Up(speed=2.0, duration=100000)
    try:
        with session(up) as s:
            w = Watch(s)
            checks: dict[tuple[str, str, int], set[str]] = collections.defaultdict(set)
            lock = threading.Lock()

            def on(sample: zenoh.Sample) -> None:
                with contextlib.suppress(codec.DecodeError):
                    m = codec.decode(sample.payload.to_bytes(), str(sample.encoding), WeightSnapshot)
                    with lock:
                        checks[(m.trainer, m.lineage, m.version)].add(m.checksum)

            sub = s.declare_subscriber(KEYS.weights, on)
            wait(lambda: {"trainer", "inference", "metrics", "sensor_bridge"} <= alive_services(s, KEYS), 120, "up")
            wait(lambda: len(w.snaps) >= 5, 180, "snapshots")
            print("# trainer.ckpt deleted, trainer kill -9, under `odomlearn up` (bridge at 2x)")
            inf0 = query_status(s, KEYS, "inference", timeout=5.0) or {}
            last = w.snaps[-1]
            (up.run_dir / "trainer.ckpt").unlink()
            os.kill(up.pid("trainer"), signal.SIGKILL)
            t_kill = time.monotonic()
            print(
                f"last snapshot out before the kill: v{last[3]}; "
                f"inference ran v{inf0.get('snapshot', {}).get('version')}"
            )
            wait(lambda: [x for x in w.snaps if x[0] > t_kill], 120, "a snapshot from the restarted trainer")
            time.sleep(args.observe)  # the restarted trainer's next snapshots
            after = [x for x in w.snaps if x[0] > t_kill]
            inf1 = query_status(s, KEYS, "inference", timeout=5.0) or {}
            with lock:
                twice = sorted(v for (_, _, v), cs in checks.items() if len(cs) > 1)
            c0, c1 = inf0.get("counters", {}), inf1.get("counters", {})
            print(
                f"after the restart: {len(after)} snapshots published, v{after[0][3]}..v{after[-1][3]} "
                f"(lineages {len({x[2] for x in after})}, the same as before: {after[0][2] == last[2]}); "
                f"versions published twice with different weights: {twice or 'none'}"
            )
            print(
                f"inference: loaded {c1.get('weights:loaded', 0) - c0.get('weights:loaded', 0)}, stale "
                f"{c1.get('weights:stale', 0) - c0.get('weights:stale', 0)}; "
                f"runs v{inf1.get('snapshot', {}).get('version')}"
            )
            line = [ln for ln in up.log("trainer").splitlines() if "resumed from" in ln or "continuing" in ln]
            print("trainer: " + (line[-1].split(": ", 1)[-1] if line else "no resume line"))
            sub.undeclare()
    finally:
        up.stop()


def qflood(args) -> None:
    """Silent queryables (they take every query and never answer) on the weights and status keys, from
    one attacker session: how long do the queries the system and an operator make take?"""
    from odomlearn.tools import status as status_tool

    up = Up(speed=1.0, duration=100000)
    try:
        with session(up) as s, session(up) as attacker:
            w = Watch(s)
            wait(lambda: {"trainer", "inference", "metrics", "sensor_bridge"} <= alive_services(s, KEYS), 120, "up")
            wait(lambda: len(w.snaps) >= 2 and w.count("corrected") > 200, 180, "a model")
            held: list = []  # the attacker keeps every query: none is ever finished
            qs = [attacker.declare_queryable(KEYS.weights, held.append, complete=args.complete) for _ in range(args.n)]
            qs += [
                attacker.declare_queryable(KEYS.status("*"), held.append, complete=args.complete) for _ in range(args.n)
            ]
            time.sleep(1.0)  # the declarations reach the router
            print(f"# {args.n} silent queryables on weights and on status/* (complete={args.complete}), one session")
            for name, fn in _queries(s, up):
                times, ok = [], 0
                for _ in range(args.repeats):
                    t = time.monotonic()
                    ok += bool(fn())
                    times.append(time.monotonic() - t)
                times.sort()
                print(
                    f"{name}: median {times[len(times) // 2]:.3f} s max {times[-1]:.3f} s, answered {ok}/{args.repeats}"
                )
            t = time.monotonic()
            state = status_tool.gather(s, KEYS.prefix, ROBOT, timeout=2.0)
            answered = sorted(n for n, e in state.get(ROBOT, {}).items() if e.get("status"))
            print(
                f"odomlearn status (gather): {time.monotonic() - t:.3f} s, "
                f"statuses from {', '.join(answered) or 'none'}"
            )
            odo = Odoms(s)
            os.kill(up.pid("inference"), signal.SIGKILL)
            t_kill = time.monotonic()
            first = wait(
                lambda: [t for t, o in odo.got_since("model", t_kill + 0.05) if not o.fallback],
                60,
                "a model output from the restarted inference",
            )[0]
            print(
                f"inference kill -9 with {args.n} silent queryables: "
                f"first model output {first - t_kill:.2f} s after the kill"
            )
            for q in qs:
                q.undeclare()
    finally:
        up.stop()


def _queries(s: zenoh.Session, up: Up):
    """The queries measured under the flood: the weights get as inference makes it at start (the first
    reply that is a snapshot signed by the run's trainer key ends it), and a status query."""
    from odomlearn.common.runtime.client import replies
    from odomlearn.common.wire import signing

    trusted = signing.TrustStore.from_paths([str(up.run_dir / "keys" / signing.PUB_FILE)])

    def weights() -> bool:
        for sample in replies(s, KEYS.weights, timeout=5.0):
            with contextlib.suppress(codec.DecodeError, signing.SignatureError):
                trusted.verify(codec.decode(sample.payload.to_bytes(), str(sample.encoding), WeightSnapshot))
                return True
        return False

    return [
        ("get weights (as inference at start)", weights),
        ("status query (client.query_status trainer)", lambda: query_status(s, KEYS, "trainer", timeout=5.0)),
    ]


def mac(args) -> None:
    """What the stream key costs per sample, each part with and without the key, interleaved call by call
    so that both see the same machine: the HMAC of one sample, the Inbox callback (decode, validate,
    and with the key the MAC check) and one Publisher.publish of an Odometry (inference publishes four
    per sample); and, for scale, Inference.handle without the key."""
    import numpy as np

    from odomlearn.common.io.fused import from_arrays
    from odomlearn.common.odometry.ekf import load_ekf_config
    from odomlearn.common.odometry.robot import default_robot
    from odomlearn.common.runtime.node import Counters, Inbox, Publisher
    from odomlearn.common.sim.simulator import simulate
    from odomlearn.common.wire import signing
    from odomlearn.common.wire.messages import FusedSample, Odometry
    from odomlearn.common.wire.streamkey import StreamKey
    from odomlearn.services.inference.node import Inference, odometry_fields

    def line(name: str, seconds, extra: str = "") -> float:
        us = np.asarray(seconds) * 1e6
        print(f"{name}: p50 {np.percentile(us, 50):.2f} us p99 {np.percentile(us, 99):.2f} us (n={len(us)}{extra})")
        return float(np.median(us))

    def pair(calls: dict, n: int) -> dict[str, list[float]]:
        times: dict[str, list[float]] = {k: [] for k in calls}
        for i in range(n):
            for name, fn in calls.items():
                t0 = time.perf_counter()
                fn(i)
                times[name].append(time.perf_counter() - t0)
        return times

    key = StreamKey.generate()
    n = args.samples
    trace = simulate("teleop", n / 25.0 + 1, seed=2)
    samples = list(from_arrays(trace.t[:n], trace.u, trace.label, trace.label_valid, robot=ROBOT, stream=1))
    payload = codec.encode(samples[0])
    print(f"# stream key cost, {n} samples (FusedSample {len(payload)} bytes as msgpack)")
    line("hmac_fused_sample", pair({"tag": lambda i: key.tag(KEYS.fused, payload)}, 20_000)["tag"])

    class Put:  # a zenoh.Sample as Inbox reads it: kind, payload, encoding, key_expr, attachment
        kind = zenoh.SampleKind.PUT
        encoding = codec.encoding_for(FusedSample)
        key_expr = KEYS.fused

        def __init__(self, msg: FusedSample, tagged: bool) -> None:
            raw = codec.encode(msg)
            self.payload = zenoh.ZBytes(raw)
            self.attachment = zenoh.ZBytes(key.tag(KEYS.fused, raw)) if tagged else None

    plain, tagged = [Put(m, False) for m in samples], [Put(m, True) for m in samples]
    box, keyed_box = (
        Inbox(FusedSample, Counters(), maxsize=10**7),
        Inbox(FusedSample, Counters(), maxsize=10**7, auth=key),
    )
    t = pair({"without": lambda i: box(plain[i]), "with": lambda i: keyed_box(tagged[i])}, n)  # type: ignore[arg-type]
    extra = ", Inbox callback: decode and validate"
    inbox = line("inbox_with_key", t["with"], extra + " and check the MAC") - line(
        "inbox_without_key", t["without"], extra
    )
    robot = default_robot()
    noise, bias = load_ekf_config(robot.ekf_path())
    with zenoh.open(zconf.config("peer", listen=[])) as peer:
        node = Inference(
            peer, KEYS, robot, trusted=signing.TrustStore(), ekf_noise=noise, gyro_bias=bias, query_timeout=0.01
        )
        fields = []
        for m in samples:  # the step as the service runs it, and the odometries it publishes
            t0 = time.perf_counter()
            node.handle(m)
            fields.append(time.perf_counter() - t0)
        step = line("step_without_key", fields[200:], ", Inference.handle (kinematic fallback), for scale")
        last = samples[-1]
        estimates = list(node.odom.step(1, last.seq + 1, last.stamp + 40_000_000, last.u(), None, None))
        odom = odometry_fields(ROBOT, last, estimates[0], -1)
        pubs = {k: Publisher(peer, KEYS.corrected, Odometry, auth=a) for k, a in (("without", None), ("with", key))}
        t = pair({k: lambda i, p=p: p.publish(**odom) for k, p in pubs.items()}, n)
        extra = ", Publisher.publish of one Odometry: validate, encode, put"
        publish = line("publish_with_key", t["with"], extra + ", tag") - line(
            "publish_without_key", t["without"], extra
        )
        per_sample = inbox + 4 * publish
        print(
            f"added per sample: {per_sample:.1f} us (the inbox check + 4 tagged odometries), "
            f"{100 * per_sample / step:.1f} % of this run's step ({step:.0f} us)"
        )
        for p in pubs.values():
            p.undeclare()
        node.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what", required=True)
    f = sub.add_parser("faults")
    f.add_argument("--speed", type=float, default=2.0)
    f.add_argument("--settle", type=float, default=8.0, help="seconds of normal running before each fault")
    f.add_argument("--observe", type=float, default=10.0, help="seconds observed after each kill")
    o = sub.add_parser("overload")
    o.add_argument("--speed", type=float, default=50.0)
    o.add_argument("--duration", type=float, default=60.0)
    fl = sub.add_parser("flood")
    fl.add_argument("--speed", type=float, default=1.0)
    fl.add_argument("--rounds", type=int, default=3)
    fl.add_argument("--count", type=int, default=20000)
    a = sub.add_parser("attacks")
    a.add_argument("--speed", type=float, default=1.0)
    a.add_argument("--window", type=float, default=15.0, help="seconds observed after each attack")
    h = sub.add_parser("hijack")
    h.add_argument("--count", type=int, default=50, help="forged samples kept ahead of the live stream")
    h.add_argument("--observe", type=float, default=5.0, help="seconds observed once the restarted inference answers")
    h.add_argument("--restarts", type=int, default=3, help="restarts of inference with the attacker's stream running")
    h.add_argument("--keyless", action="store_true", help="the programs started by hand, without a stream key")
    v = sub.add_parser("versions")
    v.add_argument("--observe", type=float, default=20.0, help="seconds observed after the restart's first snapshot")
    q = sub.add_parser("qflood")
    q.add_argument("--n", type=int, default=1000, help="silent queryables per key")
    q.add_argument("--repeats", type=int, default=5)
    q.add_argument("--complete", action="store_true", help="declare them complete (BEST_MATCHING picks them alone)")
    m = sub.add_parser("mac")
    m.add_argument("--samples", type=int, default=5000)
    args = p.parse_args()
    run = {"faults": faults, "overload": overload, "flood": flood, "attacks": attacks}
    run.update(hijack=hijack, versions=versions, qflood=qflood, mac=mac)
    run[args.what](args)


if __name__ == "__main__":
    main()

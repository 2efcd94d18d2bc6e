"""Reliability benchmarks (docs/reliability.md): what an outside client sees when things break.

    python benchmarks/reliability.py faults    # kill -9 of each program and of the router during `up`
    python benchmarks/reliability.py overload  # the bridge at 50× real time: memory, shed, lag
    python benchmarks/reliability.py flood     # malformed payloads on every key: RSS before/after
    python benchmarks/reliability.py attacks   # forged snapshot, hijacked stream, strangers' stream ids

Everything runs under `odomlearn up` on loopback, with an outside Zenoh client (this process)
counting what arrives. Lines are printed as `NAME: value` so a tool can read them; the machine is
shared, so absolute times are noisy (see docs/reliability.md).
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


def session(up: Up) -> zenoh.Session:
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
    up = Up(speed=args.speed, duration=100000)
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
    """The issue's table, rows 1–3, measured the same way: an attacker on the default router, outside
    subscribers counting what arrives."""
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
    args = p.parse_args()
    {"faults": faults, "overload": overload, "flood": flood, "attacks": attacks}[args.what](args)


if __name__ == "__main__":
    main()

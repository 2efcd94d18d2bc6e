"""The live system seen from outside: a router process, an inference process, and this process as the
sensor (it publishes the fused samples at 25 Hz), as the trainer (it answers the snapshot query) and as
the outside client (it subscribes to odom/corrected).

- sensor → corrected: per sample, from just before this client's put of the FusedSample to the arrival
  of the Odometry for the same seq on odom/corrected, both through the router: what a consumer on the
  network sees, including two router hops, validation, the model, the baselines and three publishes.
- restart → first output: SIGKILL the inference process while samples keep flowing, spawn a new one,
  and time from the spawn to the first Odometry with fallback = false (the model's) at this client.
  That includes the interpreter, the imports, the session, the snapshot query, the session build and
  the window of T = 10 samples filling again (9 sample periods, 360 ms, at 25 Hz).

Uses only the command line of the services and the wire, so it measures any version of the code.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import zenoh

from odomlearn.common.runtime import zconf
from odomlearn.common.runtime.client import alive_services
from odomlearn.common.runtime.node import Publisher
from odomlearn.common.wire import codec
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import FusedSample, WeightSnapshot

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PERIOD = 0.04  # 25 Hz


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveSystem:
    """Router + inference processes; this process is sensor, trainer (queryable) and outside client."""

    def __init__(self, trace, snapshot_for, inference_args: tuple[str, ...] = ()) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.robot = f"bench{os.getpid()}"
        self.keys = Keys(robot=self.robot)
        self.inference_args = inference_args
        self.trace = trace
        self.router = subprocess.Popen(self._cmd("odomlearn.services.router", "--listen", self.endpoint), cwd=ROOT)
        self.session = zenoh.open(zconf.config("client", connect=[self.endpoint], wait_for_router=True))
        self.snapshot = codec.encode(snapshot_for(self.robot))
        self.queryable = self.session.declare_queryable(self.keys.weights, self._answer)
        self.pub = Publisher(self.session, self.keys.fused, FusedSample)
        self.lock = threading.Lock()
        self.sent: dict[int, float] = {}  # seq → perf_counter just before the put
        self.received: list[tuple[float, int, bool]] = []  # (perf_counter, seq, fallback)
        self.sub = self.session.declare_subscriber(self.keys.corrected, self._on_corrected)
        self.inference: subprocess.Popen | None = None
        self._stop = threading.Event()
        # A bridge declares a liveliness token for its stream; services admit only such a stream.
        self.stream = int.from_bytes(os.urandom(4), "little")
        self.token = self.session.liveliness().declare_token(self.keys.stream_alive(self.stream))
        self._feeder = threading.Thread(target=self._feed, name="sensor", daemon=True)
        self._feeder.start()

    def _cmd(self, module: str, *args: str) -> list[str]:
        return [sys.executable, "-m", module, "--robot", self.robot, "--log-level", "WARNING", *args]

    def _answer(self, query: zenoh.Query) -> None:
        query.reply(self.keys.weights, self.snapshot, encoding=zenoh.Encoding(codec.encoding_for(WeightSnapshot)))

    def _on_corrected(self, sample: zenoh.Sample) -> None:
        t = time.perf_counter()
        m = msgpack.unpackb(sample.payload.to_bytes())
        with self.lock:
            self.received.append((t, int(m["seq"]), bool(m["fallback"])))

    def _feed(self) -> None:
        """The sensor: one FusedSample every 40 ms (absolute schedule, no drift), looping over the trace."""
        tr, n = self.trace, len(self.trace.t)
        stream = self.stream
        seq, nxt = 0, time.perf_counter()
        while not self._stop.is_set():
            i = seq % n
            lab = tuple(tr.label[i]) if tr.label_valid[i] else None
            msg = FusedSample.from_row(self.robot, stream, seq, 10**9 + seq * 40_000_000, tr.u[i], lab)
            payload = codec.encode(msg)
            t = time.perf_counter()
            with self.lock:
                self.sent[seq] = t
            self.pub.put_encoded(payload)
            seq += 1
            nxt += PERIOD
            time.sleep(max(0.0, nxt - time.perf_counter()))

    def spawn_inference(self) -> float:
        cmd = self._cmd("odomlearn.services.inference", "--connect", self.endpoint, *self.inference_args)
        t = time.perf_counter()
        self.inference = subprocess.Popen(cmd, cwd=ROOT)
        return t

    def kill_inference(self) -> None:
        if self.inference is not None and self.inference.poll() is None:
            self.inference.send_signal(signal.SIGKILL)
            self.inference.wait(10)
        self.inference = None

    def wait_alive(self, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while "inference" not in alive_services(self.session, self.keys) and time.monotonic() < deadline:
            time.sleep(0.1)

    def wait_first(self, since: float, model: bool, timeout: float = 30.0) -> float | None:
        """perf_counter of the first corrected message after `since` (model output only if model)."""
        deadline = time.perf_counter() + timeout
        while time.perf_counter() < deadline:
            with self.lock:
                for t, _, fb in self.received:
                    if t > since and (not fb or not model):
                        return t
            time.sleep(0.005)
        return None

    def latencies(self, since: float, until: float) -> np.ndarray:
        """sensor → corrected [s] of the model's outputs received in (since, until]."""
        with self.lock:
            return np.array([t - self.sent[s] for t, s, fb in self.received if since < t <= until and not fb])

    def close(self) -> None:
        self._stop.set()
        self._feeder.join(2)
        self.kill_inference()
        for e in (self.sub, self.queryable, self.token):
            e.undeclare()
        self.pub.undeclare()
        self.session.close()
        self.router.send_signal(signal.SIGTERM)
        self.router.wait(15)


def sensor_to_corrected(system: LiveSystem, seconds: float) -> np.ndarray:
    """Starts inference (if not running), waits for its model output, then records for `seconds`."""
    if system.inference is None:
        t = system.spawn_inference()
        system.wait_first(t, model=True, timeout=60)
    t0 = time.perf_counter()
    time.sleep(seconds)
    return system.latencies(t0, time.perf_counter())


def restart_times(system: LiveSystem, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n × (SIGKILL, spawn): seconds from spawn to the first output, and to the first model output."""
    if system.inference is None:
        t = system.spawn_inference()
        system.wait_first(t, model=True, timeout=60)
    first_any, first_model = [], []
    for _ in range(n):
        system.kill_inference()
        time.sleep(0.5)
        t = system.spawn_inference()
        a = system.wait_first(t, model=False)
        m = system.wait_first(t, model=True)
        if a is None or m is None:
            print("  restart: no output within 30 s", file=sys.stderr)
            continue
        first_any.append(a - t)
        first_model.append(m - t)
        time.sleep(1.0)
    return np.array(first_any), np.array(first_model)

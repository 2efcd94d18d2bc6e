"""Latency and throughput of the model, measured side by side in one run. Prints figures; asserts nothing.

1. in-process, through the inference service's own code path (Inference.handle per sample: window,
   model, prior, wheel and EKF baselines, three Odometry messages published): per-sample model
   latency and whole-step latency;
2. one training step on a mini-batch of 32 (OnlineLearner.step, the trainer's code);
3. offline batch inference throughput (Predictor.predict_batch, the evaluation's code);
4. the live system: an inference *process* behind a router, fed by the bridge at 25 Hz × speed, its
   model latency read from its status query (what the service itself measured);
5. a control without Zenoh or the service: the bare forward pass in a loop that sleeps 40 ms between
   calls, timing the first and the second call after each wake-up. On this VM the first call after
   an idle period is several times slower than the next one, whatever code runs.

Usage: python benchmarks/latency.py [--samples 5000] [--live-seconds 40] [--speeds 1,10]
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time

import numpy as np
import torch
import zenoh

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from odomlearn.common.io.fused import from_arrays  # noqa: E402
from odomlearn.common.learning.model import ModelConfig  # noqa: E402
from odomlearn.common.learning.online import OnlineConfig, OnlineLearner  # noqa: E402
from odomlearn.common.learning.predictor import Predictor  # noqa: E402
from odomlearn.common.learning.windowing import make_windows  # noqa: E402
from odomlearn.common.odometry.ekf import load_ekf_config  # noqa: E402
from odomlearn.common.odometry.robot import default_robot  # noqa: E402
from odomlearn.common.runtime import zconf  # noqa: E402
from odomlearn.common.runtime.client import alive_services, query_status  # noqa: E402
from odomlearn.common.sim.simulator import simulate  # noqa: E402
from odomlearn.common.wire import codec  # noqa: E402
from odomlearn.common.wire.keys import Keys  # noqa: E402
from odomlearn.common.wire.messages import WeightSnapshot  # noqa: E402
from odomlearn.services.inference.node import Inference  # noqa: E402

PAPER_INFERENCE_MS = 4.0  # TFLite float32, i3-4330TE, mean of 100 (paper §3.4)
PAPER_TRAIN_MS = 25.0  # per batch of 32, i7 12th gen, mean of 100 (paper §3.4)


def pct(a) -> str:
    a = np.asarray(a) * 1e3
    return f"p50 {np.percentile(a, 50):7.3f} ms   p99 {np.percentile(a, 99):7.3f} ms   mean {a.mean():7.3f} ms"


def trained_learner(trace, n_samples: int) -> OnlineLearner:
    learner = OnlineLearner(ModelConfig(), OnlineConfig())
    for s in from_arrays(trace.t[:n_samples], trace.u, trace.label, trace.label_valid, robot="bench"):
        learner.add(s)
        learner.train_available()
    return learner


def in_process(trace, learner: OnlineLearner, n: int) -> None:
    snap = learner.snapshot("bench", 1)
    robot = default_robot()
    noise, bias = load_ekf_config(robot.ekf_path())
    with zenoh.open(zconf.config("peer", listen=[])) as session:
        node = Inference(session, Keys(robot="bench"), robot, ekf_noise=noise, gyro_bias=bias, query_timeout=0.1)
        node.snapshots.queue.put(snap)
        node._load_pending_snapshots()
        samples = list(from_arrays(trace.t[:n], trace.u, trace.label, trace.label_valid, robot="bench", stream=1))
        steps = []
        for s in samples:
            t0 = time.perf_counter()
            node.handle(s)
            steps.append(time.perf_counter() - t0)
        lat = node.latency.buf[: min(node.latency.count, len(node.latency.buf))]
        node.close()
    print(f"  model (Predictor.predict inside Inference.handle), last {len(lat)} samples: {pct(lat)}")
    print(f"  whole step (window + model + wheel + EKF + 3 publishes), {len(steps)} samples:  {pct(steps[200:])}")


def training(trace, learner: OnlineLearner, n_steps: int) -> None:
    fresh = OnlineLearner(ModelConfig(), OnlineConfig())
    samples = from_arrays(trace.t, trace.u, trace.label, trace.label_valid, robot="bench")
    times = []
    for s in samples:
        fresh.add(s)
        while fresh.ready():
            t0 = time.perf_counter()
            fresh.step()
            times.append(time.perf_counter() - t0)
        if len(times) >= n_steps:
            break
    print(f"  OnlineLearner.step, batch 32, {len(times)} steps: {pct(times[10:])}")


def throughput(trace, learner: OnlineLearner) -> None:
    p = Predictor(learner.model, learner.model_cfg, learner.norm)
    w = make_windows(trace.u, 10)
    p.predict_batch(w[:4096])
    t0 = time.perf_counter()
    p.predict_batch(w)
    dt = time.perf_counter() - t0
    print(f"  Predictor.predict_batch on {len(w)} windows: {len(w) / dt:,.0f} windows/s ({dt:.2f} s)")


def wake_control(learner: OnlineLearner, n: int = 300) -> None:
    x = torch.zeros(1, 10, 8)
    first, second = [], []
    learner.model.eval()
    with torch.inference_mode():
        for _ in range(n):
            time.sleep(0.04)
            for out in (first, second):
                t0 = time.perf_counter()
                learner.model(x)
                out.append(time.perf_counter() - t0)
    print(f"  first call after waking:  {pct(first[10:])}")
    print(f"  second call after waking: {pct(second[10:])}")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def live(learner: OnlineLearner, seconds: float, speed: float) -> dict:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rconf = zconf.config("router", listen=[endpoint])
    robot = f"bench{os.getpid()}"
    keys = Keys(robot=robot)

    def cmd(mod: str, *a: str) -> list[str]:
        return [sys.executable, "-m", mod, "--connect", endpoint, "--robot", robot, "--log-level", "WARNING", *a]

    procs = []
    with zenoh.open(rconf) as router:
        procs.append(subprocess.Popen(cmd("odomlearn.services.inference", "--query-timeout", "0.5"), cwd=ROOT))
        deadline = time.monotonic() + 60
        while "inference" not in alive_services(router, keys) and time.monotonic() < deadline:
            time.sleep(0.2)
        # The snapshot names the robot (and the checksum covers it), so make it for this one.
        router.put(
            keys.weights,
            codec.encode(learner.snapshot(robot, 1)),
            encoding=zenoh.Encoding(codec.encoding_for(WeightSnapshot)),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        time.sleep(1.0)
        bridge = subprocess.Popen(
            cmd(
                "odomlearn.services.sensor_bridge",
                "--speed",
                str(speed),
                "--duration",
                str(seconds * speed),
                "--seed",
                "7",
            ),
            cwd=ROOT,
        )
        procs.append(bridge)
        bridge.wait(seconds + 60)
        time.sleep(0.5)
        status = query_status(router, keys, "inference") or {}
        for p in procs:
            p.terminate()
            p.wait(15)
    return status


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=5000, help="samples for the in-process measurement")
    ap.add_argument("--train-steps", type=int, default=300)
    ap.add_argument("--live-seconds", type=float, default=40.0, help="wall seconds per live run (0: skip)")
    ap.add_argument("--speeds", default="1,10", help="bridge speed factors for the live runs")
    args = ap.parse_args()
    torch.set_num_threads(1)  # what the services use: steady latency, no oversubscription
    print(f"odomlearn latency benchmark — torch {torch.__version__}, {os.cpu_count()} CPUs, 1 torch thread")
    trace = simulate("teleop", 600, seed=42)
    learner = trained_learner(trace, 3000)
    print("\n[1] inference service code path, in-process (paper: 4 ms mean, TFLite on an i3-4330TE)")
    in_process(trace, learner, args.samples)
    print("\n[2] training (paper: 25 ms per batch of 32, i7 12th gen)")
    training(trace, learner, args.train_steps)
    print("\n[3] offline batch inference")
    throughput(trace, learner)
    if args.live_seconds > 0:
        print("\n[4] live: inference process behind a router, model latency from its status query")
        for speed in [float(v) for v in args.speeds.split(",")]:
            st = live(learner, args.live_seconds, speed)
            lat = st.get("model_latency", {})
            c = st.get("counters", {})
            if lat.get("n"):
                print(
                    f"  {25 * speed:5.0f} Hz ({speed:g}× real time): model p50 {lat['p50_ms']:.3f} ms   "
                    f"p99 {lat['p99_ms']:.3f} ms over the last {lat['n']} samples; "
                    f"{c.get('published', 0)} samples published"
                )
            else:
                print(f"  {25 * speed:5.0f} Hz: no status from the inference service: {st}")
    print("\n[5] control: bare model forward, paced by time.sleep(0.04), no Zenoh, no service")
    wake_control(learner)
    print(f"\npaper, for comparison: {PAPER_INFERENCE_MS} ms mean inference, {PAPER_TRAIN_MS} ms per training batch")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Latency and throughput, measured side by side in one run. Prints figures; asserts nothing.

Every figure is one line `NAME: p50 X ms p99 Y ms` (extra words after it in parentheses), so a tool can
read it; `backend` is torch or onnx (common/learning/predictor.py), measured one after the other in
this run with the same snapshot:

  model_<backend>              the model (Predictor.predict) inside Inference.handle, back-to-back samples
  model_<backend>_25hz         the same, one sample every 40 ms (the real rate: the CPU idles in between)
  step_<backend>, step_<backend>_25hz   the whole Inference.handle (window, model, wheel, EKF, 3 publishes)
  predict_batch_<backend>      Predictor.predict_batch per chunk of 4096 windows (the evaluation's path)
  train_step, train_step_loop  OnlineLearner.step on a mini-batch of 32 (the trainer's code), and the step
                               as it was before (Adam's per-parameter loop), interleaved, same losses;
  train_step_unaveraged        interleaved too: the step without the published weights' average
  sensor_to_corrected_<backend>   an inference *process* behind a router process: from an outside
                               client's put of a FusedSample to its arrival of the Odometry on odom/corrected
  restart_to_first_output_<backend>   SIGKILL that process, spawn a new one: spawn → first model output at
                               the outside client (snapshot by query, backend build, window refill included)
  wake_first_onnx, wake_second_onnx   a control without Zenoh or the service: the bare ONNX Runtime
                               forward, paced by time.sleep(0.04); the first and the second call after waking

Usage: python benchmarks/latency.py [--samples 5000] [--paced 250] [--live-seconds 20] [--restarts 5]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np
import torch
import zenoh

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import live  # noqa: E402

from odomlearn.common.io.fused import from_arrays  # noqa: E402
from odomlearn.common.learning.model import ModelConfig  # noqa: E402
from odomlearn.common.learning.online import OnlineConfig, OnlineLearner  # noqa: E402
from odomlearn.common.learning.predictor import BACKENDS, Predictor  # noqa: E402
from odomlearn.common.learning.snapshot import signed, verify  # noqa: E402
from odomlearn.common.learning.windowing import make_windows  # noqa: E402
from odomlearn.common.odometry.ekf import load_ekf_config  # noqa: E402
from odomlearn.common.odometry.robot import default_robot  # noqa: E402
from odomlearn.common.runtime import zconf  # noqa: E402
from odomlearn.common.sim.simulator import simulate  # noqa: E402
from odomlearn.common.wire import signing  # noqa: E402
from odomlearn.common.wire.keys import Keys  # noqa: E402
from odomlearn.services.inference.node import Inference  # noqa: E402

PAPER_INFERENCE_MS = 4.0  # TFLite float32, i3-4330TE, mean of 100 (paper §3.4)
PAPER_TRAIN_MS = 25.0  # per batch of 32, i7 12th gen, mean of 100 (paper §3.4)


def line(name: str, seconds, extra: str = "") -> None:
    a = np.asarray(seconds, dtype=float) * 1e3
    if len(a) == 0:
        print(f"{name}: no data{f' ({extra})' if extra else ''}", flush=True)
        return
    tail = f" (n={len(a)}{', ' + extra if extra else ''})"
    print(f"{name}: p50 {np.percentile(a, 50):.3f} ms p99 {np.percentile(a, 99):.3f} ms{tail}", flush=True)


def trained_learner(trace, n_samples: int) -> OnlineLearner:
    learner = OnlineLearner(ModelConfig(), OnlineConfig())
    for s in from_arrays(trace.t[:n_samples], trace.u, trace.label, trace.label_valid, robot="bench"):
        learner.add(s)
        learner.train_available()
    return learner


def in_process(trace, snap, trusted: signing.TrustStore, backend: str, n: int, paced: int) -> None:
    """Inference.handle per sample, back-to-back (n samples) and then paced at 25 Hz (paced samples)."""
    robot = default_robot()
    noise, bias = load_ekf_config(robot.ekf_path())
    samples = list(from_arrays(trace.t[: n + paced], trace.u, trace.label, trace.label_valid, robot="bench", stream=1))
    with zenoh.open(zconf.config("peer", listen=[])) as session:
        node = Inference(
            session,
            Keys(robot="bench"),
            robot,
            trusted=trusted,
            ekf_noise=noise,
            gyro_bias=bias,
            query_timeout=0.1,
            backend=backend,
        )
        node.snapshots.put(snap)
        node._load_pending_snapshots()
        steps = []
        for s in samples[:n]:
            t0 = time.perf_counter()
            node.handle(s)
            steps.append(time.perf_counter() - t0)
        k = min(node.latency.count, len(node.latency.buf))
        line(f"model_{backend}", node.latency.buf[:k], "back-to-back")
        line(f"step_{backend}", steps[200:], "back-to-back")
        node.latency.count, node.latency.i = 0, 0
        steps, nxt = [], time.perf_counter()
        for s in samples[n:]:
            nxt += live.PERIOD
            time.sleep(max(0.0, nxt - time.perf_counter()))
            t0 = time.perf_counter()
            node.handle(s)
            steps.append(time.perf_counter() - t0)
        k = min(node.latency.count, len(node.latency.buf))
        line(f"model_{backend}_25hz", node.latency.buf[:k], "paced at 25 Hz")
        line(f"step_{backend}_25hz", steps, "paced at 25 Hz")
        node.close()


def batch_throughput(trace, snap, backend: str) -> None:
    p = Predictor.from_snapshot(snap, backend=backend)
    w = make_windows(trace.u, 10)
    chunk = 4096
    p.predict_batch(w[:chunk])
    times = []
    for i in range(0, len(w) - chunk + 1, chunk):
        t0 = time.perf_counter()
        p.predict_batch(w[i : i + chunk], batch=chunk)
        times.append(time.perf_counter() - t0)
    rate = chunk / np.median(times)
    line(f"predict_batch_{backend}", times, f"per {chunk} windows, {rate:,.0f} windows/s")


def training(trace, n_steps: int) -> None:
    """OnlineLearner.step as the trainer runs it, and beside it (same batches, same seed, steps
    interleaved so all see the same machine) the step as it was before the batched optimiser: Adam's per-parameter
    Python loop (foreach=False; the losses must agree to 1e-6), and the step without the published
    weights' average (average_steps=0: what the average costs)."""
    learners = {"train_step": OnlineLearner(ModelConfig(), OnlineConfig())}
    learners["train_step_loop"] = OnlineLearner(ModelConfig(), OnlineConfig())
    learners["train_step_unaveraged"] = OnlineLearner(ModelConfig(), OnlineConfig(average_steps=0))
    ref = learners["train_step_loop"]
    ref.opt = torch.optim.Adam(
        ref.model.parameters(), lr=ref.cfg.lr, betas=(ref.cfg.beta1, ref.cfg.beta2), eps=ref.cfg.eps, foreach=False
    )
    times: dict[str, list[float]] = {k: [] for k in learners}
    losses: dict[str, list[float]] = {k: [] for k in learners}
    for s in from_arrays(trace.t, trace.u, trace.label, trace.label_valid, robot="bench"):
        for lr in learners.values():
            lr.add(s)
        while ref.ready():
            for name, lr in learners.items():
                torch.manual_seed(len(losses[name]))  # the same dropout masks for both
                t0 = time.perf_counter()
                losses[name].append(lr.step())
                times[name].append(time.perf_counter() - t0)
        if len(times["train_step"]) >= n_steps:
            break
    dloss = float(np.max(np.abs(np.subtract(losses["train_step"], losses["train_step_loop"]))))
    line("train_step_loop", times["train_step_loop"][10:], "batch 32, before: Adam's per-parameter loop")
    line("train_step_unaveraged", times["train_step_unaveraged"][10:], "batch 32, without the weight average")
    line(
        "train_step", times["train_step"][10:], f"batch 32, OnlineLearner.step; max |Δloss| {dloss:.1e} over {n_steps}"
    )


def wake_control(snap, n: int = 250) -> None:
    p = Predictor.from_snapshot(snap, backend="onnx")
    x = p.norm.inputs(verify(snap).probe[:1])
    first, second = [], []
    for _ in range(n):
        time.sleep(live.PERIOD)
        for out in (first, second):
            t0 = time.perf_counter()
            p.net(x)
            out.append(time.perf_counter() - t0)
    line("wake_first_onnx", first[10:], "control: bare forward, first call after 40 ms asleep")
    line("wake_second_onnx", second[10:], "control: the call right after it")


def live_runs(trace, learner: OnlineLearner, seconds: float, restarts: int) -> None:
    keys = tempfile.mkdtemp(prefix="odomlearn-bench-keys-")
    key, pub = signing.write_keypair(keys)  # inference loads only snapshots its trusted key signed
    signer = signing.Signer.from_file(key)
    for backend in BACKENDS[::-1]:  # torch first, as before
        system = live.LiveSystem(
            trace,
            lambda robot: signed(learner.snapshot(robot, 1), signer),
            ("--backend", backend, "--trusted-keys", str(pub)),
        )
        try:
            line(f"sensor_to_corrected_{backend}", live.sensor_to_corrected(system, seconds), "outside client, router")
            first_any, first_model = live.restart_times(system, restarts)
            line(
                f"restart_to_first_output_{backend}",
                first_model,
                f"spawn → first model output; first output of any kind p50 {np.median(first_any) * 1e3:.0f} ms"
                if len(first_any)
                else "",
            )
        finally:
            system.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=5000, help="back-to-back samples for the in-process measurement")
    ap.add_argument("--paced", type=int, default=250, help="samples paced at 25 Hz for the in-process measurement")
    ap.add_argument("--train-steps", type=int, default=300)
    ap.add_argument("--live-seconds", type=float, default=20.0, help="seconds of live traffic per backend (0: skip)")
    ap.add_argument("--restarts", type=int, default=5, help="kill/spawn cycles per backend")
    args = ap.parse_args()
    torch.set_num_threads(1)  # what the services use: steady latency, no oversubscription
    import onnxruntime

    print(
        f"odomlearn latency benchmark — torch {torch.__version__}, onnxruntime {onnxruntime.__version__}, "
        f"{os.cpu_count()} CPUs, 1 thread per backend, load average {os.getloadavg()[0]:.1f}",
        flush=True,
    )
    trace = simulate("teleop", 600, seed=42)
    learner = trained_learner(trace, 3000)
    signer = signing.Signer.generate()
    trusted = signing.TrustStore([signer.private.public_key()])
    snap = signed(learner.snapshot("bench", 1), signer)
    for backend in BACKENDS[::-1]:
        in_process(trace, snap, trusted, backend, args.samples, args.paced)
    for backend in BACKENDS[::-1]:
        batch_throughput(trace, snap, backend)
    training(trace, args.train_steps)
    if args.live_seconds > 0:
        live_runs(trace, learner, args.live_seconds, args.restarts)
    wake_control(snap)
    print(f"paper, for comparison: {PAPER_INFERENCE_MS} ms mean inference, {PAPER_TRAIN_MS} ms per training batch")
    print(f"load average at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Speed of the offline computations that tests used to time: Segment Error on a long trajectory, the
metrics service's per-report work, and the simulator. Prints figures; asserts nothing.

1. metrics.segment_errors on 100,000 poses (L = 5 m): the evaluation scores whole sessions this way
   (the test suite bounded it at 300 ms before the bound moved here);
2. metrics.segment_error_count on a 60 s window (1,500 poses, the default lengths): what the metrics
   service computes for each source in each 1 Hz report;
3. simulate("teleop", 300 s): 7,500 samples, what the tests and the demo generate (the test suite
   bounded it at 3 s).

One process, one thread of numpy work; the machine is shared, so compare medians within one run.
Each figure prints as `NAME: p50 X ms p99 Y ms` (p99 over few repeats is close to the maximum).

Usage: python benchmarks/compute.py [--repeats 30] [--sim-repeats 5]
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import numpy as np

from odomlearn.common.odometry import metrics
from odomlearn.common.odometry.se2 import integrate
from odomlearn.common.sim.simulator import simulate


def timed(fn: Callable[[], object], repeats: int, warmup: int = 1) -> np.ndarray:
    for _ in range(warmup):
        fn()
    out = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t0
    return out


def line(name: str, seconds: np.ndarray, extra: str = "") -> None:
    ms = seconds * 1e3
    print(f"{name}: p50 {np.percentile(ms, 50):.3f} ms p99 {np.percentile(ms, 99):.3f} ms{extra}")


def curvy(n: int, seed: int) -> np.ndarray:
    """A random drive of n poses (up to 0.2 m and ±0.1 rad per step)."""
    rng = np.random.default_rng(seed)
    d = np.column_stack([rng.uniform(0.0, 0.2, n), rng.normal(0, 0.01, n), rng.normal(0, 0.1, n)])
    return integrate((0.0, 0.0, 0.0), d)[1:]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=30, help="repeats of the metric measurements")
    ap.add_argument("--sim-repeats", type=int, default=5, help="repeats of the 300 s simulation")
    args = ap.parse_args(argv)
    print(f"odomlearn compute benchmark — numpy {np.__version__}, {os.cpu_count()} CPUs")

    gt = curvy(100_000, seed=2)
    est = gt + np.random.default_rng(3).normal(0, 0.01, gt.shape)
    n_seg = len(metrics.segment_errors(gt, est, 5.0))
    line(
        "segment_errors_100k_poses",
        timed(lambda: metrics.segment_errors(gt, est, 5.0), args.repeats),
        f"  ({n_seg} segments of 5 m)",
    )

    w_gt = gt[:1500]
    w_est = est[:1500]
    line(
        "metrics_report_window_1500_poses",
        timed(lambda: metrics.segment_error_count(w_gt, w_est, metrics.DEFAULT_LENGTHS), args.repeats),
        f"  (lengths {', '.join(f'{L:g}' for L in metrics.DEFAULT_LENGTHS)} m, per source per report)",
    )

    sim = timed(lambda: simulate("teleop", 300.0, seed=9), args.sim_repeats)
    line("simulate_teleop_300s", sim, f"  ({300.0 / np.median(sim):.0f}× real time)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

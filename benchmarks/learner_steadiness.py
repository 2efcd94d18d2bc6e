"""How steady is what the online learner publishes? Snapshot by snapshot, against the simulator's truth.

For each seed: a 30-minute drive (the demo's: `--profile teleop`) is learned online in arrival order,
as the trainer does (OnlineLearner, a snapshot every 50 Adam steps). At every snapshot the benchmark
takes, side by side from the same training run, the raw weights (the paper's: what was published
before) and their exponential averages over each `--horizons` number of steps (common/learning/
online.WeightAverage; the learner's default is the published one), each with the heading the
learner chose. Every snapshot is then held fixed over a held-out 10-minute drive of another seed
(its gyro compensated by the bias estimator run over it with its VIO, as while VIO is healthy) and
scored against that drive's truth:

    scale   Σ dx_model / Σ dx_true over the moving samples (1 = the right distance)
    crab    (Σ dy_model − Σ dy_true) / Σ |dx_true| [mm/m]: sideways drift per metre driven
    SE_xy   Segment Error over 1, 2, 4 m [m]
    60 s    median end error of 60 s open-loop stretches started every 30 s at the true pose [m]

and the spread of scale and crab across the snapshots published after the first 5 minutes
(population std) is what the goals are about (≤ 0.2 % and ≤ 1 mm/m).

Standstill: on the training drive, every sample whose newest wheel reading is still
(common/odometry/kinematics.wheels_still) is predicted by the snapshot out before it; the sum of
the learned steps' translation is compared with the truth's over the same samples, with the
predictor's standstill rule (what inference publishes) and without it (the network alone).

    python benchmarks/learner_steadiness.py [--seeds 1 2 3 4 5] [--horizons 200 800 800@0 poly3] [--json FILE]

About 3 minutes a seed on the shared 2-core machine. Results: docs/model.md.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time

import numpy as np
from tqdm import tqdm

from odomlearn.common.learning.config import ModelConfig
from odomlearn.common.learning.online import OnlineConfig, OnlineLearner, WeightAverage, with_heading
from odomlearn.common.learning.predictor import Predictor
from odomlearn.common.learning.windowing import make_windows
from odomlearn.common.odometry import se2
from odomlearn.common.odometry.gyro_bias import compensate, estimate_bias
from odomlearn.common.odometry.kinematics import wheels_still
from odomlearn.common.odometry.metrics import segment_error
from odomlearn.common.odometry.robot import default_robot
from odomlearn.common.sim.simulator import JackalSimulator
from odomlearn.common.wire.channels import CHANNELS, DT
from odomlearn.common.wire.messages import FusedSample

log = logging.getLogger("benchmark.steadiness")
_VL, _VR, _WZ = CHANNELS.index("v_l"), CHANNELS.index("v_r"), CHANNELS.index("wz")
PUBLISH_EVERY = 50  # optimiser steps between snapshots: the trainer's default
SETTLE_S = 300.0  # snapshots published before this are left out of the spread


def true_steps(truth: np.ndarray) -> np.ndarray:
    """(N, 3) the true pose change into each sample, in the body frame before it (row 0 zero)."""
    d = np.zeros_like(truth)
    d[1:] = se2.relative(truth[:-1], truth[1:])
    return d


def score(pred: Predictor, windows: np.ndarray, truth: np.ndarray, T: int) -> dict[str, float]:
    """A snapshot held fixed over the held-out drive (windows end at samples T − 1 …)."""
    d = np.zeros((len(truth), 3))
    d[T - 1 :] = pred.predict_batch(windows)
    d[: T - 1] = 0.0
    dt = true_steps(truth)
    moving = np.abs(dt[:, 0]) > 1e-5
    moving[: T - 1] = False
    dist = float(np.abs(dt[moving, 0]).sum())
    est = se2.integrate(truth[T - 1], d[T:])
    gt = truth[T - 1 :]
    se_xy, _ = segment_error(gt, est, (1.0, 2.0, 4.0))
    h = int(round(60.0 / DT))
    ends = []
    for s in range(T - 1, len(truth) - h, int(round(30.0 / DT))):
        p = se2.integrate(truth[s], d[s + 1 : s + h + 1])[-1]
        ends.append(float(np.hypot(*(p[:2] - truth[s + h, :2]))))
    return {
        "scale": float(d[moving, 0].sum() / dt[moving, 0].sum()),
        "crab_mm_per_m": float((d[moving, 1].sum() - dt[moving, 1].sum()) / dist * 1e3),
        "se_xy": float(se_xy),
        "end60_median": float(np.median(ends)),
    }


def predictor_of(learner: OnlineLearner, model) -> Predictor:
    assert learner.norm is not None
    choice = learner.heading.choice() if learner.heading is not None else learner.model_cfg.heading
    m, cfg, norm = with_heading(model, learner.model_cfg, learner.norm, choice)
    m.eval()
    return Predictor.from_torch(m, cfg, norm)


def variants_of(specs: list[str]) -> list[str]:
    """Averages to compare: N (an exponential average over N steps after the learner's default
    warm-up), N@A (after A steps), polyE (polynomial-decay averaging with eta E, capped at the
    learner's default N)."""
    return [s if s.startswith("poly") else f"ema{s}" for s in specs]


def average_of(variant: str, model) -> WeightAverage:
    cfg = OnlineConfig()
    if variant.startswith("poly"):
        return WeightAverage(model, cfg.average_steps, 0, eta=float(variant[4:]))
    steps, _, after = variant[3:].partition("@")
    return WeightAverage(model, int(steps), int(after) if after else cfg.average_after)


def run_seed(seed: int, horizons: list[str], minutes: float, hold_minutes: float) -> dict:
    robot = default_robot()
    cfg = ModelConfig.for_robot(robot)
    T = cfg.T
    tr = JackalSimulator("teleop", seed).run(minutes * 60.0)
    held = JackalSimulator("teleop", seed + 1000).run(hold_minutes * 60.0)
    hb = estimate_bias(held.u, held.label[:, 2], held.label_valid)
    hw = make_windows(hb.compensated(held.u), T)
    learner = OnlineLearner(cfg, OnlineConfig(seed=seed, average_steps=0))  # the raw weights; averages below
    averages = {v: average_of(v, learner.model) for v in variants_of(horizons)}
    variants = ["raw", *averages]
    snaps: dict[str, list[dict]] = {v: [] for v in variants}
    times: list[float] = []
    rows = np.empty_like(tr.u, dtype=np.float32)
    owner = np.full(len(tr), -1)
    live: dict[str, list[Predictor]] = {v: [] for v in variants}
    t0 = time.monotonic()
    for i in tqdm(range(len(tr)), desc=f"seed {seed}", unit="sample", mininterval=5, leave=False):
        lab = tuple(float(v) for v in tr.label[i]) if tr.label_valid[i] else None
        assert learner.bias is not None
        rows[i] = compensate(tr.u[i], learner.bias.bias)  # the window as inference has it
        learner.add(FusedSample.from_row("jackal", 1, i, i * 40_000_000 + 1, tr.u[i], lab))
        while learner.ready():
            learner.step()
            for avg in averages.values():
                avg.update(learner.model)
            if learner.steps % PUBLISH_EVERY == 0:
                times.append(i * DT)
                for v in variants:
                    model = learner.model if v == "raw" else averages[v].model
                    p = predictor_of(learner, model)
                    live[v].append(p)
                    snaps[v].append(score(p, hw, held.truth, T))
        owner[i] = len(times) - 1
    log.info("seed %d: %d steps, %d snapshots, %.0f s", seed, learner.steps, len(times), time.monotonic() - t0)
    # Standstill on the training drive: the snapshot out before each still sample predicts it.
    last = rows
    still = wheels_still(last[:, _VL], last[:, _VR], last[:, _WZ])
    still[: T - 1] = False
    still &= owner >= 0
    idx = np.flatnonzero(still)
    truth_step = np.hypot(*true_steps(tr.truth)[:, :2].T)
    standstill = {"samples": int(len(idx)), "truth_cm": float(truth_step[idx].sum() * 100)}
    for v in variants:
        with_rule = without = 0.0
        for k in np.unique(owner[idx]):
            sel = idx[owner[idx] == k]
            w = np.stack([rows[j - T + 1 : j + 1] for j in sel])
            p = live[v][k]
            with_rule += float(np.hypot(*p.predict_batch(w)[:, :2].T).sum())
            without += float(np.hypot(*p.network_deltas(w)[:, :2].T).sum())
        standstill[v] = {"with_rule_cm": with_rule * 100, "network_alone_cm": without * 100}
    settled = [k for k, t in enumerate(times) if t >= SETTLE_S]
    out = {"seed": seed, "times_s": times, "snapshots": snaps, "standstill": standstill, "spread": {}}
    for v in variants:
        sc = np.array([snaps[v][k]["scale"] for k in settled])
        cr = np.array([snaps[v][k]["crab_mm_per_m"] for k in settled])
        se = np.array([snaps[v][k]["se_xy"] for k in settled])
        e60 = np.array([snaps[v][k]["end60_median"] for k in settled])
        out["spread"][v] = {
            "n": len(settled),
            "scale_mean": float(sc.mean()),
            "scale_std_pct": float(sc.std() * 100),
            "crab_mean": float(cr.mean()),
            "crab_std": float(cr.std()),
            "se_xy_median": float(np.median(se)),
            "end60_median": float(np.median(e60)),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument(
        "--horizons",
        nargs="+",
        default=["200", str(OnlineConfig().average_steps)],
        help="averages: N (over N steps after the default warm-up), N@A (after A steps), polyE (eta E)",
    )
    ap.add_argument("--minutes", type=float, default=30.0, help="training drive [min] (the demo's)")
    ap.add_argument("--hold-minutes", type=float, default=10.0, help="held-out drive [min]")
    ap.add_argument("--json", help="write every figure here")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    results = [run_seed(s, args.horizons, args.minutes, args.hold_minutes) for s in args.seeds]
    variants = ["raw", *variants_of(args.horizons)]
    print(f"\nsnapshots after the first {SETTLE_S / 60:g} min, each held fixed over a held-out drive (vs truth):")
    head = ("seed", "weights", "n", "scale", "±%", "crab", "±mm/m", "SE_xy", "60 s")
    print(" ".join(f"{h:>{w}}" for h, w in zip(head, (4, 8, 3, 7, 6, 7, 6, 7, 6))))
    for r in results:
        for v in variants:
            s = r["spread"][v]
            print(
                f"{r['seed']:>4} {v:>8} {s['n']:>3} {s['scale_mean']:>7.4f} {s['scale_std_pct']:>6.2f} "
                f"{s['crab_mean']:>7.2f} {s['crab_std']:>6.2f} {s['se_xy_median']:>7.4f} {s['end60_median']:>6.3f}"
            )
    print("\nmedian over seeds:")
    for v in variants:
        med = {k: float(np.median([r["spread"][v][k] for r in results])) for k in results[0]["spread"][v] if k != "n"}
        print(
            f"{v:>8}: scale ± {med['scale_std_pct']:.2f} %, crab ± {med['crab_std']:.2f} mm/m, "
            f"SE_xy {med['se_xy_median']:.4f} m, 60 s end {med['end60_median']:.3f} m"
        )
    print("\nstandstill (training drive, the snapshot out before each still sample) [cm per 1,000 still samples]:")
    for r in results:
        st = r["standstill"]
        k = 1000.0 / max(st["samples"], 1)
        parts = ", ".join(
            f"{v} {st[v]['with_rule_cm'] * k:.2f} (network alone {st[v]['network_alone_cm'] * k:.2f})" for v in variants
        )
        print(f"seed {r['seed']}: {st['samples']} still samples, truth {st['truth_cm'] * k:.2f}; {parts}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "results": results}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())

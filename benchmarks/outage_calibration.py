"""Outage benchmark: is the fused odometry's covariance calibrated at the end of VIO outages?

The live code path (common/odometry/outputs.py and fused.py, exactly what the inference service
runs) on simulated sessions: for each seed a 40-minute drive (`--profile`, teleop by default), learned
online over its whole length as the trainer does (OnlineLearner with its own gyro-bias estimator, a
snapshot every 50 steps; each sample predicted by the snapshot out before it, on ONNX Runtime, its
window compensated with the service's bias estimate as inference does); the service runs over the
whole drive with VIO (the error models and the bias estimate fit online from the accepted VIO poses,
as live). After the first 20 minutes, every `--every` seconds, an outage of each duration is branched
off the running service: the fused odometry is copied and fed the samples with their VIO hidden, the
δx of the snapshot that was out when the outage began (no label reaches the trainer in an outage) and
the bias estimate frozen as the service freezes it; at the end it is compared with the VIO pose there
(the error the hand-over then removes). This is the VIO-outage protocol of `odomlearn eval`
(tools/evaluation/outage.py: states frozen at the start, errors against VIO at the end, durations
sharing their starts) on the live service's state, whose covariance it checks. Five rows per outage:

    fused (learned)  the fused odometry as it is, driven by the learned δx
    corrected        the corrected odometry as published (open-loop since the drive's start: the
                     whole service is copied and run through the outage, VIO hidden)
    fused (wheel)    the same fused state driven by the raw wheel δ (a worst case: without a model the
                     service now dead-reckons with the gyro-wheel prior, which is better)
    EKF              the EKF baseline restarted at the last VIO pose, with the covariance the service
                     publishes for it (its path's fitted error model and the frozen-bias terms)
    EKF (own P)      the same EKF under its own filter covariance (not published: for comparison)

Reported per duration: the fraction of end-of-outage errors inside the 95 % ellipsoid of the
source's covariance (3 DOF: NEES ≤ 7.81; also position alone ≤ 5.99 and heading alone ≤ 3.84), the
mean NEES (3 if calibrated), median errors. The goal for the fused and the corrected odometry is
90–98 % inside with a mean NEES of 2–4.
Outages branched from one drive overlap in time and share that drive's model errors: the effective
number of independent outages is smaller than n, the more so the longer the outage.

    python benchmarks/outage_calibration.py [--seeds 1 2 3] [--durations 30 60 120 300] [--json FILE]
        [--raw FILE.npz] [--plot FILE.png] [--cache DIR]
    python benchmarks/outage_calibration.py --from-raw FILE.npz [--plot FILE.png]   # figures again, no run

One line per duration and source (per-component mean NEES: 2 for position and 1 for heading if
calibrated); about 17 minutes on the shared 2-core machine (run it with nice -n 5; --cache DIR keeps
the trained snapshots for a rerun, which then takes about 15), half of it running the whole service
through each outage for the corrected row. Results: docs/fused.md.
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from odomlearn.common.learning.config import ModelConfig
from odomlearn.common.learning.online import OnlineConfig, OnlineLearner
from odomlearn.common.learning.predictor import Predictor
from odomlearn.common.learning.windowing import StreamWindow, make_windows
from odomlearn.common.odometry.ekf import PlanarEkf, load_ekf_config
from odomlearn.common.odometry.error_model import OutageWalks, Propagation, publishable
from odomlearn.common.odometry.gyro_bias import compensate
from odomlearn.common.odometry.outputs import Odometries
from odomlearn.common.odometry.robot import default_robot
from odomlearn.common.odometry.se2 import as_tuple, relative_scalar, wrap_scalar
from odomlearn.common.sim.simulator import JackalSimulator
from odomlearn.common.wire import codec
from odomlearn.common.wire.channels import DT
from odomlearn.common.wire.messages import FusedSample, WeightSnapshot

log = logging.getLogger("benchmark.outage")
CHI2_95 = {3: 7.815, 2: 5.991, 1: 3.841}
SOURCES = ("fused_learned", "corrected", "fused_wheel", "ekf", "ekf_own_P")
LABELS = {
    "fused_learned": "fused (learned)",
    "corrected": "corrected",
    "fused_wheel": "fused (wheel)",
    "ekf": "EKF",
    "ekf_own_P": "EKF (own P)",
}


@dataclass
class Trials:
    """End-of-outage errors and covariances of one source at one duration."""

    err: list[np.ndarray] = field(default_factory=list)
    cov: list[np.ndarray] = field(default_factory=list)

    def add(self, e: np.ndarray, P: np.ndarray) -> None:
        self.err.append(e)
        self.cov.append(P)

    def summary(self, full: bool = False) -> dict:
        E, P = np.array(self.err), np.array(self.cov)
        nees3 = np.array([e @ np.linalg.solve(p, e) for e, p in zip(E, P)])
        nees2 = np.array([e[:2] @ np.linalg.solve(p[:2, :2], e[:2]) for e, p in zip(E, P)])
        nees1 = E[:, 2] ** 2 / P[:, 2, 2]
        return {
            "n": len(E),
            "inside95": float(np.mean(nees3 <= CHI2_95[3])),
            "inside95_xy": float(np.mean(nees2 <= CHI2_95[2])),
            "inside95_theta": float(np.mean(nees1 <= CHI2_95[1])),
            "mean_nees": float(np.mean(nees3)),
            "mean_nees_xy": float(np.mean(nees2)),  # 2 if calibrated
            "mean_nees_theta": float(np.mean(nees1)),  # 1 if calibrated
            "median_xy_m": float(np.median(np.hypot(E[:, 0], E[:, 1]))),
            "median_theta_rad": float(np.median(np.abs(E[:, 2]))),
            "median_sigma_xy_m": float(np.median(np.sqrt(P[:, 0, 0] + P[:, 1, 1]))),
        } | ({"nees": nees3} if full else {})


class Model:
    """The online-learned model along one drive, as inference has it: snapshot k (one every 50 Adam
    steps, as the trainer publishes) predicts the samples after it until the next one. The trainer's
    learner compensates the gyro bias itself (its own estimator); inference compensates the model's
    window with the service's estimator (run_seed)."""

    def __init__(self, tr, robot, seed: int, cache: str | None) -> None:
        self.cfg = ModelConfig.for_robot(robot)
        self.T = self.cfg.T
        snaps = _load(cache) if cache and os.path.exists(cache) else None
        if snaps is None:
            snaps, self.owner, steps, secs = self._train(tr, seed)
            log.info("seed %d: %d optimiser steps, %d snapshots in %.0f s", seed, steps, len(snaps), secs)
            if cache:
                np.savez(cache, owner=self.owner, **{f"s{k}": np.frombuffer(b, np.uint8) for k, b in enumerate(snaps)})
        else:
            snaps, self.owner = snaps
            log.info("seed %d: %d snapshots from %s", seed, len(snaps), cache)
        # The service's default backend (ONNX Runtime), one thread.
        self.preds = [Predictor.from_snapshot(codec.decode(b, None, WeightSnapshot), self.cfg) for b in snaps]

    def _train(self, tr, seed: int):
        learner = OnlineLearner(self.cfg, OnlineConfig(seed=seed))
        owner = np.full(len(tr), -1)
        snaps: list[bytes] = []
        t0 = time.monotonic()
        for i in tqdm(range(len(tr)), desc=f"seed {seed}: online training", unit="sample", mininterval=5, leave=False):
            lab = tuple(float(v) for v in tr.label[i]) if tr.label_valid[i] else None
            learner.add(FusedSample.from_row("jackal", 1, i, i * 40_000_000 + 1, tr.u[i], lab))
            while learner.ready():
                learner.step()
                if learner.steps % 50 == 0:
                    snaps.append(codec.encode(learner.snapshot("jackal", len(snaps) + 1)))
            owner[i] = len(snaps) - 1  # sample i is predicted by the snapshot out before it
        return snaps, owner, learner.steps, time.monotonic() - t0

    def one(self, window: np.ndarray | None, k: int):
        """The δx of one (T, C) window with snapshot k (None: no window or no snapshot yet)."""
        if window is None or k < 0:
            return None
        v = self.preds[k].predict(window)
        return (float(v[0]), float(v[1]), float(v[2]))

    def batch(self, rows: np.ndarray, k: int) -> list:
        """The δx of every window of consecutive compensated rows (one per row from row T − 1 on)."""
        d = self.preds[k].predict_batch(make_windows(rows, self.T))
        return [(float(v[0]), float(v[1]), float(v[2])) for v in d]


def _load(path: str):
    with np.load(path) as z:
        keys = sorted((k for k in z.files if k.startswith("s")), key=lambda k: int(k[1:]))
        return [z[k].tobytes() for k in keys], z["owner"]


def run_seed(seed: int, args, robot, noise, gyro_bias, results: dict, params: dict) -> None:
    tr = JackalSimulator(args.profile, seed).run(args.minutes * 60.0)
    n = len(tr)
    name = f"snapshots-{args.profile}-seed{seed}-{args.minutes:g}min.npz"
    cache = None if args.cache is None else os.path.join(args.cache, name)
    model = Model(tr, robot, seed, cache)
    T = model.T
    labels = [tuple(float(v) for v in tr.label[i]) if tr.label_valid[i] else None for i in range(n)]
    stamps = [10**18 + i * 40_000_000 for i in range(n)]
    d_wheel = [tuple(float(v) for v in robot.wheel_deltas(tr.u[i, 0], tr.u[i, 1])) for i in range(n)]
    od = Odometries(robot, ekf_noise=noise, gyro_bias=gyro_bias)
    every = int(round(args.every / DT))
    first = max(int(round(args.learn_minutes * 60.0 / DT)), T)
    starts = {i for i in range(first, n, every) if labels[i] is not None}
    window = StreamWindow(T)
    rows = np.empty((n, tr.u.shape[1]), dtype=np.float32)  # each sample as the model's window has it
    for i in tqdm(range(n), desc=f"seed {seed}: service + outages", unit="sample", mininterval=5, leave=False):
        # As inference: the window gets wz minus the service's bias estimate before this sample.
        rows[i] = compensate(tr.u[i], od.bias.bias)
        d_model = model.one(window.push(i, rows[i]), int(model.owner[i]))
        for _ in od.step(1, i, stamps[i], tr.u[i], labels[i], d_model):
            pass
        if i not in starts or od.fused.in_outage:
            continue
        ends = {}
        for dur in args.durations:
            h = int(round(dur / DT))
            end = next((k for k in range(i + h, min(i + h + 250, n)) if labels[k] is not None), None)
            if end is not None:
                ends[dur] = end
        if not ends:
            continue
        last = max(ends.values())
        service = copy.deepcopy(od)  # the whole service through the outage: the corrected odometry
        # Through the outage no label reaches the trainer (the snapshot out at its start predicts it
        # all) nor the bias estimator (the service freezes it once the fused odometry is in outage).
        bias = copy.deepcopy(od.bias)
        applied = np.empty(last - i)
        for j, k in enumerate(range(i + 1, last + 1)):
            applied[j] = bias.bias
            bias.frozen = (k - i) * DT > od.fused_cfg.stale_after + 1e-9
            bias.update(tr.u[k], None)
        u_out = compensate(tr.u[i + 1 : last + 1], applied)
        d_out = model.batch(np.concatenate([rows[i - T + 2 : i + 1], u_out]), int(model.owner[i]))  # i + 1 … last
        at_end = {end: dur for dur, end in ends.items()}
        for j, k in enumerate(range(i + 1, last + 1)):
            for est in service.step(1, k, stamps[k], tr.u[k], None, d_out[j]):
                if est.source == "model" and k in at_end:
                    results[at_end[k]]["corrected"].add(_err(np.array(labels[k]), est.pose), est.covariance)
        for dur, end in ends.items():
            m = end - i
            branch(od, i, end, u_out[:m], d_out[:m], d_wheel, labels, stamps, robot, noise, gyro_bias, results[dur])
    log.info(
        "seed %d: fused status %s; gyro bias %s; frozen-bias fit %s",
        seed,
        od.fused.status(),
        od.bias.status(),
        od.frozen.status(),
    )
    params[seed] = {k: m.params() for k, m in od.models.items()} | {"frozen_bias": od.frozen.status()}


def branch(od, i, end, u_out, d_out, d_wheel, labels, stamps, robot, noise, gyro_bias, res) -> None:
    """An outage from sample i (its VIO the last good one) to `end`: the dead-reckonings at `end`.
    u_out, d_out: the samples i + 1 … end as the EKF gets them (compensated) and their learned δx."""
    truth = np.array(labels[end])
    for name in ("fused_learned", "fused_wheel"):
        fz = copy.deepcopy(od.fused)
        for j, k in enumerate(range(i + 1, end + 1)):
            learned = name == "fused_learned"
            d = d_out[j] if learned else d_wheel[k]
            est = fz.step(stamps[k] * 1e-9, None, d, "learned" if learned else "wheel")
        res[name].add(_err(truth, est.pose), est.covariance)
    # The EKF restarted at the last VIO pose: its published covariance (its fitted error model and
    # the frozen-bias terms, as the service computes them) and its own filter P.
    ekf = PlanarEkf(noise, robot.track_eff, start=labels[i], gyro_bias=gyro_bias)
    prop, walks = Propagation(labels[i], 1, robot.sample_period), OutageWalks(labels[i])
    f = od.fused
    for j in range(end - i):
        prev = as_tuple(ekf.pose)
        walks.update((j + 1) * DT > od.fused_cfg.stale_after + 1e-9, prev, f.rate_var, f.rate_walk)
        pose, P = ekf.step(u_out[j], robot.sample_period)
        prop.step(relative_scalar(prev, as_tuple(pose)))
        walks.step(prop.pose, DT, DT)
    m = od.models["ekf"]
    fitted = prop.covariance([m.theta], intercept=m.label_noise) + walks.covariance(prop.pose, f.rate_walk)
    res["ekf"].add(_err(truth, tuple(pose)), publishable(fitted))
    res["ekf_own_P"].add(_err(truth, tuple(pose)), P)


def _err(truth: np.ndarray, pose) -> np.ndarray:
    return np.array([truth[0] - pose[0], truth[1] - pose[1], wrap_scalar(float(truth[2] - pose[2]))])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--durations", type=float, nargs="+", default=[30.0, 60.0, 120.0, 300.0])
    p.add_argument("--profile", default="teleop", help="simulator profile of the drives (docs/simulator.md)")
    p.add_argument("--minutes", type=float, default=40.0, help="length of each drive")
    p.add_argument("--learn-minutes", type=float, default=20.0, help="no outage before this (the model learns)")
    p.add_argument("--every", type=float, default=20.0, help="seconds between outage starts")
    p.add_argument("--json", help="write the figures here")
    p.add_argument("--raw", help="write every end-of-outage error and covariance here (.npz)")
    p.add_argument("--plot", help="write the calibration figure here (.png)")
    p.add_argument("--from-raw", help="no run: the figures (and --plot) of a --raw file written before")
    p.add_argument("--cache", help="folder for the trained models' predictions (reused when present)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    out: dict = {}
    if args.from_raw:
        results = _load_raw(args.from_raw)
        args.durations = sorted(results)
    else:
        import torch

        torch.set_num_threads(args.threads)
        robot = default_robot()
        noise, gyro_bias = load_ekf_config(robot.ekf_path())
        results = {d: {s: Trials() for s in SOURCES} for d in args.durations}
        params: dict = {}
        t0 = time.monotonic()
        for seed in args.seeds:
            run_seed(seed, args, robot, noise, gyro_bias, results, params)
        out = {
            "seeds": args.seeds,
            "profile": args.profile,
            "minutes": args.minutes,
            "learn_minutes": args.learn_minutes,
            "every_s": args.every,
            "seconds": time.monotonic() - t0,
            "error_model_params": params,
        }
    for d in args.durations:
        for s in SOURCES:
            r = results[d][s].summary()
            out[f"{s}/{d:g}s"] = r
            print(
                f"outage {d:5.0f} s {s:<14}: inside95 {100 * r['inside95']:5.1f} % "
                f"(xy {100 * r['inside95_xy']:5.1f} %, θ {100 * r['inside95_theta']:5.1f} %), mean NEES "
                f"{r['mean_nees']:7.3g} (xy {r['mean_nees_xy']:.3g}, θ {r['mean_nees_theta']:.3g}), "
                f"median error {r['median_xy_m']:.3f} m / {r['median_theta_rad']:.3f} rad, "
                f"median σ_xy {r['median_sigma_xy_m']:.3f} m, n={r['n']}"
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    if args.raw:
        np.savez(
            args.raw,
            **{
                f"{s}/{d:g}s/{what}": np.array(getattr(results[d][s], what))
                for d in args.durations
                for s in SOURCES
                for what in ("err", "cov")
            },
        )
    if args.plot:
        plot(results, args.plot)
        print(f"figure: {args.plot}")
    if "seconds" in out:
        print(f"({out['seconds']:.0f} s)")
    return 0


def _load_raw(path: str) -> dict[float, dict[str, Trials]]:
    results: dict[float, dict[str, Trials]] = {}
    with np.load(path) as z:
        for key in z.files:
            s, d, what = key.split("/")
            t = results.setdefault(float(d.rstrip("s")), {k: Trials() for k in SOURCES})[s]
            setattr(t, what, list(z[key]))
    return results


def plot(results: dict[float, dict[str, Trials]], path: str) -> None:
    """Left: the fraction inside the 95 % ellipsoid per duration and source, the goal's band shaded.
    Middle and right: reliability diagrams of the fused (learned) and the corrected odometry (the
    fraction of end-of-outage errors inside the ellipsoid of each nominal level, 50–99 %, per
    duration; on the diagonal if calibrated, above it if conservative)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import chi2

    durations = sorted(results)
    fig, (a, *rel) = plt.subplots(1, 3, figsize=(15, 4.4))
    a.axhspan(90, 98, color="tab:green", alpha=0.15, label="goal 90–98 %")
    style = {"fused_learned": ("o-", 5, 9), "corrected": ("D-", 4, 7), "fused_wheel": ("s-", 3, 6), "ekf": ("^-", 2, 6)}
    style["ekf_own_P"] = ("v--", 1, 6)  # under the others
    for s in SOURCES:
        fmt, z, ms = style[s]
        inside = [100 * results[d][s].summary()["inside95"] for d in durations]
        a.plot(durations, inside, fmt, label=LABELS[s], zorder=z, markersize=ms)
    a.set_xscale("log")
    a.minorticks_off()
    a.set_xticks(durations, [f"{d:g}" for d in durations])
    a.set_xlabel("outage [s]")
    a.set_ylabel("end-of-outage errors inside the 95 % ellipsoid [%]")
    a.set_ylim(0, 101)
    a.legend(loc="lower left", fontsize=8)
    levels = np.linspace(0.5, 0.99, 50)
    for ax, src in zip(rel, ("fused_learned", "corrected")):
        ax.plot(100 * levels, 100 * levels, "k--", lw=1, label="calibrated")
        for d in durations:
            nees = results[d][src].summary(full=True)["nees"]
            ax.plot(100 * levels, [100 * np.mean(nees <= chi2.ppf(q, 3)) for q in levels], label=f"{d:g} s")
        ax.set_xlim(50, 100)
        ax.set_ylim(0, 101)
        ax.set_xlabel("nominal level of the ellipsoid (3 DOF) [%]")
        ax.set_ylabel("errors inside [%]")
        ax.set_title(f"reliability: {LABELS[src]}")
        ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())

"""`odomlearn eval`: reproduce the paper's Table 1 and figures offline, into a report folder.

    odomlearn eval --out DIR            full run (156,579 training samples, 19 test sequences)
    odomlearn eval --quick --out DIR    a small version in seconds (3 min of training, 3 × 40 s)
    odomlearn eval --train T.mcap --test DIR_OR_FILES...   any recorded fused MCAP streams

Writes DIR/report.md (tables, improvements, comparison with the paper, figures), DIR/*.png,
DIR/results.json, DIR/per_sequence.csv and DIR/traj/<sequence>/<method>.tum (TUM format for evo).
Simulated data is cached in DIR/data (or --data) as fused MCAP. See docs/evaluation.md.
"""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import os
import platform
import shlex
import subprocess
import sys
import time
from dataclasses import asdict

import numpy as np
import torch
from tqdm import tqdm

from odomlearn.common.odometry import metrics
from odomlearn.common.learning.model import ModelConfig
from odomlearn.common.learning.online import OnlineConfig
from odomlearn.services.metrics.node import DEFAULT_LENGTHS

from odomlearn.tools.evaluation import datasets
from odomlearn.tools.evaluation import evo_check
from odomlearn.tools.evaluation import methods
from odomlearn.tools.evaluation import plots
from odomlearn.tools.evaluation import report
from odomlearn.tools.evaluation.methods import METHODS

log = logging.getLogger("odomlearn.eval")

FULL_MAX_EPOCHS = 10  # batch learning / FFNN: with patience 3 this fits the 30-minute budget
QUICK_MAX_EPOCHS = 1
FULL_CURVE_EVERY = 5000  # samples between learning-curve snapshots
QUICK_CURVE_EVERY = 1000


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="odomlearn eval", description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", default="eval_report", help="report folder")
    p.add_argument("--data", default=None, help="cache folder for simulated recordings (default OUT/data)")
    p.add_argument("--quick", action="store_true",
                   help="small run for tests: 3 min of training, 3 × 40 s test sequences, 1 epoch")
    p.add_argument("--train", default=None, help="training stream: a fused MCAP (default: simulated teleop)")
    p.add_argument("--test", nargs="+", default=None, metavar="DIR_OR_FILE",
                   help="test sequences: fused MCAP files or folders of them (default: simulated test set)")
    p.add_argument("--seed", type=int, default=0, help="network initialisation and shuffling seed")
    p.add_argument("--train-seed", type=int, default=datasets.TRAINING_SEED, help="simulator seed of the training drive")
    p.add_argument("--test-seed", type=int, default=datasets.TEST_SEED,
                   help="simulator seed of the first test sequence (sequence i uses test_seed + i)")
    p.add_argument("--train-samples", type=int, default=None,
                   help=f"simulated training samples (default {datasets.TRAIN_SAMPLES}, quick {datasets.QUICK_TRAIN_SAMPLES})")
    p.add_argument("--segment-lengths", type=float, nargs="+", default=list(DEFAULT_LENGTHS),
                   help="Segment Error lengths [m] (the metrics service's default)")
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS), help="methods to run")
    p.add_argument("--max-epochs", type=int, default=None,
                   help=f"batch learning / FFNN epochs at most (default {FULL_MAX_EPOCHS}, quick {QUICK_MAX_EPOCHS})")
    p.add_argument("--patience", type=int, default=3, help="early-stopping patience [epochs]")
    p.add_argument("--curve-every", type=int, default=None,
                   help=f"learning-curve snapshot every N training samples (default {FULL_CURVE_EVERY}, "
                        f"quick {QUICK_CURVE_EVERY}; 0 = no curve)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (at most the cores you have)")
    p.add_argument("--regenerate", action="store_true", help="simulate again even if the cache is valid")
    p.add_argument("--no-tum", action="store_true", help="do not export TUM trajectories")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--log-level", default="INFO")
    return p


def _git_commit() -> str:
    try:
        root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                             timeout=5)
        # Only the code the numbers depend on (other people's work in progress elsewhere does not count).
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "common", "tools/evaluation",
                                "services/metrics"], cwd=root,
                               capture_output=True, text=True, timeout=5)
        return out.stdout.strip() + (" (with uncommitted changes)" if dirty.stdout.strip() else "")
    except Exception:
        return "unknown"


def _subset_metrics(subset, trajectory_fn, lengths) -> dict[str, float]:
    """Mean over the curve subset of the per-sequence metrics of one method."""
    vals = []
    for seq in subset:
        _, gt, est = report.evaluation_pairs(seq.data, trajectory_fn(seq.data))
        vals.append(report.sequence_metrics(gt, est, lengths))
    return {k: float(np.nanmean([v[k] for v in vals])) for k in report.METRIC_KEYS}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s")
    torch.set_num_threads(max(1, args.threads))
    t_wall = time.monotonic()
    progress = not args.no_progress
    out = args.out
    os.makedirs(out, exist_ok=True)
    data_dir = args.data or os.path.join(out, "data")
    with open(os.path.join(out, ".gitignore"), "w") as f:  # recordings and trajectories stay out of git
        f.write("data/\ntraj/\n")
    lengths = tuple(float(v) for v in args.segment_lengths)
    if any(v <= 0 for v in lengths):
        raise SystemExit("segment lengths must be positive")
    max_epochs = args.max_epochs or (QUICK_MAX_EPOCHS if args.quick else FULL_MAX_EPOCHS)
    curve_every = args.curve_every if args.curve_every is not None else (
        QUICK_CURVE_EVERY if args.quick else FULL_CURVE_EVERY)
    run_methods = [m for m in METHODS if m in args.methods]
    timings: dict[str, float] = {}

    # ---- data --------------------------------------------------------------------------------
    t0 = time.monotonic()
    if args.train:
        train_path = args.train
    else:
        n = args.train_samples or (datasets.QUICK_TRAIN_SAMPLES if args.quick else datasets.TRAIN_SAMPLES)
        train_path = datasets.ensure_simulated(datasets.training_spec(n, args.train_seed), data_dir,
                                               args.regenerate, progress)
    if args.test:
        test_paths = datasets.expand_test_paths(args.test)
    else:
        specs = datasets.test_specs(datasets.QUICK_TEST_SET if args.quick else datasets.FULL_TEST_SET, args.test_seed)
        test_paths = [datasets.ensure_simulated(s, os.path.join(data_dir, "test"), args.regenerate, progress)
                      for s in tqdm(specs, desc="test sequences", unit="seq", disable=not progress)]
    train = datasets.load_training(train_path, progress)
    tests = [datasets.load_test(p) for p in tqdm(test_paths, desc="read test set", unit="seq", disable=not progress)]
    names = [s.name for s in tests]
    if len(set(names)) != len(names):
        raise SystemExit(f"test sequence names are not unique: {names}")
    timings["data"] = time.monotonic() - t0
    groups = [g for g in report.groups_of([report.SeqResult(s.name, s.test_type, "", 0, 0, 0, 0, 0) for s in tests])
              if g != report.OVERALL]
    # Learning-curve subset: the first sequence of each test group (fixed before anything is trained).
    subset = [next(s for s in tests if s.test_type == g) for g in groups]
    fig_seq = next((s for s in tests if s.test_type == "B"), tests[0])
    log.info("training stream %d samples; %d test sequences (%s); curve subset %s", len(train.data), len(tests),
             ", ".join(f"{g}: {sum(s.test_type == g for s in tests)}" for g in groups), [s.name for s in subset])

    # ---- fit every method on the training stream only --------------------------------------------
    traj_fns = {}
    fitted: dict[str, dict] = {}
    curves: dict[str, list] = {}
    curve_fn_for = lambda: (lambda p: _subset_metrics(subset, lambda d: methods.predictor_trajectory(d, p), lengths))  # noqa: E731

    if "wheel" in run_methods:
        traj_fns["wheel"] = methods.wheel_trajectory
        fitted["wheel"] = {"track_eff": methods.STOCK_TRACK}
    if "prior" in run_methods:
        traj_fns["prior"] = methods.prior_trajectory
        fitted["prior"] = {"prior": ModelConfig().prior, "track_eff": ModelConfig().track_eff}
    if "ekf" in run_methods:
        t0 = time.monotonic()
        log.info("tuning the EKF on the training stream")
        ekf = methods.fit_ekf(train.data)
        timings["ekf_tuning"] = time.monotonic() - t0
        traj_fns["ekf"] = lambda d, e=ekf: methods.ekf_trajectory(d, e)
        fitted["ekf"] = {"noise": ekf.noise.to_dict(), "gyro_bias": ekf.gyro_bias, "track_eff": ekf.track_eff,
                         **{k: ekf.report[k] for k in ("default_score", "best_score", "n_windows", "scale_factors",
                                                        "segment_s", "score")}}
    online_cfg = OnlineConfig(seed=args.seed)
    for key, cfg in (("online", ModelConfig()), ("online_noprior", ModelConfig(prior="none"))):
        if key not in run_methods:
            continue
        res = methods.train_online(train.samples, cfg, online_cfg, total=len(train.samples), curve_every=curve_every,
                                   curve_fn=curve_fn_for() if curve_every else None, desc=METHODS[key],
                                   progress=progress)
        timings[f"train_{key}"] = res.seconds
        traj_fns[key] = lambda d, p=res.predictor: methods.predictor_trajectory(d, p)
        fitted[key] = {**res.info, "seconds": res.seconds, "arch": cfg.to_dict(),
                       "ms_per_step": 1e3 * res.seconds / max(1, res.steps)}
        curves[key] = res.curve
    batch_cfg = methods.BatchConfig(max_epochs=max_epochs, patience=args.patience, seed=args.seed)
    for key, cfg in (("batch", ModelConfig()), ("ffnn", ModelConfig(arch="ffnn"))):
        if key not in run_methods:
            continue
        res = methods.train_batch(train.data, cfg, batch_cfg, desc=METHODS[key], progress=progress)
        timings[f"train_{key}"] = res.seconds
        traj_fns[key] = lambda d, p=res.predictor: methods.predictor_trajectory(d, p)
        fitted[key] = {**res.info, "seconds": res.seconds, "arch": cfg.to_dict()}

    # ---- evaluate every method on every test sequence --------------------------------------------
    t0 = time.monotonic()
    results: list[report.SeqResult] = []
    trajs: dict[str, dict[str, np.ndarray]] = {}
    seg_b: dict[str, list[np.ndarray]] = {m: [] for m in traj_fns}
    tum_files: dict[str, dict[str, str]] = {}
    drift = {"methods": {m: {} for m in run_methods}, "types": {s.name: s.test_type for s in tests},
             "gyro_bias": {s.name: report.gyro_bias_of(s.data) for s in tests},
             "train_gyro_bias": report.gyro_bias_of(train.data)}
    for seq in tqdm(tests, desc="evaluate", unit="seq", disable=not progress):
        trajs[seq.name] = {}
        for m in run_methods:
            est = traj_fns[m](seq.data)
            trajs[seq.name][m] = est
            idx_m, gt, e = report.evaluation_pairs(seq.data, est)
            drift["methods"][m][seq.name] = report.heading_drift(seq.data.t[idx_m], gt, e)
            v = report.sequence_metrics(gt, e, lengths)
            results.append(report.SeqResult(seq.name, seq.test_type, m, seq.duration, **v))
            if seq.test_type == "B":
                seg_b[m] += [metrics.segment_errors(gt, e, L) for L in lengths]
        if not args.no_tum:
            tum_files[seq.name] = report.export_sequence_tum(os.path.join(out, "traj", seq.name), seq.data,
                                                             trajs[seq.name])
    timings["evaluation"] = time.monotonic() - t0
    agg = report.aggregate(results)

    # ---- figures ---------------------------------------------------------------------------------
    t0 = time.monotonic()
    figures: dict[str, str] = {}
    idx, gt_fig, _ = report.evaluation_pairs(fig_seq.data, next(iter(trajs[fig_seq.name].values())))
    ests_fig = {m: report.evaluation_pairs(fig_seq.data, trajs[fig_seq.name][m])[2] for m in run_methods}
    figures["trajectories"] = "fig5_trajectories.png"
    cut = plots.trajectories(os.path.join(out, figures["trajectories"]),
                             f"{fig_seq.name} ({fig_seq.test_type}, {fig_seq.duration:.0f} s): open-loop estimates vs VIO",
                             gt_fig, ests_fig)
    figures["errors"] = "fig6_errors_over_time.png"
    plots.errors_over_time(os.path.join(out, figures["errors"]),
                           f"Absolute errors on {fig_seq.name} (same sequence as the trajectory figure)",
                           fig_seq.data.t[idx], {m: metrics.absolute_errors(gt_fig, e) for m, e in ests_fig.items()})
    if any(s.test_type == "B" for s in tests):
        figures["histograms"] = "fig4_se_histograms_B.png"
        plots.se_histograms(os.path.join(out, figures["histograms"]),
                            f"Segment errors of test B (all sequences, all starts, lengths {', '.join(f'{L:g}' for L in lengths)} m pooled)",
                            {m: np.concatenate(v) if v else np.zeros((0, 2)) for m, v in seg_b.items()})
    references = {}
    if curves:
        for m in ("ekf", "batch", "prior", "wheel"):
            if m in traj_fns:
                rows = [r for r in results if r.method == m and r.sequence in {s.name for s in subset}]
                references[m] = {k: float(np.nanmean([getattr(r, k) for r in rows])) for k in report.METRIC_KEYS}
        figures["learning_curve"] = "learning_curve.png"
        plots.learning_curves(os.path.join(out, figures["learning_curve"]),
                              f"Online learning: mean error on the curve subset ({', '.join(s.name for s in subset)}) "
                              f"vs training samples seen (snapshot every {curve_every} samples)", curves, references)
    timings["figures"] = time.monotonic() - t0

    # ---- evo cross-check on the exported files ----------------------------------------------------
    t0 = time.monotonic()
    evo = {"available": evo_check.available() and not args.no_tum}
    if evo["available"]:
        by_key = {(r.sequence, r.method): r for r in results}
        d_xy, d_th = [], []
        for seq in tqdm(tests, desc="evo APE check", unit="seq", disable=not progress):
            f = tum_files[seq.name]
            for m in run_methods:
                a_xy, a_th = evo_check.ape_files(f["vio"], f[m])
                d_xy.append(abs(a_xy - by_key[(seq.name, m)].mate_xy))
                d_th.append(abs(a_th - by_key[(seq.name, m)].mate_th))
        evo["ape_max_abs_diff_xy"], evo["ape_max_abs_diff_th"] = float(max(d_xy)), float(max(d_th))
        rpe = {}
        f = tum_files[fig_seq.name]
        for m in run_methods:
            r = by_key[(fig_seq.name, m)]
            e_xy, e_th = evo_check.rpe_files(f["vio"], f[m], lengths)
            rpe[m] = {"evo_se_xy": e_xy, "evo_se_th": e_th, "se_xy": r.se_xy, "se_th": r.se_th}
        evo["rpe_sequence"], evo["rpe"] = fig_seq.name, rpe
    timings["evo_check"] = time.monotonic() - t0
    timings["total"] = time.monotonic() - t_wall

    # ---- write ----------------------------------------------------------------------------------
    from odomlearn.common.sim.simulator import SIMULATOR_VERSION

    command = "odomlearn eval " + shlex.join(argv)
    ctx = {
        "command": command, "argv": argv, "quick": args.quick, "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "git": _git_commit(), "simulator_version": SIMULATOR_VERSION, "segment_lengths": list(lengths),
        "seed": args.seed, "train_seed": None if args.train else args.train_seed,
        "test_seed": None if args.test else args.test_seed, "train_path": train_path, "train_meta": train.meta,
        "train_samples": len(train.data), "train_valid": int(train.data.valid.sum()),
        "tests": [{"name": s.name, "type": s.test_type, "path": s.path, "samples": len(s), "duration": s.duration,
                   "seed": s.meta.get("seed"), "profile": s.meta.get("profile"),
                   "path_length": float(metrics.path_length(s.data.label[s.data.valid])[-1]),
                   "label_valid": float(s.data.valid.mean())} for s in tests],
        "methods": run_methods, "fitted": fitted, "timings": timings, "curve_every": curve_every,
        "curve_subset": [s.name for s in subset], "figure_sequence": fig_seq.name, "figures": figures,
        "cut": cut, "evo": evo, "drift": drift, "max_epochs": max_epochs, "patience": args.patience,
        "online_cfg": asdict(online_cfg), "batch_cfg": asdict(batch_cfg), "threads": args.threads,
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, {args.threads} thread(s)",
        "curves": curves, "curve_references": references,
        "aggregate": {g: {m: {k: v for k, v in a.items()} for m, a in by.items()} for g, by in agg.items()},
        "per_sequence": [r.to_dict() for r in results],
    }
    report.per_sequence_csv(results, os.path.join(out, "per_sequence.csv"))
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump(ctx, f, indent=1, default=float)
    with open(os.path.join(out, "report.md"), "w") as f:
        f.write(report.render_markdown(ctx, agg))
    log.info("report written to %s in %.0f s", os.path.join(out, "report.md"), timings["total"])
    print("\n" + report.table1(agg) + "\n")
    print(report.improvement_sentence(agg))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

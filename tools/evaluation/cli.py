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
import dataclasses
import datetime
import json
import logging
import os
import platform
import shlex
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from odomlearn.common.learning.model import ModelConfig
from odomlearn.common.learning.online import OnlineConfig
from odomlearn.common.odometry import metrics
from odomlearn.common.odometry.fused import FusedConfig
from odomlearn.common.odometry.gyro_bias import GyroBiasConfig
from odomlearn.common.odometry.metrics import DEFAULT_LENGTHS
from odomlearn.common.odometry.robot import RobotDescription
from odomlearn.common.runtime import cli
from odomlearn.tools.evaluation import datasets, evo_check, methods, outage, plots, report
from odomlearn.tools.evaluation.methods import DEFAULT_METHODS, METHODS

log = logging.getLogger("odomlearn.eval")

#: Methods drawn in the trajectory, error-over-time and histogram figures (the others only in the tables).
FIGURE_METHODS = ("ekf_stock", "ekf", "online", "batch", "ffnn", "wheel", "prior", "online_raw")
#: Online variants with a learning curve (each costs ≈ 25 s in the full run).
CURVE_METHODS = ("online", "online_noprior")
FULL_MAX_EPOCHS = 10  # batch learning / FFNN: with patience 3 this fits the 30-minute budget
QUICK_MAX_EPOCHS = 1
FULL_CURVE_EVERY = 5000  # samples between learning-curve snapshots
QUICK_CURVE_EVERY = 1000


def build_parser() -> argparse.ArgumentParser:
    p = cli.tool_parser("odomlearn eval", __doc__.splitlines()[0])
    p.add_argument("--out", default="eval_report", help="report folder")
    p.add_argument("--data", default=None, help="cache folder for simulated recordings (default OUT/data)")
    p.add_argument(
        "--quick", action="store_true", help="small run for tests: 3 min of training, 3 × 40 s test sequences, 1 epoch"
    )
    p.add_argument("--train", default=None, help="training stream: a fused MCAP (default: simulated teleop)")
    p.add_argument(
        "--test",
        nargs="+",
        default=None,
        metavar="DIR_OR_FILE",
        help="test sequences: fused MCAP files or folders of them (default: simulated test set)",
    )
    p.add_argument("--seed", type=int, default=0, help="network initialisation and shuffling seed")
    p.add_argument(
        "--train-seed", type=int, default=datasets.TRAINING_SEED, help="simulator seed of the training drive"
    )
    p.add_argument(
        "--test-seed",
        type=int,
        default=datasets.TEST_SEED,
        help="simulator seed of the first test sequence (sequence i uses test_seed + i)",
    )
    p.add_argument(
        "--train-samples",
        type=int,
        default=None,
        help=f"simulated training samples (default {datasets.TRAIN_SAMPLES}, quick {datasets.QUICK_TRAIN_SAMPLES})",
    )
    p.add_argument(
        "--segment-lengths",
        type=float,
        nargs="+",
        default=list(DEFAULT_LENGTHS),
        help="Segment Error lengths [m] (the metrics service's default)",
    )
    p.add_argument(
        "--methods",
        nargs="+",
        default=list(DEFAULT_METHODS),
        choices=list(METHODS),
        help=f"methods to run (default: all but {', '.join(m for m in METHODS if m not in DEFAULT_METHODS)})",
    )
    p.add_argument(
        "--max-epochs",
        type=int,
        default=None,
        help=f"batch learning / FFNN epochs at most (default {FULL_MAX_EPOCHS}, quick {QUICK_MAX_EPOCHS})",
    )
    p.add_argument("--patience", type=int, default=3, help="early-stopping patience [epochs]")
    p.add_argument(
        "--curve-every",
        type=int,
        default=None,
        help=f"learning-curve snapshot every N training samples (default {FULL_CURVE_EVERY}, "
        f"quick {QUICK_CURVE_EVERY}; 0 = no curve)",
    )
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (at most the cores you have)")
    p.add_argument("--regenerate", action="store_true", help="simulate again even if the cache is valid")
    p.add_argument("--no-tum", action="store_true", help="do not export TUM trajectories")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--no-outage", action="store_true", help="skip the VIO-outage (deployment) protocol")
    p.add_argument(
        "--outage-sessions",
        type=int,
        default=None,
        help=f"sessions of the outage protocol (default {outage.OutageConfig.sessions}, quick {outage.QUICK.sessions})",
    )
    p.add_argument(
        "--outage-starts",
        type=int,
        default=None,
        metavar="N",
        help=f"outage starts per session or test recording (default {outage.OutageConfig.per_session}, "
        f"recordings {outage.RECORDINGS.per_session}, quick {outage.QUICK.per_session})",
    )
    p.add_argument(
        "--outage-warmup",
        type=float,
        default=None,
        metavar="S",
        help=f"no outage starts in a session's first S seconds (default {outage.OutageConfig.warmup_s:g}, "
        f"recordings {outage.RECORDINGS.warmup_s:g}, quick {outage.QUICK.warmup_s:g})",
    )
    cli.add_robot_description(p)
    return p


def _git_commit() -> str:
    try:
        root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True, timeout=5
        )
        # Only the code the numbers depend on (other people's work in progress elsewhere does not count).
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "common", "tools/evaluation", "services/metrics"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=5,
        )
        return out.stdout.strip() + (" (with uncommitted changes)" if dirty.stdout.strip() else "")
    except Exception:
        return "unknown"


@dataclass
class Run:
    """One evaluation run: its settings and what each stage hands to the next."""

    args: argparse.Namespace
    argv: list[str]
    robot: RobotDescription
    out: str
    lengths: tuple[float, ...]
    run_methods: list[str]
    max_epochs: int
    curve_every: int
    progress: bool
    timings: dict[str, float] = field(default_factory=dict)
    # data
    train_path: str = ""
    train: datasets.TrainingStream | None = None
    tests: list[datasets.TestSequence] = field(default_factory=list)
    holes: list[datasets.Hole] = field(default_factory=list)  # where test recordings were split
    pieces_dropped: int = 0  # pieces between holes too short or without a label
    subset: list[datasets.TestSequence] = field(default_factory=list)  # learning-curve sequences
    fig_seq: datasets.TestSequence | None = None
    # what the methods see: samples plus the shared gyro-bias estimate (training: standstill + VIO;
    # test sequences: standstill only)
    train_inputs: methods.SeqInputs | None = None
    seq_inputs: dict[str, methods.SeqInputs] = field(default_factory=dict)
    # fitted methods
    traj_fns: dict[str, Callable] = field(default_factory=dict)
    models: dict[str, object] = field(default_factory=dict)  # EkfModel / TrainResult per method
    fitted: dict[str, Any] = field(default_factory=dict)  # per method its settings; "_…" keys: report extras
    curves: dict[str, list] = field(default_factory=dict)
    # results
    results: list[report.SeqResult] = field(default_factory=list)
    trajs: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    seg_b: dict[str, list[np.ndarray]] = field(default_factory=dict)
    tum_files: dict[str, dict[str, str]] = field(default_factory=dict)
    drift: dict = field(default_factory=dict)
    outage: outage.OutageResult | None = None
    load: tuple[float, float] | None = None  # 1-minute load average at the start and the end


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = cli.parse_args(build_parser(), argv)
    for path in [*([args.train] if args.train else []), *(args.test or [])]:
        if not os.path.exists(path):
            cli.fail(f"{path}: no such file or folder ({FUSED_FILES})")
    torch.set_num_threads(max(1, args.threads))
    t_wall = time.monotonic()
    load_start = os.getloadavg()[0]
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, ".gitignore"), "w") as f:  # recordings and trajectories stay out of git
        f.write("data/\ntraj/\n")
    lengths = tuple(float(v) for v in args.segment_lengths)
    if any(v <= 0 for v in lengths):
        cli.fail("--segment-lengths must be positive")
    run = Run(
        args=args,
        argv=argv,
        robot=cli.robot_from(args),
        out=args.out,
        lengths=lengths,
        run_methods=[m for m in METHODS if m in args.methods],
        max_epochs=args.max_epochs or (QUICK_MAX_EPOCHS if args.quick else FULL_MAX_EPOCHS),
        curve_every=args.curve_every
        if args.curve_every is not None
        else (QUICK_CURVE_EVERY if args.quick else FULL_CURVE_EVERY),
        progress=not args.no_progress,
    )
    for stage in (load_data, fit_methods, evaluate, outage_protocol, make_figures, evo_crosscheck):
        t0 = time.monotonic()
        if stage is load_data and (args.train or args.test):
            load_given(run)
        else:
            try:
                stage(run)
            except methods.NothingLearned as exc:
                cli.fail(f"{run.train_path}: {exc}")
        run.timings[stage.__name__] = time.monotonic() - t0
    run.timings["total"] = time.monotonic() - t_wall
    run.load = (load_start, os.getloadavg()[0])
    agg = write_outputs(run)
    print("\n" + report.table1(agg) + "\n")
    print(report.improvement_sentence(agg))
    if run.outage is not None:
        print("\nVIO outages, end-of-outage errors (median / p90):\n" + report.outage_table(run.outage.table()))
    proto = None if run.outage is None else run.outage.to_dict()
    print("\n" + report.goals_table(report.all_goals(agg, _outage_table(run), proto)))
    return 0


def _outage_table(run: Run) -> dict:
    return {} if run.outage is None else run.outage.table()


FUSED_FILES = (
    "--train and --test take fused MCAP files: odomlearn import BAG -o FILE, or a recording of odomlearn record"
)


def load_given(run: Run) -> None:
    """load_data() on the user's --train/--test files: one that cannot be read is a user error (one line,
    exit 2), whatever the MCAP reader raised."""
    try:
        load_data(run)
    except Exception as exc:
        what = " ".join(str(exc).split())[:200]
        cli.fail(f"cannot read the given data ({type(exc).__name__}: {what}; {FUSED_FILES})")


def load_data(run: Run) -> None:
    """The training stream and the test sequences (simulated into the cache unless given)."""
    args, progress = run.args, run.progress
    data_dir = args.data or os.path.join(run.out, "data")
    if args.train:
        run.train_path = args.train
    else:
        n = args.train_samples or (datasets.QUICK_TRAIN_SAMPLES if args.quick else datasets.TRAIN_SAMPLES)
        run.train_path = datasets.ensure_simulated(
            datasets.training_spec(n, args.train_seed), data_dir, args.regenerate, progress
        )
    if args.test:
        test_paths = datasets.expand_test_paths(args.test)
    else:
        specs = datasets.test_specs(datasets.QUICK_TEST_SET if args.quick else datasets.FULL_TEST_SET, args.test_seed)
        test_paths = [
            datasets.ensure_simulated(s, os.path.join(data_dir, "test"), args.regenerate, progress)
            for s in tqdm(specs, desc="test sequences", unit="seq", disable=not progress)
        ]
    run.train = datasets.load_training(run.train_path, progress)
    # No method integrates across a hole longer than the live system bridges: split there.
    for p in tqdm(test_paths, desc="read test set", unit="seq", disable=not progress):
        seq = datasets.load_test(p)
        seq.continues = datasets.continues(run.train, seq)
        pieces, holes, dropped = datasets.split_at_holes(seq, FusedConfig().bridge_gap)
        run.tests += pieces
        run.holes += holes
        run.pieces_dropped += dropped
    if not run.tests:
        raise ValueError("no test sequence left: every piece between data holes is too short or unlabelled")
    names = [s.name for s in run.tests]
    if len(set(names)) != len(names):
        raise SystemExit(f"test sequence names are not unique: {names}")
    groups = [
        g
        for g in report.groups_of([report.SeqResult(s.name, s.test_type, "", 0, 0, 0, 0, 0) for s in run.tests])
        if g != report.OVERALL
    ]
    # Learning-curve subset: the first sequence of each test group (fixed before anything is trained).
    run.subset = [next(s for s in run.tests if s.test_type == g) for g in groups]
    run.fig_seq = next((s for s in run.tests if s.test_type == "B"), run.tests[0])
    run.train_inputs = methods.training_inputs(run.train.data, limits=methods.robot_limits(run.robot))
    # A later window of the training recording is the same power-up: its bias estimate carries on.
    final = run.train_inputs.estimator
    assert final is not None
    run.seq_inputs = {
        s.name: methods.sequence_inputs(s.data, estimator=final.copy() if s.continues else None) for s in run.tests
    }
    if any(s.continues for s in run.tests):
        log.info(
            "test recordings %s continue the training recording (same bag and grid): their gyro-bias estimate "
            "starts from the training stream's final one, %.2f mrad/s",
            [s.name for s in run.tests if s.continues],
            1e3 * final.bias,
        )
    log.info(
        "training stream %d samples; %d test sequences (%s); curve subset %s",
        len(run.train.data),
        len(run.tests),
        ", ".join(f"{g}: {sum(s.test_type == g for s in run.tests)}" for g in groups),
        [s.name for s in run.subset],
    )


def _subset_metrics(run: Run, trajectory_fn) -> dict[str, float]:
    """Mean over the curve subset of the per-sequence metrics of one method."""
    vals = []
    for seq in run.subset:
        _, gt, est = report.evaluation_pairs(seq.data, trajectory_fn(run.seq_inputs[seq.name]))
        vals.append(report.sequence_metrics(gt, est, run.lengths))
    return {k: float(np.nanmean([v[k] for v in vals])) for k in report.METRIC_KEYS}


def _fit_wheel(run: Run, key: str, settings: dict) -> None:
    robot = run.robot
    run.traj_fns[key] = lambda inp: methods.wheel_trajectory(inp, robot)
    run.fitted[key] = {"track_eff": robot.track_eff, "robot": robot.name}


def _fit_prior(run: Run, key: str, settings: dict) -> None:
    cfg = ModelConfig.for_robot(run.robot, **settings)
    run.traj_fns[key] = lambda inp: methods.prior_trajectory(inp, cfg)
    run.fitted[key] = {"prior": cfg.prior, "track_eff": cfg.track_eff, "inputs": cfg.inputs}


def _fit_ekf(run: Run, key: str, settings: dict) -> None:
    assert run.train_inputs is not None
    t0 = time.monotonic()
    log.info("tuning %s on the training stream", METHODS[key])
    ekf = methods.fit_ekf(run.train_inputs, run.robot, **settings)
    run.timings[f"tune_{key}"] = time.monotonic() - t0
    run.traj_fns[key] = lambda inp, e=ekf: methods.ekf_trajectory(inp, e)
    run.models[key] = ekf
    keep = ("default_score", "best_score", "n_windows", "scale_factors", "segment_s", "score", "not_fused")
    run.fitted[key] = {
        "noise": ekf.noise.to_dict(),
        "gyro_bias": ekf.gyro_bias,
        "track_eff": ekf.track_eff,
        "inputs": ekf.inputs,
        "fusion": ekf.fusion,
        "seconds": run.timings[f"tune_{key}"],
        **{k: ekf.report[k] for k in keep},
    }


def _fit_online(run: Run, key: str, settings: dict) -> None:
    assert run.train is not None
    settings = dict(settings)
    average = settings.pop("average_steps", None)
    cfg = ModelConfig.for_robot(run.robot, **settings)
    online_cfg = OnlineConfig(seed=run.args.seed)
    if average is not None:
        online_cfg = replace(online_cfg, average_steps=int(average))

    def curve_fn(p):
        return _subset_metrics(run, lambda inp: methods.predictor_trajectory(inp, p))

    res = methods.train_online(
        run.train.samples,
        cfg,
        online_cfg,
        total=len(run.train.samples),
        curve_every=run.curve_every,
        curve_fn=curve_fn if run.curve_every and key in CURVE_METHODS else None,
        desc=METHODS[key],
        progress=run.progress,
        limits=methods.robot_limits(run.robot),
    )
    run.timings[f"train_{key}"] = res.seconds
    run.traj_fns[key] = lambda inp, p=res.predictor: methods.predictor_trajectory(inp, p)
    run.models[key] = res
    run.fitted[key] = {
        **res.info,
        "seconds": res.seconds,
        "arch": cfg.to_dict(),
        "ms_per_step": 1e3 * res.seconds / max(1, res.steps),
    }
    run.curves[key] = res.curve
    if average is None:  # the online rows share every setting but the averaging, which each row has in its config
        run.fitted["_configs"]["online_cfg"] = asdict(online_cfg)
    run.fitted[key]["average_steps"] = online_cfg.average_steps


def _fit_batch(run: Run, key: str, settings: dict) -> None:
    assert run.train_inputs is not None
    cfg = ModelConfig.for_robot(run.robot, **settings)
    batch_cfg = methods.BatchConfig(max_epochs=run.max_epochs, patience=run.args.patience, seed=run.args.seed)
    res = methods.train_batch(run.train_inputs, cfg, batch_cfg, desc=METHODS[key], progress=run.progress)
    run.timings[f"train_{key}"] = res.seconds
    run.traj_fns[key] = lambda inp, p=res.predictor: methods.predictor_trajectory(inp, p)
    run.models[key] = res
    run.fitted[key] = {**res.info, "seconds": res.seconds, "arch": cfg.to_dict()}
    run.fitted["_configs"]["batch_cfg"] = asdict(batch_cfg)


FITTERS: dict[str, Callable[[Run, str, dict], None]] = {
    "wheel": _fit_wheel,
    "prior": _fit_prior,
    "ekf": _fit_ekf,
    "online": _fit_online,
    "batch": _fit_batch,
}


def fit_methods(run: Run) -> None:
    """Every method, fitted on the training stream only (methods.VARIANTS says how each row is built)."""
    assert run.train_inputs is not None and run.train_inputs.masks is not None
    run.fitted["_configs"] = {"bias_cfg": GyroBiasConfig().to_dict()}
    run.fitted["_bias_train"] = run.train_inputs.bias.final
    masks, d = run.train_inputs.masks, run.train_inputs.data
    run.fitted["_labels_train"] = {
        "valid": int(d.valid.sum()),
        "taken": int(masks.taken.sum()),
        "steps": int(np.sum(d.valid[1:] & d.valid[:-1] & (np.diff(d.seq) == 1))),  # label steps n−1 → n
        "taught": int(np.sum(masks.taught[1:] & d.valid[1:] & d.valid[:-1] & (np.diff(d.seq) == 1))),
        "verdicts": masks.counts,
    }
    for key in run.run_methods:
        family, settings = methods.VARIANTS[key]
        FITTERS[family](run, key, dict(settings))


def evaluate(run: Run) -> None:
    """Every method on every test sequence: metrics, heading drift, B's segment errors, TUM files."""
    assert run.train is not None and run.train_inputs is not None
    run.seg_b = {m: [] for m in run.traj_fns}
    run.drift = {
        "methods": {m: {} for m in run.run_methods},
        "types": {s.name: s.test_type for s in run.tests},
        "gyro_bias": {s.name: report.gyro_bias_of(s.data) for s in run.tests},
        "bias_removed": {s.name: float(np.mean(run.seq_inputs[s.name].bias.bias)) for s in run.tests},
        "still_fraction": {s.name: float(np.mean(run.seq_inputs[s.name].bias.still)) for s in run.tests},
        "train_gyro_bias": report.gyro_bias_of(run.train.data),
        "train_bias_removed": float(np.mean(run.train_inputs.bias.bias)),
    }
    for seq in tqdm(run.tests, desc="evaluate", unit="seq", disable=not run.progress):
        inp = run.seq_inputs[seq.name]
        run.trajs[seq.name] = {}
        for m in run.run_methods:
            est = run.traj_fns[m](inp)
            run.trajs[seq.name][m] = est
            idx_m, gt, e = report.evaluation_pairs(seq.data, est)
            run.drift["methods"][m][seq.name] = report.heading_drift(seq.data.t[idx_m], gt, e)
            v = report.sequence_metrics(gt, e, run.lengths)
            run.results.append(report.SeqResult(seq.name, seq.test_type, m, seq.duration, **v))
            if seq.test_type == "B":
                run.seg_b[m] += [metrics.segment_errors(gt, e, L) for L in run.lengths]
        if not run.args.no_tum:
            run.tum_files[seq.name] = report.export_sequence_tum(
                os.path.join(run.out, "traj", seq.name), seq.data, run.trajs[seq.name]
            )


def outage_protocol(run: Run) -> None:
    """The deployment protocol (tools/evaluation/outage.py): VIO outages in long simulated sessions,
    or, with --test recordings, in those recordings (their labels dropped in each window)."""
    args = run.args
    if args.no_outage:
        return
    if args.train and not args.test:
        log.info("outage protocol skipped: a recorded training stream with the simulated test set (give --test too)")
        return
    if args.test:
        cfg = outage.RECORDINGS
    else:
        cfg = outage.QUICK if args.quick else outage.OutageConfig()
        if args.outage_sessions:
            cfg = dataclasses.replace(cfg, sessions=args.outage_sessions)
    if args.outage_starts:
        cfg = dataclasses.replace(cfg, per_session=args.outage_starts)
    if args.outage_warmup is not None:
        cfg = dataclasses.replace(cfg, warmup_s=args.outage_warmup)
    models: dict[str, object] = {m: run.models[m] for m in ("ekf", "ekf_stock", "online", "batch") if m in run.models}
    if args.test:
        assert run.train_inputs is not None
        sessions = outage.recorded_sessions(run.tests, run.train_inputs.estimator)
    else:
        data_dir = args.data or os.path.join(run.out, "data")
        sessions = outage.simulated_sessions(cfg, data_dir, regenerate=args.regenerate, progress=run.progress)
    run.outage = outage.run_outages(
        cfg, sessions, run.robot, models, ModelConfig.for_robot(run.robot), progress=run.progress
    )


def make_figures(run: Run) -> None:
    """The paper's Fig. 4/5/6 and the learning curve."""
    fig_seq, out, lengths = run.fig_seq, run.out, run.lengths
    assert fig_seq is not None
    figures: dict[str, str] = {}
    trajs = run.trajs[fig_seq.name]
    idx, gt_fig, _ = report.evaluation_pairs(fig_seq.data, next(iter(trajs.values())))
    shown = [m for m in run.run_methods if m in FIGURE_METHODS]
    ests_fig = {m: report.evaluation_pairs(fig_seq.data, trajs[m])[2] for m in shown}
    figures["trajectories"] = "fig5_trajectories.png"
    run.fitted["_cut"] = plots.trajectories(
        os.path.join(out, figures["trajectories"]),
        f"{fig_seq.name} ({fig_seq.test_type}, {fig_seq.duration:.0f} s): open-loop estimates vs VIO",
        gt_fig,
        ests_fig,
    )
    figures["errors"] = "fig6_errors_over_time.png"
    plots.errors_over_time(
        os.path.join(out, figures["errors"]),
        f"Absolute errors on {fig_seq.name} (same sequence as the trajectory figure)",
        fig_seq.data.t[idx],
        {m: metrics.absolute_errors(gt_fig, e) for m, e in ests_fig.items()},
    )
    if any(s.test_type == "B" for s in run.tests):
        figures["histograms"] = "fig4_se_histograms_B.png"
        plots.se_histograms(
            os.path.join(out, figures["histograms"]),
            f"Segment errors of test B (all sequences, all starts, lengths {', '.join(f'{L:g}' for L in lengths)} m "
            "pooled)",
            {m: np.concatenate(v) if v else np.zeros((0, 2)) for m, v in run.seg_b.items() if m in shown},
        )
    references: dict[str, dict[str, float]] = {}
    if run.curves:
        names = {s.name for s in run.subset}
        for m in ("ekf_stock", "ekf", "batch", "prior", "wheel"):
            if m in run.traj_fns:
                rows = [r for r in run.results if r.method == m and r.sequence in names]
                references[m] = {k: float(np.nanmean([getattr(r, k) for r in rows])) for k in report.METRIC_KEYS}
        figures["learning_curve"] = "learning_curve.png"
        plots.learning_curves(
            os.path.join(out, figures["learning_curve"]),
            f"Online learning: mean error on the curve subset ({', '.join(s.name for s in run.subset)}) "
            f"vs training samples seen (snapshot every {run.curve_every} samples)",
            run.curves,
            references,
        )
    if run.outage is not None and run.outage.trials:
        durs = [int(d) for d in run.outage.counts()]
        figures["outage"] = "outage_errors.png"
        plots.outage_errors(
            os.path.join(out, figures["outage"]),
            f"VIO outages: error against time since the outage began ({len(run.outage.sessions)} session(s), "
            f"{len(run.outage.trials)} outages of up to {max(durs)} s)",
            {m: c[:, : max(durs)] for m, c in run.outage.curves.items()},
            durs,
        )
    run.fitted["_figures"], run.fitted["_curve_references"] = figures, references


def evo_crosscheck(run: Run) -> None:
    """evo's APE on the exported files against our m-ATE (every sequence), RPE on the figure sequence."""
    evo: dict[str, Any] = {"available": evo_check.available() and not run.args.no_tum}
    checked = [m for m in run.run_methods if m in FIGURE_METHODS]  # the no-bias rows share the same code
    if evo["available"]:
        by_key = {(r.sequence, r.method): r for r in run.results}
        d_xy, d_th = [], []
        # The curve subset (one sequence per group): every row goes through the same metric and TUM code,
        # so this checks that code; all 19 sequences took ≈ 75 s of the 20-minute budget.
        ape_seqs = run.subset or run.tests
        evo["ape_sequences"], evo["ape_methods"] = [s.name for s in ape_seqs], checked
        for seq in tqdm(ape_seqs, desc="evo APE check", unit="seq", disable=not run.progress):
            f = run.tum_files[seq.name]
            for m in checked:
                a_xy, a_th = evo_check.ape_files(f["vio"], f[m])
                d_xy.append(abs(a_xy - by_key[(seq.name, m)].mate_xy))
                d_th.append(abs(a_th - by_key[(seq.name, m)].mate_th))
        evo["ape_max_abs_diff_xy"], evo["ape_max_abs_diff_th"] = float(max(d_xy)), float(max(d_th))
        rpe = {}
        assert run.fig_seq is not None
        f = run.tum_files[run.fig_seq.name]
        for m in checked:
            r = by_key[(run.fig_seq.name, m)]
            e_xy, e_th = evo_check.rpe_files(f["vio"], f[m], run.lengths)
            rpe[m] = {"evo_se_xy": e_xy, "evo_se_th": e_th, "se_xy": r.se_xy, "se_th": r.se_th}
        evo["rpe_sequence"], evo["rpe"] = run.fig_seq.name, rpe
    run.fitted["_evo"] = evo


def write_outputs(run: Run) -> dict:
    """report.md, results.json, per_sequence.csv; returns the aggregate table."""
    from odomlearn.common.sim.simulator import SIMULATOR_VERSION

    args, out, train, tests = run.args, run.out, run.train, run.tests
    assert train is not None and run.fig_seq is not None
    agg = report.aggregate(run.results)
    extras = {k: run.fitted.pop(k) for k in [k for k in run.fitted if k.startswith("_")]}
    ctx = {
        "command": "odomlearn eval " + shlex.join(run.argv),
        "argv": run.argv,
        "quick": args.quick,
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "git": _git_commit(),
        "simulator_version": SIMULATOR_VERSION,
        "segment_lengths": list(run.lengths),
        "seed": args.seed,
        "train_seed": None if args.train else args.train_seed,
        "test_seed": None if args.test else args.test_seed,
        "train_path": run.train_path,
        "train_meta": train.meta,
        "train_samples": len(train.data),
        "train_valid": int(train.data.valid.sum()),
        "robot": run.robot.name,
        "holes": [asdict(h) for h in run.holes],
        "pieces_dropped": run.pieces_dropped,
        "bridge_gap": FusedConfig().bridge_gap,
        "labels_train": extras.get("_labels_train", {}),
        "tests": [
            {
                "name": s.name,
                "parent": s.parent,
                "continues": s.continues,
                "meta": {k: s.meta[k] for k in ("source", "window_s") if k in s.meta},
                "type": s.test_type,
                "path": s.path,
                "samples": len(s),
                "duration": s.duration,
                "seed": s.meta.get("seed"),
                "profile": s.meta.get("profile"),
                "path_length": float(metrics.path_length(s.data.label[s.data.valid])[-1]),
                "label_valid": float(s.data.valid.mean()),
            }
            for s in tests
        ],
        "methods": run.run_methods,
        "fitted": run.fitted,
        "timings": run.timings,
        "curve_every": run.curve_every,
        "curve_subset": [s.name for s in run.subset],
        "figure_sequence": run.fig_seq.name,
        "figures": extras.get("_figures", {}),
        "cut": extras.get("_cut", []),
        "evo": extras.get("_evo", {}),
        "drift": run.drift,
        "max_epochs": run.max_epochs,
        "patience": args.patience,
        **extras.get("_configs", {}),
        "threads": args.threads,
        "load": run.load,
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, {args.threads} thread(s)",
        "curves": run.curves,
        "outage": _outage_table(run),
        "outage_protocol": None if run.outage is None else run.outage.to_dict(),
        "curve_references": extras.get("_curve_references", {}),
        "aggregate": {g: {m: dict(a) for m, a in by.items()} for g, by in agg.items()},
        "per_sequence": [r.to_dict() for r in run.results],
    }
    report.per_sequence_csv(run.results, os.path.join(out, "per_sequence.csv"))
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump(ctx, f, indent=1, default=float)
    with open(os.path.join(out, "report.md"), "w") as f:
        f.write(report.render_markdown(ctx, agg))
    log.info("report written to %s in %.0f s", os.path.join(out, "report.md"), run.timings["total"])
    return agg


if __name__ == "__main__":
    raise SystemExit(main())

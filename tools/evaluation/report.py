"""Metrics per sequence, their aggregation, the report's tables and the TUM export.

Metrics come from common/metrics.py only (m-ATE without alignment, Segment Error averaged over the
segment lengths). A method's numbers for a group of sequences are the mean ± standard deviation of
its per-sequence values (population std, ddof = 0, so a group of one sequence reads ± 0.000).
"Overall" pools all sequences (it is not the mean of the group means).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from odomlearn.common.io import tum
from odomlearn.common.io.fused import FusedArrays
from odomlearn.common.odometry import metrics
from odomlearn.common.odometry.se2 import wrap
from odomlearn.tools.evaluation.methods import METHODS, PAPER_METHODS, start_index

METRIC_KEYS = ("mate_xy", "mate_th", "se_xy", "se_th")
METRIC_HEADERS = ("m-ATE_(x,y) [m]", "m-ATE_θ [rad]", "SE_(x,y) [m]", "SE_θ [rad]")
OVERALL = "Overall"

#: The paper's Table 1 (mean, std), also in shared/notes/metrics-and-baselines.md (Overall rows).
PAPER_TABLE1: dict[str, dict[str, tuple[tuple[float, float], ...]]] = {
    "A": {
        "ekf": ((0.692, 0.213), (0.821, 0.334), (0.099, 0.043), (0.069, 0.032)),
        "online": ((0.292, 0.098), (0.118, 0.079), (0.071, 0.038), (0.020, 0.013)),
        "batch": ((0.208, 0.061), (0.084, 0.072), (0.062, 0.039), (0.013, 0.010)),
        "ffnn": ((0.354, 0.124), (0.326, 0.125), (0.063, 0.036), (0.027, 0.012)),
    },
    "B": {
        "ekf": ((1.118, 0.586), (0.380, 0.126), (0.096, 0.041), (0.052, 0.030)),
        "online": ((0.330, 0.081), (0.117, 0.097), (0.079, 0.042), (0.017, 0.015)),
        "batch": ((0.197, 0.059), (0.067, 0.030), (0.051, 0.034), (0.011, 0.009)),
        "ffnn": ((0.513, 0.223), (0.38, 0.181), (0.057, 0.034), (0.022, 0.011)),
    },
    "C": {
        "ekf": ((0.572, 0.207), (0.343, 0.174), (0.088, 0.045), (0.049, 0.034)),
        "online": ((0.270, 0.104), (0.112, 0.053), (0.081, 0.043), (0.033, 0.030)),
        "batch": ((0.178, 0.095), (0.086, 0.062), (0.047, 0.031), (0.019, 0.016)),
        "ffnn": ((0.326, 0.102), (0.183, 0.058), (0.050, 0.031), (0.019, 0.013)),
    },
    OVERALL: {
        "ekf": ((0.738, 0.385), (0.553, 0.338), (0.094, 0.043), (0.058, 0.033)),
        "online": ((0.292, 0.100), (0.115, 0.075), (0.076, 0.041), (0.023, 0.021)),
        "batch": ((0.195, 0.076), (0.081, 0.062), (0.054, 0.036), (0.014, 0.012)),
        "ffnn": ((0.377, 0.160), (0.285, 0.145), (0.057, 0.034), (0.023, 0.012)),
    },
}
PAPER_DURATIONS = {"A": 998, "B": 668, "C": 802, OVERALL: 2458}
#: Improvements over the EKF the paper states in its text (m-ATE xy, θ; SE xy, θ), in %.
PAPER_IMPROVEMENTS = {
    "online": (60.4, 79.2, 19.1, 60.3),
    "batch": (73.5, 85.3, 42.6, 75.8),
    "ffnn": (49.0, 48.4, 39.3, 60.3),
}


@dataclass
class SeqResult:
    sequence: str
    test_type: str
    method: str
    duration: float
    mate_xy: float
    mate_th: float
    se_xy: float
    se_th: float

    def to_dict(self) -> dict:
        return asdict(self)


def evaluation_pairs(data: FusedArrays, est: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(index, gt, est) at the samples where the VIO label is valid, from the start index s0 on.

    est is a method's trajectory from s0 (row k = sample s0 + k), see methods.integrate_from_start.
    """
    s0 = start_index(data.valid)
    if len(est) != len(data) - s0:
        raise ValueError(f"trajectory has {len(est)} poses, expected {len(data) - s0}")
    idx = np.flatnonzero(data.valid[s0:]) + s0
    return idx, data.label[idx], est[idx - s0]


def sequence_metrics(gt: np.ndarray, est: np.ndarray, lengths: Sequence[float]) -> dict[str, float]:
    mate_xy, mate_th = metrics.mate(gt, est)
    se_xy, se_th = metrics.segment_error(gt, est, lengths)
    return {"mate_xy": mate_xy, "mate_th": mate_th, "se_xy": se_xy, "se_th": se_th}


def heading_drift(t: np.ndarray, gt: np.ndarray, est: np.ndarray) -> float:
    """Signed heading drift of an estimate [rad/s]: least-squares slope of the unwrapped heading
    error θ_est − θ_VIO against time (a gyro bias shows up here one to one)."""
    if len(t) < 2:
        return float("nan")
    err = np.unwrap(np.asarray(wrap(est[:, 2] - gt[:, 2]), dtype=float))
    return float(np.polyfit(np.asarray(t, dtype=float) - t[0], err, 1)[0])


def gyro_bias_of(data: FusedArrays) -> float:
    """The sequence's effective gyro bias [rad/s]: mean of wz − VIO yaw rate over consecutive valid labels."""
    ok = data.valid[1:] & data.valid[:-1]
    if not ok.any():
        return float("nan")
    rate = np.asarray(wrap(np.diff(data.label[:, 2])), dtype=float) / np.diff(data.t)
    return float(np.mean((data.u[1:, 7] - rate)[ok]))


def mean_std(values: Iterable[float]) -> tuple[float, float]:
    """Mean and population standard deviation (ddof = 0) of the finite values; nan if none."""
    v = np.array([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if len(v) == 0:
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std())


def groups_of(results: Sequence[SeqResult]) -> list[str]:
    """Test groups present, A, B, C first then any other, then Overall."""
    present = sorted({r.test_type for r in results}, key=lambda g: (g not in ("A", "B", "C"), g))
    return present + [OVERALL]


def aggregate(results: Sequence[SeqResult]) -> dict[str, dict[str, dict]]:
    """group → method → {"n", "duration", metric: (mean, std)} over the sequences of the group."""
    out: dict[str, dict[str, dict]] = {}
    for g in groups_of(results):
        rows = [r for r in results if g == OVERALL or r.test_type == g]
        out[g] = {}
        for m in dict.fromkeys(r.method for r in rows):
            mr = [r for r in rows if r.method == m]
            out[g][m] = {"n": len(mr), "duration": float(sum(r.duration for r in mr))}
            for k in METRIC_KEYS:
                out[g][m][k] = mean_std(getattr(r, k) for r in mr)
    return out


def fmt(ms: tuple[float, float], digits: int = 3) -> str:
    m, s = ms
    if not (math.isfinite(m) and math.isfinite(s)):
        return "n/a"
    return f"{m:.{digits}f} ± {s:.{digits}f}"


def _ordered(methods: Iterable[str]) -> list[str]:
    ms = list(methods)
    return [m for m in METHODS if m in ms] + [m for m in ms if m not in METHODS]


def table1(agg: dict[str, dict[str, dict]]) -> str:
    """The paper's Table 1 layout: Test | Duration [s] | Method | 4 metrics (mean ± std)."""
    lines = [
        "| Test | Duration [s] | Method | " + " | ".join(METRIC_HEADERS) + " |",
        "|---|---|---|" + "---|" * len(METRIC_HEADERS),
    ]
    for g, by_method in agg.items():
        first = True
        for m in _ordered(by_method):
            a = by_method[m]
            name = METHODS.get(m, m)
            if m == "online":
                name = f"**{name}**"
            test = f"{g} ({a['n']} seq.)" if first else ""
            dur = f"{a['duration']:.0f}" if first else ""
            lines.append(f"| {test} | {dur} | {name} | " + " | ".join(fmt(a[k]) for k in METRIC_KEYS) + " |")
            first = False
    return "\n".join(lines)


def side_by_side(agg: dict[str, dict[str, dict]]) -> str:
    """Our numbers next to the paper's for the paper's four methods, per group present in both."""
    lines = [
        "| Test | Method | " + " | ".join(f"{h} ours | paper" for h in METRIC_HEADERS) + " |",
        "|---|---|" + "---|---|" * len(METRIC_HEADERS),
    ]
    for g, by_method in agg.items():
        if g not in PAPER_TABLE1:
            continue
        for m in PAPER_METHODS:
            if m not in by_method:
                continue
            ours = by_method[m]
            paper = PAPER_TABLE1[g][m]
            cells = [f"{fmt(ours[k])} | {fmt(p)}" for k, p in zip(METRIC_KEYS, paper)]
            dur = f"{g} ({ours['duration']:.0f} s / {PAPER_DURATIONS[g]} s)"
            lines.append(f"| {dur} | {METHODS[m]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def change_vs(agg_group: dict[str, dict], method: str, reference: str = "ekf") -> tuple[float, ...] | None:
    """Relative change of the mean of each metric, 100·(method − reference)/reference [%]."""
    if method not in agg_group or reference not in agg_group:
        return None
    out = []
    for k in METRIC_KEYS:
        ref, val = agg_group[reference][k][0], agg_group[method][k][0]
        out.append(100.0 * (val - ref) / ref if ref and math.isfinite(ref) and math.isfinite(val) else float("nan"))
    return tuple(out)


def pct(v: float) -> str:
    return "n/a" if not math.isfinite(v) else f"{v:+.1f} %".replace("-", "−")


def improvement_sentence(agg: dict[str, dict[str, dict]], method: str = "online") -> str:
    ch = change_vs(agg.get(OVERALL, {}), method)
    if ch is None:
        return f"({METHODS.get(method, method)} or the EKF was not run: no improvement to state.)"
    line = (
        f"Compared with the EKF baseline (Overall), {METHODS[method].lower()} changes the m-ATE by "
        f"{pct(ch[0])} on the position and {pct(ch[1])} on the orientation, and the Segment Error by "
        f"{pct(ch[2])} on the position and {pct(ch[3])} on the orientation (negative = lower error "
        f"than the EKF)."
    )
    if method in PAPER_IMPROVEMENTS:
        p = PAPER_IMPROVEMENTS[method]
        line += (
            f" The paper states improvements of {p[0]} % and {p[1]} % (m-ATE) and {p[2]} % and "
            f"{p[3]} % (SE), i.e. {pct(-p[0])}, {pct(-p[1])}, {pct(-p[2])}, {pct(-p[3])}."
        )
    return line


def improvements_table(agg: dict[str, dict[str, dict]]) -> str:
    lines = [
        "| Test | Method | " + " | ".join(f"{h} vs EKF" for h in METRIC_HEADERS) + " | paper (Overall) |",
        "|---|---|" + "---|" * (len(METRIC_HEADERS) + 1),
    ]
    for g, by_method in agg.items():
        for m in _ordered(by_method):
            if m == "ekf":
                continue
            ch = change_vs(by_method, m)
            if ch is None:
                continue
            paper = ""
            if g == OVERALL and m in PAPER_IMPROVEMENTS:
                paper = ", ".join(pct(-v) for v in PAPER_IMPROVEMENTS[m])
            lines.append(f"| {g} | {METHODS.get(m, m)} | " + " | ".join(pct(v) for v in ch) + f" | {paper} |")
    return "\n".join(lines)


def ranking(agg_group: dict[str, dict], key: str) -> str:
    order = sorted((m for m in agg_group if math.isfinite(agg_group[m][key][0])), key=lambda m: agg_group[m][key][0])
    return " < ".join(f"{METHODS.get(m, m)} {agg_group[m][key][0]:.3f}" for m in order)


def drift_table(
    drifts: dict[str, dict[str, float]], seq_types: dict[str, str], bias: dict[str, float], train_bias: float | None
) -> str:
    """Signed heading drift [mrad/s] per group, mean ± std over sequences, with the sequences' gyro bias."""
    groups = [g for g in dict.fromkeys(seq_types.values())] + [OVERALL]
    lines = ["| | " + " | ".join(groups) + " |", "|---|" + "---|" * len(groups)]

    def row(name: str, per_seq: dict[str, float]) -> str:
        cells = []
        for g in groups:
            ms = mean_std(1e3 * v for s, v in per_seq.items() if g == OVERALL or seq_types[s] == g)
            cells.append(f"{ms[0]:+.2f} ± {ms[1]:.2f}".replace("-", "−") if math.isfinite(ms[0]) else "n/a")
        return f"| {name} | " + " | ".join(cells) + " |"

    lines.append(row("gyro bias of the test sequences (wz − VIO yaw rate)", bias))
    for m in _ordered(drifts):
        lines.append(row(METHODS.get(m, m), drifts[m]))
    if train_bias is not None and math.isfinite(train_bias):
        lines.append(
            f"\nGyro bias of the training stream (wz − VIO yaw rate): {1e3 * train_bias:+.2f} mrad/s.".replace("-", "−")
        )
    return "\n".join(lines)


def per_sequence_csv(results: Sequence[SeqResult], path: str) -> None:
    with open(path, "w") as f:
        f.write("sequence,test_type,method,duration_s," + ",".join(METRIC_KEYS) + "\n")
        for r in results:
            f.write(
                f"{r.sequence},{r.test_type},{r.method},{r.duration:.2f},"
                + ",".join(f"{getattr(r, k):.6f}" for k in METRIC_KEYS)
                + "\n"
            )


# ---------------------------------------------------------------------------------------------
# TUM export (timestamp x y z qx qy qz qw), what evo_ape / evo_rpe read.


def write_tum(path: str, t: np.ndarray, poses: np.ndarray, comment: str = "") -> None:
    """Planar poses (x, y, θ) at times t [s] as a TUM trajectory (common/tum.py)."""
    tum.write_tum(path, tum.planar_rows(tum.seconds_to_ns(t), poses), comment)


def export_sequence_tum(folder: str, data: FusedArrays, trajectories: dict[str, np.ndarray]) -> dict[str, str]:
    """vio.tum (valid labels from the start index) and <method>.tum (every sample from it)."""
    s0 = start_index(data.valid)
    files = {}
    idx = np.flatnonzero(data.valid[s0:]) + s0
    files["vio"] = os.path.join(folder, "vio.tum")
    write_tum(files["vio"], data.t[idx], data.label[idx], "VIO labels (valid samples only), reference")
    for m, est in trajectories.items():
        files[m] = os.path.join(folder, f"{m}.tum")
        write_tum(files[m], data.t[s0:], est, f"{METHODS.get(m, m)}, open-loop from the first VIO pose")
    return files


# ---------------------------------------------------------------------------------------------
# report.md


def _f(v, digits: int = 3) -> str:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return str(v)
    return "n/a" if not math.isfinite(v) else f"{v:.{digits}f}"


def render_markdown(ctx: dict, agg: dict[str, dict[str, dict]]) -> str:
    L = ", ".join(f"{v:g}" for v in ctx["segment_lengths"])
    fitted, timings, tests = ctx["fitted"], ctx["timings"], ctx["tests"]
    out: list[str] = []
    w = out.append
    w(
        "# Offline evaluation: the paper's Table 1 and figures"
        + (" (QUICK RUN: not the real numbers)" if ctx["quick"] else "")
    )
    w("")
    w(
        f"Reproduce from the repository root with `{ctx['command']}` (add `--data DIR` to reuse a cache). "
        f"Written {ctx['date']} at commit {ctx['git']}; {ctx['machine']}; wall time "
        f"{timings['total'] / 60:.1f} min."
    )
    w("")
    tm = ctx["train_meta"]
    src = (
        f"simulated random teleoperation, simulator version {tm.get('simulator_version', '?')}, seed "
        f"{tm.get('seed', '?')}"
        if tm.get("source") == "simulator"
        else f"recording `{ctx['train_path']}`"
    )
    w(
        f"- **Training stream**: {ctx['train_samples']:,} samples at 25 Hz ({ctx['train_samples'] * 0.04:.0f} s; "
        f"{ctx['train_valid']:,} with a valid VIO label), {src}. Every method is fitted on it only."
    )
    dur = sum(t["duration"] for t in tests)
    per_group = ", ".join(
        f"{g} {sum(t['type'] == g for t in tests)} sequences / "
        f"{sum(t['duration'] for t in tests if t['type'] == g):.0f} s"
        for g in dict.fromkeys(t["type"] for t in tests)
    )
    seeds = [t["seed"] for t in tests if t.get("seed")]
    w(
        f"- **Test set**: {len(tests)} sequences, {dur:.0f} s ({per_group}); "
        + (
            f"simulator seeds {min(seeds, key=int)}–{max(seeds, key=int)} (one per sequence, distinct from the "
            f"training seed), simulator version {ctx['simulator_version']}."
            if seeds
            else "recordings."
        )
    )
    w(
        "- **Protocol**: every method starts at the first valid VIO pose of a sequence and integrates open-loop "
        "over the whole sequence (no VIO correction); errors are taken against VIO at every sample with a valid "
        "label."
    )
    w(
        f"- **Metrics** (common/metrics.py): m-ATE without alignment; Segment Error over segment lengths "
        f"**{L} m** (absolute errors, averaged over every start, then over the lengths). Each cell is mean ± "
        "standard deviation (population, ddof 0) over the sequences of the group; Overall pools all sequences."
    )
    w(
        f"- **Seeds**: network initialisation and shuffling {ctx['seed']}"
        + (f", training drive {ctx['train_seed']}" if ctx["train_seed"] is not None else "")
        + (f", test sequence i uses {ctx['test_seed']} + i" if ctx["test_seed"] is not None else "")
        + "."
    )
    w("")
    w("## Table 1 (the paper's layout)")
    w("")
    w(table1(agg))
    w("")
    w(
        "The last three rows of each group are not in the paper: raw wheel odometry, the kinematic prior the "
        "network corrects integrated without any network, and online learning with the paper's direct "
        "formulation (no prior), so that one sees what the network adds."
    )
    w("")
    w("## Online learning vs the EKF")
    w("")
    w(improvement_sentence(agg, "online"))
    w("")
    w("Relative change of each mean against the EKF, 100·(method − EKF)/EKF:")
    w("")
    w(improvements_table(agg))
    w("")
    w("## Our numbers next to the paper's")
    w("")
    w(
        "Cells are *ours | paper* (mean ± std). The paper's data are a real Jackal with a T265 in one room; "
        f"ours are simulated (docs/simulator.md), and the paper does not state its segment lengths (ours: {L} m), "
        "nor whether its ± is over sequences or over segments: compare orders of magnitude and rankings, not digits."
    )
    w("")
    w(side_by_side(agg))
    w("")
    if OVERALL in agg:
        w("## Rankings (Overall means, lower is better)")
        w("")
        for k, h in zip(METRIC_KEYS, METRIC_HEADERS):
            w(f"- {h}: {ranking(agg[OVERALL], k)}")
        w("")
    if ctx.get("drift"):
        d = ctx["drift"]
        w("## Heading drift (diagnostic)")
        w("")
        w(
            "Signed heading drift of each method [mrad/s]: the least-squares slope of θ_est − θ_VIO against time, "
            "mean ± std over sequences. The first row is each test sequence's own gyro bias (mean of wz − VIO yaw "
            "rate): integrating the raw gyro (the prior) drifts by exactly that. In the simulator every run draws "
            "its own turn-on gyro bias (docs/simulator.md), so a bias learned on the training stream does not carry "
            "over to a test sequence."
        )
        w("")
        w(drift_table(d["methods"], d["types"], d["gyro_bias"], d.get("train_gyro_bias")))
        if "ekf" in fitted:
            w(
                f"The EKF subtracts the bias tune_ekf estimated on the training stream, "
                f"{1e3 * fitted['ekf']['gyro_bias']:+.2f} mrad/s.".replace("-", "−")
            )
        w("")
    w("## Figures")
    w("")
    fig = ctx["figures"]
    cut = ", ".join(METHODS.get(m, m) for m in ctx["cut"])
    w(
        f"**Trajectories** on {ctx['figure_sequence']} (paper Fig. 5): every method integrated open-loop from the "
        "first VIO pose." + (f" Axes are cut at the VIO extent ± 1.5 m; {cut} leave(s) that area." if cut else "")
    )
    w("")
    w(f"![trajectories]({fig['trajectories']})")
    w("")
    w("**Absolute position and orientation error over time** on the same sequence (paper Fig. 6).")
    w("")
    w(f"![errors]({fig['errors']})")
    w("")
    if "histograms" in fig:
        w(
            f"**Histograms of the Segment Errors of test B** (paper Fig. 4): every start of every B sequence, "
            f"lengths {L} m pooled; position left, orientation right."
        )
        w("")
        w(f"![histograms]({fig['histograms']})")
        w("")
    if "learning_curve" in fig:
        w(
            f"**Learning curve**: the online learner's snapshot every {ctx['curve_every']:,} training samples, "
            f"evaluated (same protocol and metrics) on a fixed subset of the test set, the first sequence of each "
            f"group ({', '.join(ctx['curve_subset'])}); horizontal lines are the methods trained once, on the same "
            "subset."
        )
        w("")
        w(f"![learning curve]({fig['learning_curve']})")
        w("")
        for m, c in ctx["curves"].items():
            if not c:
                continue
            w(f"{METHODS.get(m, m)} on the curve subset:")
            w("")
            w("| samples seen | " + " | ".join(METRIC_HEADERS) + " |")
            w("|---|" + "---|" * len(METRIC_HEADERS))
            picks = c if len(c) <= 12 else [c[i] for i in np.unique(np.linspace(0, len(c) - 1, 12).round().astype(int))]
            for n, v in picks:
                w(f"| {n:,} | " + " | ".join(_f(v[k]) for k in METRIC_KEYS) + " |")
            w("")
        refs = ctx.get("curve_references") or {}
        if refs:
            w(
                "Reference methods on the same subset: "
                + "; ".join(f"{METHODS.get(m, m)} " + ", ".join(_f(v[k]) for k in METRIC_KEYS) for m, v in refs.items())
                + " (m-ATE_xy, m-ATE_θ, SE_xy, SE_θ)."
            )
            w("")
    w("## The methods as run")
    w("")
    if "wheel" in fitted:
        w(
            f"- **Wheel odometry (raw)**: common/kinematics.wheel_deltas with the stock effective track "
            f"{fitted['wheel']['track_eff']:.5f} m (robot description {fitted['wheel'].get('robot', 'jackal')}), "
            "exact arcs."
        )
    if "ekf" in fitted:
        e = fitted["ekf"]
        noise = ", ".join(f"{k} {v:.3g}" for k, v in e["noise"].items() if v is not None)
        off = [k for k, v in e["noise"].items() if v is None]
        w(
            f"- **EKF** (common/ekf.py, robot_localization-style planar filter fusing wheel vx, vy = 0, wheel ω, "
            f"gyro ω and accelerometer ax): noise tuned by `tune_ekf` on the training stream only "
            f"({e['n_windows']} windows of {e['segment_s']:g} s, score = {e['score']}: default "
            f"{_f(e['default_score'], 4)} → tuned {_f(e['best_score'], 4)}); gyro bias {e['gyro_bias']:.5f} rad/s; "
            f"{noise}"
            + (f"; not fused: {', '.join(off)}" if off else "")
            + f". Tuning took {timings.get('ekf_tuning', 0):.0f} s."
        )
    if "prior" in fitted:
        w(
            "- **Prior only (gyro-wheel)**: common/prior.py's gyro-wheel prior (wheel translation along an arc whose "
            "heading change is the raw gyro wz·dt, no bias removed), integrated without any network: what the "
            "networks with a prior start from."
        )
    for key in ("online", "online_noprior"):
        if key in fitted:
            o = fitted[key]
            w(
                f"- **{METHODS[key]}**: common/online.OnlineLearner (the trainer service's loop), prior "
                f"`{o['arch']['prior']}`, lr {o['lr']:g}, batch {o['batch_size']}, normalisation fitted on the first "
                f"{o['warmup']} pairs; one pass in recording order over {o['samples_seen']:,} samples = "
                f"{o['pairs_seen']:,} labelled windows → {o['steps']:,} Adam steps ({o['pairs_unused']} pairs left "
                f"waiting for a batch), {o['seconds']:.0f} s of training ({o['ms_per_step']:.1f} ms per step incl. "
                f"sample handling); mean loss of the last 100 steps {_f(o['final_loss_mean_last_100'])} "
                "(standardised MAE). The final snapshot is evaluated through WeightSnapshot → Predictor."
            )
    for key in ("batch", "ffnn"):
        if key in fitted:
            b = fitted[key]
            arch = b["arch"]
            desc = (
                "the paper's network (ModelConfig())"
                if arch["arch"] == "remnet2d"
                else f"MLP {arch['layers']} × {arch['hidden']} on the flattened window (ModelConfig(arch='ffnn'))"
            )
            hist = "; ".join(f"{h['epoch']}: {h['train_loss']:.4f} / {h['val_loss']:.4f}" for h in b["history"])
            w(
                f"- **{METHODS[key]}**: {desc}, prior `{arch['prior']}`; {b['n_train']:,} training / {b['n_val']:,} "
                f"validation pairs (contiguous 80/20 split in time, the training part shuffled every epoch); Adam lr "
                f"{b['lr']:g}, batch {b['batch_size']}, MAE; at most {b['max_epochs']} epochs, early stopping with "
                f"patience {b['patience']} on the validation loss, best weights restored: {b['epochs_run']} epoch(s) "
                f"run, best epoch {b['best_epoch']}, {b['seconds']:.0f} s. Epoch: train / validation loss "
                f"(standardised MAE): {hist}."
            )
    w("")
    ev = ctx["evo"]
    w("## evo cross-check of this report")
    w("")
    if ev.get("available"):
        w(
            f"The exported TUM files were read back with evo and compared with our metrics. evo APE "
            f"(translation_part / rotation_angle_rad, mean, no alignment) vs our m-ATE over every sequence and "
            f"method: largest absolute difference {ev['ape_max_abs_diff_xy']:.1e} m and "
            f"{ev['ape_max_abs_diff_th']:.1e} rad (rounding of the TUM text)."
        )
        w("")
        w(
            f"evo RPE (delta {L} m, all pairs, pairs from the reference, rel_delta_tol 0.1, averaged over the "
            f"lengths) vs our Segment Error on {ev['rpe_sequence']}; the two differ by the segment-end rule "
            "(docs/evaluation.md):"
        )
        w("")
        w("| method | SE_xy ours | evo RPE | SE_θ ours | evo RPE |")
        w("|---|---|---|---|---|")
        for m, r in ev["rpe"].items():
            w(
                f"| {METHODS.get(m, m)} | {_f(r['se_xy'], 4)} | {_f(r['evo_se_xy'], 4)} | {_f(r['se_th'], 4)} | "
                f"{_f(r['evo_se_th'], 4)} |"
            )
    else:
        w("Skipped: evo is not installed (`pip install -e .[test]`) or the TUM export was disabled.")
    w("")
    w("## Test sequences")
    w("")
    w("| sequence | test | profile | seed | duration [s] | samples | VIO path length [m] | valid labels |")
    w("|---|---|---|---|---|---|---|---|")
    for t in tests:
        w(
            f"| {t['name']} | {t['type']} | {t.get('profile') or '-'} | {t.get('seed') or '-'} | {t['duration']:.0f} | "
            f"{t['samples']:,} | {t['path_length']:.1f} | {100 * t['label_valid']:.1f} % |"
        )
    w("")
    w("## Timings and files")
    w("")
    w("Seconds: " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items()) + ".")
    w("")
    w(
        "- `per_sequence.csv`: every metric of every method on every sequence; `results.json`: everything above "
        "(configuration, fitted parameters, learning curves, aggregates)."
    )
    w(
        "- `traj/<sequence>/<method>.tum` and `traj/<sequence>/vio.tum`: trajectories in TUM format "
        "(timestamp x y z qx qy qz qw; z = 0, yaw quaternion; timestamps in s from the sequence start), e.g. "
        "`evo_ape tum traj/S/vio.tum traj/S/online.tum` and `evo_rpe tum traj/S/vio.tum traj/S/online.tum "
        "--delta 1 --delta_unit m --all_pairs --pairs_from_reference`. With `data/`, they are not committed "
        "(`.gitignore`): rerun the command to get them."
    )
    w("")
    return "\n".join(out)

"""Metrics per sequence, their aggregation, the report's tables and the TUM export.

Metrics come from common/odometry/metrics.py only (m-ATE without alignment, Segment Error averaged over the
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
from odomlearn.tools.evaluation.methods import EKFS, METHODS, PAPER_METHODS, RAW_OF, start_index

METRIC_KEYS = ("mate_xy", "mate_th", "se_xy", "se_th")
METRIC_HEADERS = ("m-ATE_(x,y) [m]", "m-ATE_θ [rad]", "SE_(x,y) [m]", "SE_θ [rad]")
OVERALL = "Overall"

#: The paper's Table 1 (mean, std), Overall rows.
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
    """Our numbers next to the paper's for the paper's four methods (its EKF ↔ our stock EKF)."""
    lines = [
        "| Test | Method | " + " | ".join(f"{h} ours | paper" for h in METRIC_HEADERS) + " |",
        "|---|---|" + "---|---|" * len(METRIC_HEADERS),
    ]
    for g, by_method in agg.items():
        if g not in PAPER_TABLE1:
            continue
        for paper_key, m in PAPER_METHODS.items():
            if m not in by_method:
                continue
            ours = by_method[m]
            paper = PAPER_TABLE1[g][paper_key]
            cells = [f"{fmt(ours[k])} | {fmt(p)}" for k, p in zip(METRIC_KEYS, paper)]
            dur = f"{g} ({ours['duration']:.0f} s / {PAPER_DURATIONS[g]} s)"
            lines.append(f"| {dur} | {METHODS[m]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


BEST_EKF = "best_ekf"  # reference: the better of the two EKFs, metric by metric


def reference_means(agg_group: dict[str, dict], reference: str) -> tuple[float, ...] | None:
    """The reference's Overall means per metric; BEST_EKF = the lower of the EKFs present, per metric."""
    if reference == BEST_EKF:
        present = [m for m in EKFS if m in agg_group]
        if not present:
            return None
        return tuple(min(agg_group[m][k][0] for m in present) for k in METRIC_KEYS)
    if reference not in agg_group:
        return None
    return tuple(agg_group[reference][k][0] for k in METRIC_KEYS)


def change_vs(agg_group: dict[str, dict], method: str, reference: str = BEST_EKF) -> tuple[float, ...] | None:
    """Relative change of the mean of each metric, 100·(method − reference)/reference [%]."""
    ref = reference_means(agg_group, reference)
    if method not in agg_group or ref is None:
        return None
    out = []
    for k, r in zip(METRIC_KEYS, ref):
        val = agg_group[method][k][0]
        out.append(100.0 * (val - r) / r if r and math.isfinite(r) and math.isfinite(val) else float("nan"))
    return tuple(out)


def pct(v: float) -> str:
    return "n/a" if not math.isfinite(v) else f"{v:+.1f} %".replace("-", "−")


def _ref_name(reference: str) -> str:
    return "the better of the two EKFs (per metric)" if reference == BEST_EKF else METHODS.get(reference, reference)


def improvement_sentence(agg: dict[str, dict[str, dict]], method: str = "online", reference: str = BEST_EKF) -> str:
    ch = change_vs(agg.get(OVERALL, {}), method, reference)
    if ch is None:
        return f"({METHODS.get(method, method)} or {_ref_name(reference)} was not run: no improvement to state.)"
    line = (
        f"Compared with {_ref_name(reference)} (Overall), {METHODS[method].lower()} changes the m-ATE by "
        f"{pct(ch[0])} on the position and {pct(ch[1])} on the orientation, and the Segment Error by "
        f"{pct(ch[2])} on the position and {pct(ch[3])} on the orientation (negative = lower error)."
    )
    if method in PAPER_IMPROVEMENTS:
        p = PAPER_IMPROVEMENTS[method]
        line += (
            f" The paper states improvements over its EKF of {p[0]} % and {p[1]} % (m-ATE) and {p[2]} % and "
            f"{p[3]} % (SE), i.e. {pct(-p[0])}, {pct(-p[1])}, {pct(-p[2])}, {pct(-p[3])}."
        )
    return line


def improvements_table(agg: dict[str, dict[str, dict]], reference: str = BEST_EKF) -> str:
    """Every method's relative change against the reference, per group."""
    lines = [
        "| Test | Method | " + " | ".join(f"{h}" for h in METRIC_HEADERS) + " |",
        "|---|---|" + "---|" * len(METRIC_HEADERS),
    ]
    for g, by_method in agg.items():
        for m in _ordered(by_method):
            if m == reference:
                continue
            ch = change_vs(by_method, m, reference)
            if ch is not None:
                lines.append(f"| {g} | {METHODS.get(m, m)} | " + " | ".join(pct(v) for v in ch) + " |")
    return "\n".join(lines)


def paper_ratios_table(agg: dict[str, dict[str, dict]]) -> str:
    """Overall change of online/batch/FFNN against each EKF and the better one, beside the paper's."""
    group = agg.get(OVERALL, {})
    refs = [r for r in (*EKFS, BEST_EKF) if reference_means(group, r) is not None]
    lines = [
        "| Method | against | " + " | ".join(METRIC_HEADERS) + " |",
        "|---|---|" + "---|" * len(METRIC_HEADERS),
    ]
    for m in ("online", "batch", "ffnn"):
        if m not in group:
            continue
        for r in refs:
            ch = change_vs(group, m, r)
            if ch is not None:
                lines.append(f"| {METHODS[m]} | {_ref_name(r)} | " + " | ".join(pct(v) for v in ch) + " |")
        if m in PAPER_IMPROVEMENTS:
            lines.append(
                f"| {METHODS[m]} | the paper's EKF (paper's numbers) | "
                + " | ".join(pct(-v) for v in PAPER_IMPROVEMENTS[m])
                + " |"
            )
    return "\n".join(lines)


def bias_handling_table(agg: dict[str, dict[str, dict]]) -> str:
    """Overall: each no-bias-handling row beside its bias-handled counterpart, and the change."""
    group = agg.get(OVERALL, {})
    lines = [
        "| Method | " + " | ".join(f"{h} before → with bias handling" for h in METRIC_HEADERS) + " |",
        "|---|" + "---|" * len(METRIC_HEADERS),
    ]
    for raw, new in RAW_OF.items():
        if raw not in group or new not in group or raw == "online_noprior":
            continue
        cells = []
        for k in METRIC_KEYS:
            a, b = group[raw][k][0], group[new][k][0]
            cells.append(f"{_f(a)} → {_f(b)} ({pct(100.0 * (b - a) / a) if a else 'n/a'})")
        lines.append(f"| {METHODS[new]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def ranking(agg_group: dict[str, dict], key: str) -> str:
    order = sorted((m for m in agg_group if math.isfinite(agg_group[m][key][0])), key=lambda m: agg_group[m][key][0])
    return " < ".join(f"{METHODS.get(m, m)} {agg_group[m][key][0]:.3f}" for m in order)


def drift_table(drift: dict) -> str:
    """Signed heading drift [mrad/s] per group, mean ± std over sequences, with the sequences' gyro bias
    (from VIO, reference only) and the bias the shared estimator removed (standstill only)."""
    seq_types = drift["types"]
    groups = [g for g in dict.fromkeys(seq_types.values())] + [OVERALL]
    lines = ["| | " + " | ".join(groups) + " |", "|---|" + "---|" * len(groups)]

    def row(name: str, per_seq: dict[str, float], scale: float = 1e3, digits: int = 2, sign: str = "+") -> str:
        cells = []
        for g in groups:
            ms = mean_std(scale * v for s, v in per_seq.items() if g == OVERALL or seq_types[s] == g)
            cell = f"{ms[0]:{sign}.{digits}f} ± {ms[1]:.{digits}f}".replace("-", "−")
            cells.append(cell if math.isfinite(ms[0]) else "n/a")
        return f"| {name} | " + " | ".join(cells) + " |"

    lines.append(row("gyro bias of the test sequences (wz − VIO yaw rate; reference only)", drift["gyro_bias"]))
    if "bias_removed" in drift:
        lines.append(
            row("bias removed by the shared estimator (standstill only; mean over the sequence)", drift["bias_removed"])
        )
        lines.append(row("fraction of samples fused as standstill [%]", drift["still_fraction"], 100.0, 1, ""))
    for m in _ordered(drift["methods"]):
        lines.append(row(METHODS.get(m, m), drift["methods"][m]))
    tb = drift.get("train_gyro_bias")
    if tb is not None and math.isfinite(tb):
        text = f"\nGyro bias of the training stream (wz − VIO yaw rate): {1e3 * tb:+.2f} mrad/s"
        if "train_bias_removed" in drift:
            removed = 1e3 * drift["train_bias_removed"]
            text += f"; the shared estimator (standstill + VIO heading) removed {removed:+.2f} mrad/s on average"
        lines.append((text + ".").replace("-", "−"))
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Goals (benchmark figures, not test assertions)


@dataclass
class Goal:
    protocol: str
    text: str
    met: bool | None  # None: not measured in this run
    detail: str


def _mean(group: dict, m: str, k: str) -> float:
    return group[m][k][0] if m in group else float("nan")


#: A method is "better" than another on a number only if lower by more than this fraction: the
#: methods that integrate the same compensated gyro differ in the θ columns by rounding, and a
#: 1e-8 rad difference is a tie, not a win (the spread over sequences is far larger still).
TIE = 0.01


def _tie(a: float, b: float) -> bool:
    return abs(a - b) <= TIE * abs(b)


def _versus(a: float, b: float) -> tuple[bool, str]:
    """(a better than b, "a vs b" with a tie marked and enough digits to see the difference)."""
    if _tie(a, b):
        return False, f"{_f(a, 4)} vs {_f(b, 4)} (tie: within {100 * TIE:g} %)"
    return a < b, f"{_f(a)} vs {_f(b)}"


def paper_goals(agg: dict[str, dict[str, dict]]) -> list[Goal]:
    g = agg.get(OVERALL, {})
    out = []
    ref = reference_means(g, BEST_EKF)
    if "online" in g and ref is not None:
        vs = [_versus(_mean(g, "online", k), r) for k, r in zip(METRIC_KEYS, ref)]
        cells = [f"{h} {text}" for h, (_, text) in zip(METRIC_HEADERS, vs)]
        out.append(
            Goal(
                "paper",
                "online learning better than the better EKF on all four Overall numbers "
                f"(by more than {100 * TIE:g} %)",
                all(better for better, _ in vs),
                "; ".join(cells),
            )
        )
    else:
        out.append(
            Goal("paper", "online learning better than the better EKF on all four Overall numbers", None, "not run")
        )
    if "online" in g and "prior" in g:
        ks = ("mate_xy", "se_xy")
        vs = [_versus(_mean(g, "online", k), _mean(g, "prior", k)) for k in ks]
        met = all(better for better, _ in vs)
        detail = "; ".join(f"{METRIC_HEADERS[METRIC_KEYS.index(k)]} {text}" for k, (_, text) in zip(ks, vs))
        out.append(Goal("paper", "online learning better than the prior alone on m-ATE_xy and SE_xy", met, detail))
    if "online" in g and "batch" in g:
        o, b = _mean(g, "online", "mate_xy"), _mean(g, "batch", "mate_xy")
        out.append(
            Goal(
                "paper",
                "online learning within 15 % of batch learning on m-ATE_xy",
                o <= 1.15 * b,
                f"{_f(o)} vs {_f(b)} ({pct(100 * (o - b) / b)})",
            )
        )
    return out


def recording_outage_goals(table: dict[str, dict[str, dict[str, float]]]) -> list[Goal]:
    """The goal of the outage protocol on real recordings: at 30 s, the learned odometry's median
    end-of-outage position error below the better EKF's and the wheels'."""
    by = table.get("30", {})
    if "online" not in by or not any(m in by for m in (*EKFS, "wheel")):
        return [
            Goal(
                "outage",
                "online median end-of-outage position error at 30 s below the better EKF's and the wheels'",
                None,
                "no 30 s outage ran",
            )
        ]
    o = by["online"]["median_xy"]
    vs = [(m, _versus(o, by[m]["median_xy"])) for m in ("ekf", "ekf_stock", "wheel") if m in by]
    best = min((m for m in EKFS if m in by), key=lambda m: by[m]["median_xy"], default=None)
    keep = [(m, v) for m, v in vs if m == "wheel" or m == best]
    return [
        Goal(
            "outage",
            "online median end-of-outage position error at 30 s below the better EKF's and the wheels'",
            all(better for _, (better, _) in keep),
            "; ".join(f"online vs {METHODS.get(m, m)}: {text} m" for m, (_, text) in keep),
        )
    ]


def outage_goals(
    table: dict[str, dict[str, dict[str, float]]], truth: dict[str, dict[str, dict[str, float]]] | None = None
) -> list[Goal]:
    """The outage goals on the VIO-referenced table; `truth` (the diagnostic against the simulator's
    true motion) adds VIO's own error, the floor of any comparison with VIO."""
    out = []
    if not table:
        return [Goal("outage", "VIO-outage protocol", None, "not run")]
    t60 = table.get("60", {})
    if "online" in t60 and any(m in t60 for m in EKFS):
        best = min(t60[m]["median_xy"] for m in EKFS if m in t60)
        o = t60["online"]["median_xy"]
        detail = f"{_f(o)} m vs {_f(best)} m (ratio {o / best:.2f})"
        if truth and "vio" in truth.get("60", {}):
            floor = truth["60"]["vio"]["median_xy"]
            detail += f"; VIO's own error at 60 s, what a perfect odometry scores against it: {_f(floor)} m"
            if "online" in truth["60"] and all(m in truth["60"] for m in EKFS):
                ot = truth["60"]["online"]["median_xy"]
                bt = min(truth["60"][m]["median_xy"] for m in EKFS)
                detail += f"; against the true motion {_f(ot)} m vs {_f(bt)} m (ratio {ot / bt:.2f})"
        out.append(
            Goal(
                "outage",
                "online median end-of-outage position error at 60 s at most half the better EKF's",
                o <= 0.5 * best,
                detail,
            )
        )
    worse = []
    for d, by in table.items():
        if "online" not in by:
            continue
        for m in (*EKFS, "prior"):
            if m in by and not by["online"]["median_xy"] < by[m]["median_xy"]:
                worse.append(
                    f"{d} s: {METHODS.get(m, m)} {_f(by[m]['median_xy'])} ≤ online {_f(by['online']['median_xy'])}"
                )
    if any("online" in by for by in table.values()):
        out.append(
            Goal(
                "outage",
                "online better than both EKFs and the prior at every duration (median position error)",
                not worse,
                "; ".join(worse) if worse else "at " + ", ".join(f"{d} s" for d in table),
            )
        )
    return out


def all_goals(agg: dict[str, dict[str, dict]], table: dict, proto: dict | None) -> list[Goal]:
    """Every goal of a run: the paper protocol's, the outage protocol's (on recordings: its own too)."""
    proto = proto or {}
    goals = paper_goals(agg) + outage_goals(table, proto.get("against_truth"))
    if proto.get("config", {}).get("profile") == "recording":
        goals += recording_outage_goals(table)
    return goals


def goals_table(goals: Sequence[Goal]) -> str:
    lines = ["| protocol | goal | met | measured |", "|---|---|---|---|"]
    for gl in goals:
        met = "n/a" if gl.met is None else ("**yes**" if gl.met else "**no**")
        lines.append(f"| {gl.protocol} | {gl.text} | {met} | {gl.detail} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# The outage protocol's tables

OUTAGE_KEYS = ("median_xy", "p90_xy", "median_theta", "p90_theta")


def outage_table(table: dict[str, dict[str, dict[str, float]]]) -> str:
    """Median and p90 end-of-outage errors, one row per method, one column pair per duration."""
    durs = list(table)
    methods_ = _ordered(dict.fromkeys(m for by in table.values() for m in by))
    head = " | ".join(f"{d} s xy median / p90 [m] | {d} s θ median / p90 [rad]" for d in durs)
    lines = [f"| method | {head} |", "|---|" + "---|---|" * len(durs)]
    for m in methods_:
        cells = []
        for d in durs:
            r = table[d].get(m)
            if r is None:
                cells += ["–", "–"]
                continue
            cells.append(f"{_f(r['median_xy'])} / {_f(r['p90_xy'])}")
            cells.append(f"{_f(r['median_theta'])} / {_f(r['p90_theta'])}")
        name = f"**{METHODS.get(m, m)}**" if m == "online" else METHODS.get(m, m)
        if m == "vio":
            name = "VIO itself (the reference's own error)"
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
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
    """Planar poses (x, y, θ) at times t [s] as a TUM trajectory (common/io/tum.py)."""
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


def _lines(*parts: str | None) -> list[str]:
    """A section as paragraphs: each part followed by a blank line (None parts are skipped)."""
    out: list[str] = []
    for p in parts:
        if p is not None:
            out += [p, ""]
    return out


def _window(meta: dict) -> str:
    """' (seconds a–b of BAG)' for a recording imported with `odomlearn import --start/--end`."""
    w = meta.get("window_s")
    if not w:
        return ""
    a, _, b = str(w).partition(",")
    return f" (seconds {a}–{b or 'end'} of `{meta.get('source', '?')}`)"


def _recordings(ctx: dict) -> list[tuple[str, dict]]:
    """(path, metadata) of each test recording once (the pieces of a split one share theirs)."""
    return list({t["path"]: t.get("meta") or {} for t in ctx["tests"]}.items())


def _continues(ctx: dict) -> str:
    names = [t["name"] for t in ctx["tests"] if t.get("continues")]
    if not names:
        return ""
    return (
        f" {', '.join(names)} continue(s) the training recording (a later window of the same bag on the same grid: "
        "the same power-up of the robot), so the gyro-bias estimate carries on from the training stream's end."
    )


def _header(ctx: dict) -> list[str]:
    L = ", ".join(f"{v:g}" for v in ctx["segment_lengths"])
    tests, tm = ctx["tests"], ctx["train_meta"]
    title = "# Offline evaluation: the paper's Table 1, and VIO outages" + (
        " (QUICK RUN: not the real numbers)" if ctx["quick"] else ""
    )
    src = (
        f"simulated random teleoperation, simulator version {tm.get('simulator_version', '?')}, seed "
        f"{tm.get('seed', '?')}"
        if tm.get("source") == "simulator"
        else f"recording `{ctx['train_path']}`" + _window(tm)
    )
    dur = sum(t["duration"] for t in tests)
    per_group = ", ".join(
        f"{g} {sum(t['type'] == g for t in tests)} sequences / "
        f"{sum(t['duration'] for t in tests if t['type'] == g):.0f} s"
        for g in dict.fromkeys(t["type"] for t in tests)
    )
    seeds = [t["seed"] for t in tests if t.get("seed")]
    test_src = (
        f"simulator seeds {min(seeds, key=int)}–{max(seeds, key=int)} (one per sequence, distinct from the "
        f"training seed), simulator version {ctx['simulator_version']}."
        if seeds
        else "recordings: " + ", ".join(f"`{p}`{_window(m)}" for p, m in _recordings(ctx)) + "." + _continues(ctx)
    )
    seeds_txt = (
        f"- **Seeds**: network initialisation and shuffling {ctx['seed']}"
        + (f", training drive {ctx['train_seed']}" if ctx["train_seed"] is not None else "")
        + (f", test sequence i uses {ctx['test_seed']} + i" if ctx["test_seed"] is not None else "")
        + "."
    )
    return _lines(
        title,
        f"Reproduce from the repository root with `{ctx['command']}` (add `--data DIR` to reuse a cache). "
        f"Written {ctx['date']} at commit {ctx['git']}; {ctx['machine']}; wall time "
        f"{ctx['timings']['total'] / 60:.1f} min"
        + (
            f" (1-minute load average {ctx['load'][0]:.1f} at the start, {ctx['load'][1]:.1f} at the end: the machine "
            "is shared)"
            if ctx.get("load")
            else ""
        )
        + ".",
        "\n".join(
            [
                f"- **Training stream**: {ctx['train_samples']:,} samples at 25 Hz ({ctx['train_samples'] * 0.04:.0f} "
                f"s; {ctx['train_valid']:,} with a valid VIO label), {src}. Every method is fitted on it only.",
                f"- **Test set (paper protocol)**: {len(tests)} sequences, {dur:.0f} s ({per_group}); {test_src}",
                "- **Paper protocol**: every method starts at the first valid VIO pose of a sequence and integrates "
                "open-loop over the whole sequence (no VIO correction); errors are taken against VIO at every sample "
                "with a valid label.",
                "- **Deployment protocol** (VIO outages): see its section below.",
                "- **Metrics** (common/odometry/metrics.py): m-ATE without alignment; Segment Error over "
                f"segment lengths **{L} m** (absolute errors, averaged over every start, then over the lengths). "
                "Each cell is mean ± standard deviation (population, ddof 0) over the sequences of the group; "
                "Overall pools all sequences.",
                seeds_txt,
            ]
        ),
    )


def _knowledge_section(ctx: dict) -> list[str]:
    """Which information each method was allowed to use."""
    rows = [
        ("Wheel odometry (raw)", "nothing (stock calibration)", "no gyro", "–"),
        ("Prior only (gyro-wheel)", "nothing (stock calibration)", "compensated", "–"),
        (
            "EKF (stock / careful)",
            "noise tuned by tune_ekf on the compensated training stream",
            "compensated",
            "–",
        ),
        ("Online / batch learning, FFNN", "the compensated training stream and its labels", "compensated", "–"),
        (
            "… no bias handling (before the shared gyro-bias handling)",
            "the raw training stream; the EKF subtracts one bias measured on it",
            "raw",
            "–",
        ),
    ]
    lines = [
        "| method | what it learned / was tuned from | gyro samples it integrates | test labels |",
        "|---|---|---|---|",
    ]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    return ["## What each method knows", ""] + _lines(
        "One gyro-bias estimator (common/odometry/gyro_bias.py, docs/model.md) gives every method that integrates "
        "the gyro the same bias-compensated samples (wz minus the estimate at each sample). On the training stream "
        "it uses standstills and the VIO heading (labels are training data there). On a test sequence of the paper "
        "protocol it uses **standstills only**: test labels are reference, no method sees them. In the outage "
        "protocol it uses standstills and the VIO heading while VIO is healthy, and is frozen at the outage start.",
        None
        if not any(t.get("continues") for t in ctx["tests"])
        else "A test recording that continues the training recording (a later window of the same bag: the same "
        "power-up) starts its estimator from the training stream's final estimate, then uses its standstills only.",
        _labels_sentence(ctx.get("labels_train") or {}),
        "\n".join(lines),
    )


def _labels_sentence(lab: dict) -> str | None:
    """How many training labels the label check let through (common/odometry/label_check.py)."""
    if not lab:
        return None
    refused = {k: v for k, v in (lab.get("verdicts") or {}).items() if k not in ("ok", "unknown")}
    return (
        "The training stream's labels are judged against the robot's own wheels and gyro before anything learns "
        "or tunes from them (common/odometry/label_check.py, the online learner's rule for every method: "
        f"label_masks): {lab['taken']:,} of {lab['valid']:,} valid labels taken (their headings feed the bias "
        f"estimator, the EKF tuning uses only them), {lab['taught']:,} of {lab['steps']:,} label steps taught "
        "(batch learning and the FFNN train on those pairs only)"
        + ("; refused: " + ", ".join(f"{k} {v:,}" for k, v in sorted(refused.items())) if refused else "; none refused")
        + "."
    )


def _table1_section(agg: dict) -> list[str]:
    return ["## Table 1 (the paper's layout)", ""] + _lines(
        table1(agg),
        "Rows: the stock-style EKF (fusing wheel ω like the Jackal's robot_localization setup) and a careful "
        "EKF (gyro yaw rate, wheel vx; the wheels' ω is never fused; each sample's rates fused before they are "
        "integrated over the 40 ms they were measured in, where robot_localization's predict-then-fuse order makes "
        "the stock EKF's pose lag the rates by one sample), both with the shared bias compensation; "
        "online, batch learning and the FFNN on compensated inputs; raw wheel odometry and the prior the networks "
        "correct. The rows marked *no bias handling* are the methods as they were before (raw gyro samples; the "
        "EKF subtracting the training stream's bias), for comparison. The networks' heading formulation is "
        'chosen from the training data (docs/model.md, `heading="auto"`; each method\'s choice is in its line '
        "below): where it chose the compensated gyro, their θ columns equal the prior's by construction and what "
        "they add is in the (x, y) columns.",
    )


def _goals_section(ctx: dict, agg: dict) -> list[str]:
    goals = all_goals(agg, ctx.get("outage") or {}, ctx.get("outage_protocol"))
    g, ref = agg.get(OVERALL, {}), reference_means(agg.get(OVERALL, {}), BEST_EKF)
    heading_ties = ref is not None and any(
        _tie(_mean(g, "online", k), r) for k, r in zip(METRIC_KEYS, ref) if k in ("mate_th", "se_th")
    )
    return ["## Goals", ""] + _lines(
        'Benchmark figures of this run, not test assertions. "The EKF" is the better of the two EKFs, metric by '
        "metric (Overall means of the paper protocol; medians of the outage protocol).",
        goals_table(goals),
        None
        if not heading_ties
        else 'Why the heading columns tie: the networks\' heading choice (docs/model.md, `heading="auto"`) kept the '
        "compensated gyro's heading change, and the careful EKF, fusing the same compensated gyro with a small "
        "variance, integrates it too. Neither can do better than the gyro on heading without an absolute "
        "reference; what the learned correction adds over the EKFs and the prior is translation (the (x, y) "
        "columns). Before the careful EKF fused each sample's rates before integrating them, its pose lagged "
        "by one sample and it lost on heading by a factor of 2 in SE_θ: that was the filter's timing, not "
        "the network.",
    )


def _vs_ekf_section(agg: dict) -> list[str]:
    return ["## Online learning vs the EKFs", ""] + _lines(
        improvement_sentence(agg, "online"),
        "Overall change of the learned methods against each EKF, 100·(method − EKF)/EKF, beside the paper's "
        "(its EKF is much weaker than ours: 0.738 m m-ATE_xy):",
        paper_ratios_table(agg),
        "Every method against the better EKF (per metric), per group:",
        improvements_table(agg),
    )


def _bias_section(agg: dict) -> list[str]:
    if not any(r in agg.get(OVERALL, {}) for r in RAW_OF):
        return []
    return ["## What the bias handling changed", ""] + _lines(
        "Overall means without (raw samples) and with the shared bias handling:", bias_handling_table(agg)
    )


def _paper_section(ctx: dict, agg: dict) -> list[str]:
    L = ", ".join(f"{v:g}" for v in ctx["segment_lengths"])
    out = ["## Our numbers next to the paper's", ""] + _lines(
        "Cells are *ours | paper* (mean ± std); the paper's EKF row is set against our stock-style EKF. The paper's "
        "data are a real Jackal with a T265 in one room; ours are simulated (docs/simulator.md), and the paper does "
        f"not state its segment lengths (ours: {L} m), nor whether its ± is over sequences or over segments: compare "
        "orders of magnitude and rankings, not digits.",
        side_by_side(agg),
    )
    if OVERALL in agg:
        out += ["## Rankings (Overall means, lower is better)", ""]
        out += [f"- {h}: {ranking(agg[OVERALL], k)}" for k, h in zip(METRIC_KEYS, METRIC_HEADERS)] + [""]
    return out


def _drift_section(ctx: dict) -> list[str]:
    if not ctx.get("drift"):
        return []
    return ["## Heading drift (diagnostic)", ""] + _lines(
        "Signed heading drift of each method [mrad/s]: the least-squares slope of θ_est − θ_VIO against time, mean ± "
        "std over sequences. The first row is each test sequence's own gyro bias (mean of wz − VIO yaw rate; "
        "reference only): integrating the raw gyro drifts by exactly that. In the simulator every run draws its own "
        "turn-on gyro bias (docs/simulator.md), so a bias learned on the training stream does not carry over. The "
        "shared estimator can only use a test sequence's standstills: the round (A) and infinite-shaped (B) drives "
        "never stop, so there every gyro-integrating method drifts by the sequence's full bias; the irregular (C) "
        "drives stop and go.",
        drift_table(ctx["drift"]),
    )


def _outage_section(ctx: dict) -> list[str]:
    table, proto = ctx.get("outage"), ctx.get("outage_protocol")
    if not table or not proto:
        return []
    c = proto["config"]
    sess = proto["sessions"]
    if c["profile"] == "recording":
        counts = f"{len(proto['trials'])} starts; trials per duration: " + ", ".join(
            f"{d} s {n}" for d, n in proto["counts"].items()
        )
    else:
        counts = (
            f"{len(proto['trials'])} starts, each an outage of " + ", ".join(f"{d}" for d in proto["counts"]) + " s"
        )
    s_lines = ["| session | seed | profile | duration [s] | valid labels | standstill fused | final bias estimate |"]
    s_lines.append("|---|---|---|---|---|---|---|")
    for x in sess:
        b, seed = x["bias_final"], x["seed"] if x.get("seed") is not None else "–"
        s_lines.append(
            f"| {x['name']} | {seed} | {x['profile']} | {x['duration_s']:.0f} | {100 * x['label_valid']:.1f} % | "
            f"{100 * x['still_fraction']:.1f} % | {1e3 * b['bias']:+.2f} ± {1e3 * b['std']:.2f} mrad/s |".replace(
                "-", "−"
            )
        )
    on = proto.get("online") or []
    online_txt = None
    if on:
        steps = sum(o["steps"] for o in on)
        online_txt = (
            f"Online learning on the sessions' own labelled streams: {steps:,} Adam steps in all "
            f"({steps / len(on):.0f} per session), {proto['seconds'].get('online_learning', 0):.0f} s."
        )
    out = ["## Deployment protocol: VIO outages", ""] + _lines(
        _outage_setup(c, sess, counts),
        _too_short(proto),
        "End-of-outage position error [m] and heading error [rad] against VIO, median / 90th percentile over the "
        "trials:",
        outage_table(table),
        None
        if not proto.get("against_truth")
        else "Diagnostic (simulated sessions only): the same outages against the simulator's true motion since the "
        "outage start, and VIO's own error over the same intervals. VIO drifts too (docs/simulator.md: a position "
        "walk of 5 mm/√m and a yaw walk of 1 mrad/√m driven): its row is what a perfect odometry would score in the "
        "table above, the floor under every method there.",
        None if not proto.get("against_truth") else outage_table(proto["against_truth"]),
        "![outage errors](" + ctx["figures"].get("outage", "outage_errors.png") + ")",
        online_txt,
        "\n".join(s_lines),
    )
    return out


def _outage_setup(c: dict, sess: list[dict], counts: str) -> str:
    """The protocol's paragraph: simulated sessions, or the user's test recordings."""
    trials = (
        "Each start is an independent trial from the VIO pose there, every method's state frozen then (the online "
        "snapshot at that sample, the bias estimate held for the whole outage); errors are against VIO at the end "
        "of each duration. The batch-learned model is the paper protocol's (trained once, not per session)."
    )
    if c["profile"] == "recording":
        return (
            f"The same protocol on the {len(sess)} test recording(s) (the pieces between data holes): each is a "
            "session. While its labels are there, the online learner continues on the recording's labelled stream "
            "through the trainer's code path up to the outage start, starting from the snapshot trained on the "
            "training stream, and the shared bias estimator runs on standstills and the headings of the labels the "
            f"label check takes. Outages ({counts}; the durations share their starts) start at uniformly drawn "
            f"samples after the first {c['warmup_s']:g} s of a recording (numpy default_rng([{c['trial_seed']}, "
            "recording index])); a start with an invalid label at the start or at the end of any duration, or a "
            "lost sample inside the window, is drawn again; a recording runs the durations it can hold. The "
            "recording's labels inside the window are dropped (no method sees one), the label at its end is the "
            "reference. " + trials
        )
    return (
        f"{len(sess)} sessions of {c['session_s']:g} s (profile `{c['profile']}`: random teleoperation with an "
        "operator's 5–30 s pauses, docs/simulator.md; a new power-up each, seeds "
        f"{c['session_seed']}–{c['session_seed'] + len(sess) - 1}). While VIO is healthy the online learner "
        "continues on the session's labelled stream through the trainer's code path, starting from the snapshot "
        "trained on the training stream, and the shared bias estimator runs on standstills and the VIO heading. "
        f"Outages ({counts}: the durations share their starts, a 30 s outage is the first 30 s of the 300 s one) "
        f"start at uniformly drawn samples after the first {c['warmup_s']:g} s (numpy default_rng([{c['trial_seed']}, "
        "session index]); a start with an invalid label at the start or at the end of any duration is drawn again). "
        + trials
    )


def _too_short(proto: dict) -> str | None:
    notes = proto.get("too_short") or []
    if not notes:
        return None
    return (
        "Not run: "
        + "; ".join(
            f"{n['session']} ({n['duration_s']:.0f} s): {', '.join(f'{d} s' for d in n['durations'])} "
            f"({n['why']}: a duration needs the {proto['config']['warmup_s']:g} s warm-up and the whole outage inside "
            "the recording)"
            for n in notes
        )
        + "."
    )


def _figures_section(ctx: dict) -> list[str]:
    fig = ctx["figures"]
    L = ", ".join(f"{v:g}" for v in ctx["segment_lengths"])
    cut = ", ".join(METHODS.get(m, m) for m in ctx["cut"])
    out = ["## Figures", ""] + _lines(
        f"**Trajectories** on {ctx['figure_sequence']} (paper Fig. 5): every method integrated open-loop from the "
        "first VIO pose." + (f" Axes are cut at the VIO extent ± 1.5 m; {cut} leave(s) that area." if cut else ""),
        f"![trajectories]({fig['trajectories']})",
        "**Absolute position and orientation error over time** on the same sequence (paper Fig. 6).",
        f"![errors]({fig['errors']})",
    )
    if "histograms" in fig:
        out += _lines(
            f"**Histograms of the Segment Errors of test B** (paper Fig. 4): every start of every B sequence, "
            f"lengths {L} m pooled; position left, orientation right.",
            f"![histograms]({fig['histograms']})",
        )
    if "learning_curve" in fig:
        out += _curve_section(ctx)
    return out


def _curve_section(ctx: dict) -> list[str]:
    out = _lines(
        f"**Learning curve**: the online learner's snapshot every {ctx['curve_every']:,} training samples, "
        f"evaluated (same protocol and metrics) on a fixed subset of the test set, the first sequence of each "
        f"group ({', '.join(ctx['curve_subset'])}); horizontal lines are the methods trained once, on the same "
        "subset.",
        f"![learning curve]({ctx['figures']['learning_curve']})",
    )
    for m, c in ctx["curves"].items():
        if not c:
            continue
        rows = ["| samples seen | " + " | ".join(METRIC_HEADERS) + " |", "|---|" + "---|" * len(METRIC_HEADERS)]
        picks = c if len(c) <= 12 else [c[i] for i in np.unique(np.linspace(0, len(c) - 1, 12).round().astype(int))]
        rows += [f"| {n:,} | " + " | ".join(_f(v[k]) for k in METRIC_KEYS) + " |" for n, v in picks]
        out += _lines(f"{METHODS.get(m, m)} on the curve subset:", "\n".join(rows))
    refs = ctx.get("curve_references") or {}
    if refs:
        out += _lines(
            "Reference methods on the same subset: "
            + "; ".join(f"{METHODS.get(m, m)} " + ", ".join(_f(v[k]) for k in METRIC_KEYS) for m, v in refs.items())
            + " (m-ATE_xy, m-ATE_θ, SE_xy, SE_θ)."
        )
    return out


def _method_lines(ctx: dict) -> list[str]:
    """One bullet per method as run."""
    fitted, out = ctx["fitted"], []
    for key, f in fitted.items():
        if key not in METHODS:
            continue
        name = METHODS[key]
        if key == "wheel":
            out.append(
                f"- **{name}**: common/odometry/kinematics.wheel_deltas with the stock effective track "
                f"{f['track_eff']:.5f} m (robot description {f.get('robot', 'jackal')}), exact arcs."
            )
        elif "noise" in f:
            noise = ", ".join(f"{k} {v:.3g}" for k, v in f["noise"].items() if v is not None)
            off = [k for k, v in f["noise"].items() if v is None]
            bias = (
                "samples compensated by the shared estimator (no constant bias)"
                if f["inputs"] == "bias_compensated"
                else f"raw samples, constant gyro bias {f['gyro_bias']:.5f} rad/s measured on the training stream"
            )
            out.append(
                f"- **{name}** (common/odometry/ekf.py, planar robot_localization-style filter; {bias}): noise "
                f"tuned by `tune_ekf` on the training stream only ({f['n_windows']} windows of {f['segment_s']:g} s, "
                f"score = {f['score']}: default {_f(f['default_score'], 4)} → tuned {_f(f['best_score'], 4)}); {noise}"
                + (f"; not fused: {', '.join(off)}" if off else "")
                + f". Tuning took {f.get('seconds', 0):.0f} s."
            )
        elif "prior" in f and "arch" not in f:
            gyro = "the compensated gyro" if f.get("inputs") == "bias_compensated" else "the raw gyro"
            out.append(
                f"- **{name}**: common/learning/prior.py's gyro-wheel prior (wheel translation along an arc whose "
                f"heading change is {gyro} wz·dt), integrated without any network: what the networks start from."
            )
        elif "steps" in f and "pairs_seen" in f:
            out.append(
                f"- **{name}**: common/learning/online.OnlineLearner (the trainer service's loop), prior "
                f"`{f['arch']['prior']}`, heading `{f['arch'].get('heading', 'learned')}`{_heading_choice(f)}, "
                f"inputs `{f['arch'].get('inputs', 'raw')}`, lr {f['lr']:g}, batch {f['batch_size']}, normalisation "
                f"fitted on the first {f['warmup']} pairs; one pass in recording order over {f['samples_seen']:,} "
                f"samples = {f['pairs_seen']:,} labelled windows → {f['steps']:,} Adam steps "
                f"({f['pairs_unused']} pairs left waiting for a batch), {f['seconds']:.0f} s of training "
                f"({f['ms_per_step']:.1f} ms per step incl. "
                f"sample handling); mean loss of the last 100 steps {_f(f['final_loss_mean_last_100'])} (standardised "
                "MAE over the corrected components). The final snapshot is evaluated through WeightSnapshot → "
                "Predictor (ONNX Runtime, the inference service's backend)."
            )
        elif "history" in f:
            arch = f["arch"]
            desc = (
                "the paper's network (ModelConfig())"
                if arch["arch"] == "remnet2d"
                else f"MLP {arch['layers']} × {arch['hidden']} on the flattened window (ModelConfig(arch='ffnn'))"
            )
            hist = "; ".join(f"{h['epoch']}: {h['train_loss']:.4f} / {h['val_loss']:.4f}" for h in f["history"])
            out.append(
                f"- **{name}**: {desc}, prior `{arch['prior']}`, inputs `{arch.get('inputs', 'raw')}`, heading "
                f"`{arch.get('heading', 'learned')}`{_heading_choice(f)}; "
                f"{f['n_train']:,} training / {f['n_val']:,} validation pairs (contiguous 80/20 split in time, the "
                f"training part shuffled every epoch); Adam lr {f['lr']:g}, batch {f['batch_size']}, MAE; at most "
                f"{f['max_epochs']} epochs, early stopping with patience {f['patience']} on the validation loss, best "
                f"weights restored: {f['epochs_run']} epoch(s) run, best epoch {f['best_epoch']}, "
                f"{f['seconds']:.0f} s. "
                f"Epoch: train / validation loss (standardised MAE over the corrected components): {hist}."
            )
    return out


def _heading_choice(f: dict) -> str:
    """What a method's heading "auto" chose, and on what (the HeadingChoice status it reported)."""
    h = f.get("heading")
    if not h:
        return ""
    if not h.get("blocks"):
        return f" (chose `{h['choice']}`: too few labels for one {h['block_s'] * 0.04:.0f} s block)"
    return (
        f" (chose `{h['choice']}` over {h['blocks']} blocks of {h['block_s'] * 0.04:.0f} s: accumulated heading "
        f"error {1e3 * h['error_gyro']:.1f} mrad with the gyro's, {1e3 * h['error_learned']:.1f} mrad corrected)"
    )


def _methods_section(ctx: dict) -> list[str]:
    return ["## The methods as run", ""] + _method_lines(ctx) + [""]


def _evo_section(ctx: dict) -> list[str]:
    ev = ctx["evo"]
    L = ", ".join(f"{v:g}" for v in ctx["segment_lengths"])
    if not ev.get("available"):
        return ["## evo cross-check of this report", ""] + _lines(
            "Skipped: evo is not installed (`pip install -e .[test]`) or the TUM export was disabled."
        )
    rows = ["| method | SE_xy ours | evo RPE | SE_θ ours | evo RPE |", "|---|---|---|---|---|"]
    rows += [
        f"| {METHODS.get(m, m)} | {_f(r['se_xy'], 4)} | {_f(r['evo_se_xy'], 4)} | {_f(r['se_th'], 4)} | "
        f"{_f(r['evo_se_th'], 4)} |"
        for m, r in ev["rpe"].items()
    ]
    return ["## evo cross-check of this report", ""] + _lines(
        f"The exported TUM files were read back with evo and compared with our metrics. evo APE "
        f"(translation_part / rotation_angle_rad, mean, no alignment) vs our m-ATE on "
        f"{', '.join(ev.get('ape_sequences', ['every sequence']))}, for "
        f"{', '.join(METHODS.get(m, m) for m in ev.get('ape_methods', []))} (one metric code for every row): "
        f"largest absolute difference {ev['ape_max_abs_diff_xy']:.1e} m and "
        f"{ev['ape_max_abs_diff_th']:.1e} rad (rounding of the TUM text).",
        f"evo RPE (delta {L} m, all pairs, pairs from the reference, rel_delta_tol 0.1, averaged over the "
        f"lengths) vs our Segment Error on {ev['rpe_sequence']}; the two differ by the segment-end rule "
        "(docs/evaluation.md):",
        "\n".join(rows),
    )


def _tests_section(ctx: dict) -> list[str]:
    rows = [
        "| sequence | test | profile | seed | duration [s] | samples | VIO path length [m] | valid labels |",
        "|---|---|---|---|---|---|---|---|",
    ]
    rows += [
        f"| {t['name']} | {t['type']} | {t.get('profile') or '-'} | {t.get('seed') or '-'} | {t['duration']:.0f} | "
        f"{t['samples']:,} | {t['path_length']:.1f} | {100 * t['label_valid']:.1f} % |"
        for t in ctx["tests"]
    ]
    holes = ctx.get("holes") or []
    split = None
    if holes:
        split = (
            f"Split at {len(holes)} data hole(s) longer than the bridge gap ({ctx.get('bridge_gap', 0.5):g} s, "
            "common/odometry/fused.FusedConfig.bridge_gap; shorter gaps are bridged at each step's velocity, as "
            "the live inference service does): "
            + "; ".join(
                f"{h['sequence']} at {h['at_s']:.2f} s ("
                + ("a restarted stream" if h["restarted"] else f"{h['gap_s']:.2f} s lost")
                + ")"
                for h in holes
            )
            + ". No method integrates across one: every piece is a sequence of its own, integrated from its own "
            "first valid label"
            + (
                f" ({ctx['pieces_dropped']} piece(s) too short or unlabelled left out)"
                if ctx.get("pieces_dropped")
                else ""
            )
            + "."
        )
    return ["## Test sequences", ""] + _lines("\n".join(rows), split)


def _timings_section(ctx: dict) -> list[str]:
    return ["## Timings and files", ""] + _lines(
        "Seconds: " + ", ".join(f"{k} {v:.0f}" for k, v in ctx["timings"].items()) + ".",
        "- `per_sequence.csv`: every metric of every method on every sequence; `results.json`: everything above "
        "(configuration, fitted parameters, learning curves, aggregates; `outage`: the outage table, "
        "`outage_protocol`: its settings, sessions and every trial).\n"
        "- `traj/<sequence>/<method>.tum` and `traj/<sequence>/vio.tum`: trajectories in TUM format "
        "(timestamp x y z qx qy qz qw; z = 0, yaw quaternion; timestamps in s from the sequence start), e.g. "
        "`evo_ape tum traj/S/vio.tum traj/S/online.tum` and `evo_rpe tum traj/S/vio.tum traj/S/online.tum "
        "--delta 1 --delta_unit m --all_pairs --pairs_from_reference`. With `data/`, they are not committed "
        "(`.gitignore`): rerun the command to get them.",
    )


def render_markdown(ctx: dict, agg: dict[str, dict[str, dict]]) -> str:
    """report.md: the sections in order."""
    sections = [
        _header(ctx),
        _knowledge_section(ctx),
        _table1_section(agg),
        _goals_section(ctx, agg),
        _vs_ekf_section(agg),
        _bias_section(agg),
        _paper_section(ctx, agg),
        _drift_section(ctx),
        _outage_section(ctx),
        _figures_section(ctx),
        _methods_section(ctx),
        _evo_section(ctx),
        _tests_section(ctx),
        _timings_section(ctx),
    ]
    return "\n".join(line for sec in sections for line in sec)

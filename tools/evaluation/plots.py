"""The report's figures (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import textwrap  # noqa: E402

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import NullFormatter  # noqa: E402

from odomlearn.tools.evaluation.methods import METHODS  # noqa: E402

COLORS = {
    "vio": "black",
    "ekf": "tab:red",
    "ekf_stock": "tab:brown",
    "online": "tab:blue",
    "batch": "tab:green",
    "ffnn": "tab:orange",
    "wheel": "tab:gray",
    "prior": "tab:purple",
    "ekf_stock_raw": "tab:pink",
    "online_raw": "tab:cyan",
    "prior_raw": "tab:olive",
    "batch_raw": "lime",
    "ffnn_raw": "gold",
    "online_noprior": "teal",
}
STYLES = {"wheel": ":", "prior": "--", "ekf_stock": "--"}
STYLES |= {m: "-." for m in ("ekf_stock_raw", "online_raw", "prior_raw", "batch_raw", "ffnn_raw", "online_noprior")}


def _label(m: str) -> str:
    return "VIO (reference)" if m == "vio" else METHODS.get(m, m)


def _style(m: str) -> dict:
    return {"color": COLORS.get(m), "linestyle": STYLES.get(m, "-"), "linewidth": 2.0 if m == "vio" else 1.3}


def _title(text: str, width: int = 110) -> str:
    return "\n".join(textwrap.wrap(text, width))


def off_scale(means: dict[str, float], factor: float = 4.0) -> set[str]:
    """Methods whose mean error exceeds `factor` × the median of all methods' means: drawn, but the
    axis is scaled to the others (and the figure says so)."""
    vals = [v for v in means.values() if np.isfinite(v)]
    if len(vals) < 3:
        return set()
    med = float(np.median(vals))
    return {m for m, v in means.items() if np.isfinite(v) and v > factor * med}


def trajectories(
    path: str, title: str, gt: np.ndarray, ests: dict[str, np.ndarray], clip_margin: float = 1.5
) -> list[str]:
    """Fig. 5: x–y paths of every method and VIO. Axes span the VIO path ± clip_margin metres;
    returns the methods that leave that area (drawn, but cut at the border)."""
    fig, ax = plt.subplots(figsize=(7.5, 6.5))
    ax.plot(gt[:, 0], gt[:, 1], label=_label("vio"), **_style("vio"))
    ax.plot(gt[0, 0], gt[0, 1], "ko", markersize=5)
    lo, hi = gt[:, :2].min(0) - clip_margin, gt[:, :2].max(0) + clip_margin
    outside = []
    for m, e in ests.items():
        ax.plot(e[:, 0], e[:, 1], label=_label(m), **_style(m))
        if np.any(e[:, :2] < lo) or np.any(e[:, :2] > hi):
            outside.append(m)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    note = f" (cut at VIO ± {clip_margin} m: {', '.join(METHODS.get(m, m) for m in outside)})" if outside else ""
    ax.set_title(_title(title + note, 80), fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return outside


def errors_over_time(path: str, title: str, t: np.ndarray, errors: dict[str, np.ndarray]) -> None:
    """Fig. 6: absolute position and orientation error against time. errors[m]: (N, 2) from
    common/odometry/metrics.absolute_errors."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6))
    cut_all = set()
    for j, ax in enumerate(axes):
        cut = off_scale({m: float(e[:, j].mean()) for m, e in errors.items()})
        cut_all |= cut
        for m, e in errors.items():
            ax.plot(t, e[:, j], label=_label(m) + (" (off scale)" if m in cut else ""), **_style(m))
        if cut:
            top = max(float(e[:, j].max()) for m, e in errors.items() if m not in cut)
            ax.set_ylim(0, 1.15 * top)
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("absolute position error [m]")
    axes[1].set_ylabel("absolute orientation error [rad]")
    axes[1].legend(fontsize=8, loc="upper left")
    if cut_all:
        title += (
            "; y axes scaled to the other methods: "
            + ", ".join(METHODS.get(m, m) for m in sorted(cut_all))
            + " off scale"
        )
    fig.suptitle(_title(title), fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def se_histograms(path: str, title: str, seg: dict[str, np.ndarray]) -> None:
    """Fig. 4: histograms of the segment errors (position, orientation); seg[m]: (M, 2) rows of
    every segment of every sequence and length of the group."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6))
    for j, (ax, unit) in enumerate(zip(axes, ("SE_(x,y) [m]", "SE_θ [rad]"))):
        seg_j = {m: e[:, j] for m, e in seg.items() if len(e)}
        if not seg_j:
            continue
        cut = off_scale({m: float(v.mean()) for m, v in seg_j.items()})
        vals = [v for m, v in seg_j.items() if m not in cut]
        hi = float(np.percentile(np.concatenate(vals), 99.5))
        bins = np.linspace(0.0, hi if hi > 0 else 1.0, 40)
        for m, v in seg_j.items():
            ax.hist(
                np.clip(v, 0, bins[-1]),
                bins=bins,
                histtype="step",
                density=True,
                label=f"{_label(m)} (mean {v.mean():.3f})" + (", mostly in the last bin" if m in cut else ""),
                color=COLORS.get(m),
                linestyle=STYLES.get(m, "-"),
                linewidth=1.4,
            )
        ax.set_xlabel(unit + " (last bin: everything beyond)")
        ax.set_ylabel("density")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(_title(title), fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def learning_curves(
    path: str, title: str, curves: dict[str, list[tuple[int, dict]]], references: dict[str, dict]
) -> None:
    """Evaluation error on the curve subset against training samples seen; references are
    horizontal lines (methods evaluated once on the same subset)."""
    keys = (
        ("mate_xy", "m-ATE_(x,y) [m]"),
        ("mate_th", "m-ATE_θ [rad]"),
        ("se_xy", "SE_(x,y) [m]"),
        ("se_th", "SE_θ [rad]"),
    )
    fig, axes = plt.subplots(2, 2, figsize=(12, 8))
    for ax, (k, lab) in zip(axes.ravel(), keys):
        for m, c in curves.items():
            if c:
                ax.plot([p[0] for p in c], [p[1][k] for p in c], marker=".", label=_label(m), **_style(m))
        for m, v in references.items():
            ax.axhline(
                v[k],
                label=f"{_label(m)} (fixed)",
                color=COLORS.get(m),
                linestyle=STYLES.get(m, "--"),
                linewidth=1.0,
                alpha=0.8,
            )
        ax.set_xlabel("training samples seen")
        ax.set_ylabel(lab)
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(_title(title), fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def outage_errors(path: str, title: str, curves: dict[str, np.ndarray], durations: list[int]) -> None:
    """Error against time since the outage began, from the trials' open-loop runs: median (solid) and
    90th percentile (dotted) over the trials, markers at the reported durations; position left,
    heading right, log-log. curves[m]: (trials, seconds, 2), row k = error after k + 1 s."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    for ax, j, unit in ((axes[0], 0, "position error [m]"), (axes[1], 1, "heading error [rad]")):
        for m, c in curves.items():
            t = np.arange(1, c.shape[1] + 1)
            med = np.nanmedian(c[..., j], axis=0)
            p90 = np.nanpercentile(c[..., j], 90, axis=0)
            st = _style(m)
            ax.plot(t, med, label=f"{_label(m)}", **st)
            ax.plot(t, p90, color=st["color"], linestyle=":", linewidth=0.9, alpha=0.8)
            at = [d - 1 for d in durations if d <= c.shape[1]]
            ax.plot(t[at], med[at], "o", color=st["color"], markersize=4)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(durations)
        ax.set_xticklabels([f"{d:g}" for d in durations])
        ax.xaxis.set_minor_formatter(NullFormatter())  # a short axis (recordings: 30 s only) labels its minor ticks
        ax.set_xlim(5, max(durations) * 1.05)
        ax.set_xlabel("time since the outage began [s]")
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=7, loc="upper left")
    fig.suptitle(_title(title + "; solid: median over the trials, dotted: 90th percentile"), fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)

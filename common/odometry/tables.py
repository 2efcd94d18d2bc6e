"""MetricsReports as text for people: the table the metrics service logs and the demo prints."""

from __future__ import annotations

from odomlearn.common.wire.keys import ODOM_NAMES
from odomlearn.common.wire.messages import MetricsReport


def format_table(rep: MetricsReport) -> str:
    """A compact table of one report (the demo prints the same)."""
    f = lambda v, p=3: "   n/a" if v is None else f"{v:6.{p}f}"  # noqa: E731
    lines = [
        f"rolling SE over the last {rep.window_s:g} s (segments {', '.join(f'{L:g}' for L in rep.segment_lengths)} m), "
        f"m-ATE since start; model v{rep.model_version}",
        f"{'source':<10} {'SE_xy[m]':>9} {'SE_th[rad]':>10} {'mATE_xy[m]':>10} {'mATE_th[rad]':>12} "
        f"{'segments':>8} {'poses':>7}",
    ]
    for src, m in rep.sources.items():
        lines.append(
            f"{ODOM_NAMES[src]:<10} {f(m.se_xy):>9} {f(m.se_theta):>10} {f(m.mate_xy):>10} "
            f"{f(m.mate_theta):>12} {m.n_segments:>8} {m.n_total:>7}"
        )
    return "\n".join(lines)


#: χ² quantile of 3 degrees of freedom at 95 %: an (x, y, θ) error inside the 95 % ellipsoid has a
#: normalised error squared (NEES) below this.
CHI2_3_95 = 7.815


def format_outages(rep: MetricsReport) -> str:
    """Time in outage and one line per listed outage: every source's error at its end."""
    lines = [
        f"time in outage {rep.outage_s:.1f} s ({rep.n_outages} outages); "
        f"outages of at least {rep.outage_min_s:g} s, error at their end, each source dead-reckoned from the last "
        "VIO pose before it (xy [m] / θ [rad]):"
    ]
    order = [s for s in ("fused", "ekf", "wheel", "model") if s in rep.sources]
    for i, o in enumerate(rep.outages, start=1):
        parts = []
        for src in order:
            e = o.errors.get(src)
            if e is not None:
                parts.append(f"{ODOM_NAMES[src]} {e.xy:.3f}/{e.theta:.3f}")
        fe = o.errors.get("fused")
        inside = ""
        if fe is not None and fe.nees is not None:
            inside = (
                f"; fused {'inside' if fe.nees <= CHI2_3_95 else 'OUTSIDE'} its 95 % ellipsoid (NEES {fe.nees:.1f})"
            )
        lines.append(f"  outage {i}: {o.duration_s:6.1f} s, {o.distance_m:5.1f} m driven: " + ", ".join(parts) + inside)
    if not rep.outages:
        lines.append("  none")
    return "\n".join(lines)


def verdict(rep: MetricsReport) -> str:
    m, w, e = (rep.sources[s] for s in ("model", "wheel", "ekf"))
    lines = []
    for name, ref in (("raw wheel odometry", w), ("the EKF", e)):
        parts = []
        for label, a, b in (
            ("SE_xy", m.se_xy, ref.se_xy),
            ("SE_θ", m.se_theta, ref.se_theta),
            ("m-ATE_xy", m.mate_xy, ref.mate_xy),
            ("m-ATE_θ", m.mate_theta, ref.mate_theta),
        ):
            if a is None or b is None or b == 0:
                parts.append(f"{label} n/a")
            else:
                parts.append(f"{label} {100 * (a - b) / b:+.1f}%")
        lines.append(f"corrected vs {name}: " + ", ".join(parts))
    return "\n".join(lines)

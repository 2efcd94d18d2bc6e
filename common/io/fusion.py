"""Asynchronous sensor streams → FusedSamples on the regular 25 Hz grid (the rules of docs/bags.md).

Real recordings are not the simulator: the IMU runs at 50–400 Hz, wheel encoders at 10–100 Hz and a
tracking camera at 2–200 Hz, each with its own clock jitter, drop-outs, duplicated and reordered
messages. The model was built for 25 Hz samples in which every channel describes the same 40 ms
interval (common/wire/channels.DT), so everything is resampled onto one grid:

- Grid: t_n = n · 40 ms in absolute sensor time (header stamps, ns since the epoch), from the first
  grid time at which both the IMU and the wheels have data to the last such time. Aligning to
  absolute multiples of 40 ms makes the grid independent of where a recording was cut.
- IMU: the average over (t − 40 ms, t]. Each measurement stands for the median IMU period before
  its stamp, so the average is time-weighted: for a regular stream it is the plain mean of the
  samples in the interval; with stamp jitter, or a rate that does not divide 40 ms, a measurement
  near an interval edge is shared between the two intervals by time instead of flipping between
  them. An IMU slower than the grid (median period > 40 ms, e.g. 15 or 20 Hz) is interpolated
  instead: the interval mean of the piecewise-linear signal through its measurements. So is an
  interval of a fast IMU that holds no stamp (a lost message). Only neighbours more than
  ``imu_gap_s`` apart are a gap (the sample is skipped).
- Wheels: velocities interpolated linearly at t between the two neighbouring messages. Neighbours
  more than ``wheel_gap_s`` apart (or no neighbour on one side) are a gap.
- A sample with an IMU or wheel gap is skipped, never invented: its grid index (the seq number)
  is simply missing, which downstream windows already handle.
- Labels: (x, y) interpolated linearly, yaw along the shorter arc, when the neighbouring label
  messages are at most ``label_gap_s`` apart; otherwise the label is invalid (label_valid false),
  never bridged. Labels are expressed relative to the first valid fused label (odom = start pose).
- Every stream is sorted by stamp first; exact duplicates (same stamp, same values) are dropped,
  a second message with the same stamp but other values is dropped as a conflict, non-finite values
  are dropped; all of it is counted in the summary with every gap.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from odomlearn.common.odometry import se2
from odomlearn.common.wire.channels import DT, N_CHANNELS
from odomlearn.common.wire.messages import FusedSample

log = logging.getLogger(__name__)
GRID_NS = int(round(DT * 1e9))  # 40 ms
Row = tuple[float, np.ndarray, se2.Pose | None]  # (t [s], u[8], label | None): what the bridge publishes


class FusionError(ValueError):
    """The streams cannot be fused at all (empty, or no overlap): a one-line reason."""


@dataclass(frozen=True)
class FusionConfig:
    label_gap_s: float = 0.2  # labels further apart than this are not interpolated across
    wheel_gap_s: float = 0.2  # wheel messages further apart than this: the samples between are skipped
    imu_gap_s: float = 0.1  # IMU messages further apart than this: the samples between are skipped
    imu_hold_s: float = DT  # an IMU measurement stands for at most this long before its stamp

    def __post_init__(self) -> None:
        for name in ("label_gap_s", "wheel_gap_s", "imu_gap_s", "imu_hold_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")


@dataclass
class Streams:
    """Raw streams in the base frame, stamps in ns (any order, duplicates allowed: fuse() cleans)."""

    imu_t: np.ndarray  # (K,) int64
    imu: np.ndarray  # (K, 6) ax, ay, az [m/s²], wx, wy, wz [rad/s]
    wheel_t: np.ndarray  # (L,) int64
    wheel: np.ndarray  # (L, 2) v_l, v_r [m/s]
    label_t: np.ndarray | None = None  # (P,) int64
    label: np.ndarray | None = None  # (P, 3) x, y, yaw of the label sensor's base pose, any fixed frame


@dataclass
class StreamStats:
    name: str
    received: int = 0
    kept: int = 0
    out_of_order: int = 0  # stamp older than an earlier message's (sorted back into place)
    duplicates: int = 0  # exact duplicates dropped
    conflicts: int = 0  # same stamp, different values: later ones dropped
    non_finite: int = 0  # NaN/inf values dropped
    median_period_s: float | None = None
    max_gap_s: float | None = None
    first_ns: int | None = None
    last_ns: int | None = None

    def line(self) -> str:
        if not self.kept:
            return f"{self.name}: {self.received} received, none usable"
        rate = 1.0 / self.median_period_s if self.median_period_s else float("nan")
        extra = [
            f"{k.replace('_', '-')} {v}"
            for k, v in (
                ("out_of_order", self.out_of_order),
                ("duplicates", self.duplicates),
                ("conflicts", self.conflicts),
                ("non_finite", self.non_finite),
            )
            if v
        ]
        return (
            f"{self.name}: {self.kept}/{self.received} messages, {rate:.1f} Hz median, "
            f"longest gap {self.max_gap_s:.3f} s" + (", " + ", ".join(extra) if extra else "")
        )


@dataclass(frozen=True)
class Gap:
    kind: str  # "imu" or "wheel" (samples skipped) or "label" (labels invalid)
    start_ns: int  # first affected grid time
    end_ns: int  # last affected grid time
    n: int  # affected grid samples

    @property
    def duration_s(self) -> float:
        return self.n * DT


@dataclass
class FusionSummary:
    grid_start_ns: int = 0
    n_grid: int = 0
    n_published: int = 0
    n_label_valid: int = 0
    skipped: dict[str, int] = field(default_factory=dict)  # reason → samples ("imu", "wheel", "imu+wheel")
    streams: dict[str, StreamStats] = field(default_factory=dict)
    gaps: list[Gap] = field(default_factory=list)

    def lines(self, max_gaps: int = 20) -> list[str]:
        out = [
            f"grid: {self.n_grid} samples at 25 Hz ({self.n_grid * DT:.1f} s), "
            f"{self.n_published} published, {self.n_grid - self.n_published} skipped"
            + (f" ({', '.join(f'{k} gap: {v}' for k, v in sorted(self.skipped.items()))})" if self.skipped else "")
            + f", {self.n_label_valid} with a valid label"
        ]
        out += [s.line() for s in self.streams.values()]
        for g in self.gaps[:max_gaps]:
            t0 = (g.start_ns - self.grid_start_ns) * 1e-9
            what = "labels invalid" if g.kind == "label" else "samples skipped"
            out.append(f"{g.kind} gap: {what} from t={t0:.2f} s for {g.n} samples ({g.duration_s:.2f} s)")
        if len(self.gaps) > max_gaps:
            out.append(f"... and {len(self.gaps) - max_gaps} more gaps")
        return out

    def as_dict(self) -> dict[str, str]:
        """Flat strings, for the MCAP metadata record."""
        d = {
            "grid_start_ns": str(self.grid_start_ns),
            "n_grid": str(self.n_grid),
            "n_published": str(self.n_published),
            "n_label_valid": str(self.n_label_valid),
            "skipped": ",".join(f"{k}:{v}" for k, v in sorted(self.skipped.items())),
            "gaps": str(len(self.gaps)),
        }
        for s in self.streams.values():
            d[f"stream_{s.name}"] = s.line()
        return d


@dataclass
class Fused:
    """The published samples of a fused recording (only those not skipped)."""

    stamp_ns: np.ndarray  # (N,) int64, grid times
    seq: np.ndarray  # (N,) int64, grid index (0 = first grid time): skipped samples leave gaps
    u: np.ndarray  # (N, 8) CHANNELS order
    label: np.ndarray  # (N, 3) relative to the first valid label; rows with valid False hold 0
    valid: np.ndarray  # (N,) bool
    summary: FusionSummary
    label_origin: np.ndarray | None = None  # the label pose (in the label's own frame) labels are relative to

    def __len__(self) -> int:
        return len(self.seq)

    def rows(self) -> Iterator[tuple[int, Row]]:
        """(seq, (t [s] since grid start, u, label | None)) for the bridge."""
        for i in range(len(self.seq)):
            lab = se2.as_tuple(self.label[i]) if self.valid[i] else None
            yield int(self.seq[i]), (float(self.seq[i]) * DT, self.u[i], lab)

    def samples(self, robot: str = "jackal", stream: int = 0) -> Iterator[FusedSample]:
        for i in range(len(self.seq)):
            lab = tuple(self.label[i]) if self.valid[i] else None
            yield FusedSample.from_row(robot, stream, int(self.seq[i]), int(self.stamp_ns[i]), self.u[i], lab)


# ----------------------------------------------------------------------------------------------


def clean(t: np.ndarray, values: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray, StreamStats]:
    """Sorted by stamp, without duplicates, conflicts or non-finite rows; with the counts."""
    t = np.asarray(t, dtype=np.int64).reshape(-1)
    values = np.asarray(values, dtype=np.float64)
    values = (
        values.reshape(len(t), -1) if values.size else values.reshape(0, values.shape[-1] if values.ndim > 1 else 1)
    )
    st = StreamStats(name, received=len(t))
    if len(t) == 0:
        return t, values, st
    if len(t) > 1:
        st.out_of_order = int(np.sum(t[1:] < np.maximum.accumulate(t)[:-1]))
    finite = np.isfinite(values).all(axis=1)
    st.non_finite = int(np.sum(~finite))
    t, values = t[finite], values[finite]
    order = np.argsort(t, kind="stable")  # stable: of equal stamps, the first received stays first
    t, values = t[order], values[order]
    if len(t) > 1:
        same = np.concatenate([[False], t[1:] == t[:-1]])
        # Compare each repeated stamp with the first message of its stamp group.
        first_of_group = np.maximum.accumulate(np.where(~same, np.arange(len(t)), 0))
        equal = np.all(values == values[first_of_group], axis=1)
        st.duplicates = int(np.sum(same & equal))
        st.conflicts = int(np.sum(same & ~equal))
        t, values = t[~same], values[~same]
    st.kept = len(t)
    if len(t):
        st.first_ns, st.last_ns = int(t[0]), int(t[-1])
    if len(t) > 1:
        d = np.diff(t) * 1e-9
        st.median_period_s, st.max_gap_s = float(np.median(d)), float(d.max())
    return t, values, st


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index ranges where mask is True."""
    if not mask.any():
        return []
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def _imu_average(
    t_ns: np.ndarray, vals: np.ndarray, grid_ns: np.ndarray, origin: int, hold_s: float, period_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Mean over (t − DT, t] where each measurement stands for (stamp − P, stamp], P the median
    period (at most hold_s); and which grid intervals hold at least one IMU stamp.

    A fixed P, not the time since the previous stamp: IMUs sample regularly and it is their stamps
    that jitter, so a measurement stamped 0.2 ms after an interval edge mostly belongs before it.
    On the simulator with 0.2 ms stamp jitter this is ~20× closer to the true interval mean than
    the plain mean of the samples stamped inside, and 2× closer than weights from stamp differences.
    """
    n = len(grid_ns)
    # Presence counts in integer ns: a stamp exactly on an interval edge belongs to the earlier one.
    n_in = np.searchsorted(t_ns, grid_ns, "right") - np.searchsorted(t_ns, grid_ns - GRID_NS, "right")
    P = min(period_s, hold_s)
    k = -(-(t_ns - origin) // GRID_NS)  # grid index whose interval (g_k − DT, g_k] holds the stamp
    t = (t_ns - origin) * 1e-9
    edge = (k - 1) * DT
    s = t - P
    w_in = t - np.maximum(s, edge)  # part of (s, t] inside interval k
    w_prev = np.maximum(0.0, edge - s)  # part spilling into interval k − 1 (P ≤ DT: never further)
    idx = np.concatenate([k, k - 1])
    w = np.concatenate([w_in, w_prev])
    ok = (idx >= 0) & (idx < n) & (w > 0)
    idx, w = idx[ok], w[ok]
    v = np.concatenate([vals, vals])[ok]
    covered = np.bincount(idx, weights=w, minlength=n)
    integ = np.stack([np.bincount(idx, weights=w * v[:, j], minlength=n) for j in range(vals.shape[1])], axis=1)
    good = (n_in > 0) & (covered > 1e-12)
    avg = np.zeros((n, vals.shape[1]))
    avg[good] = integ[good] / covered[good, None]
    return avg, good


def _interval_means(
    t_ns: np.ndarray, vals: np.ndarray, grid_ns: np.ndarray, max_gap_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Mean over (t − DT, t] of the piecewise-linear signal through the measurements (for IMUs
    slower than the grid, and for an interval that lost its messages); valid where measurements
    bracket the whole interval and no two consecutive ones it uses are more than max_gap_s apart."""
    n, m = len(t_ns), len(grid_ns)
    out = np.zeros((m, vals.shape[1]))
    if n < 2:
        return out, np.zeros(m, dtype=bool)
    base = int(t_ns[0])
    s = (t_ns - base) * 1e-9
    dt = np.diff(s)
    slope = np.diff(vals, axis=0) / dt[:, None]
    cum = np.concatenate([np.zeros((1, vals.shape[1])), np.cumsum(0.5 * (vals[:-1] + vals[1:]) * dt[:, None], axis=0)])
    bad = np.concatenate([[0], np.cumsum(dt > max_gap_s)])  # segments too long to interpolate across

    def integral(tau_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i = np.clip(np.searchsorted(t_ns, tau_ns, "right") - 1, 0, n - 2)
        h = (tau_ns - base) * 1e-9 - s[i]
        return cum[i] + vals[i] * h[:, None] + 0.5 * slope[i] * (h * h)[:, None], i

    a, b = grid_ns - GRID_NS, grid_ns
    fa, ia = integral(a)
    fb, ib = integral(b)
    out = (fb - fa) / DT
    # b may sit exactly on the last stamp (segment n − 2 ends there): inclusive bounds.
    ok = (a >= t_ns[0]) & (b <= t_ns[-1]) & (bad[ib + 1] - bad[ia] == 0)
    out[~ok] = 0.0
    return out, ok


def _imu_resample(
    t_ns: np.ndarray, vals: np.ndarray, grid_ns: np.ndarray, origin: int, config: FusionConfig, period_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """The IMU rule: interval averages for an IMU at least as fast as the grid (an interval that lost
    its messages interpolated), interval means of the interpolated signal for a slower one."""
    if _slow(period_s):
        return _interval_means(t_ns, vals, grid_ns, config.imu_gap_s)
    avg, ok = _imu_average(t_ns, vals, grid_ns, origin, config.imu_hold_s, period_s)
    if not ok.all():
        fill, fill_ok = _interval_means(t_ns, vals, grid_ns, config.imu_gap_s)
        hole = ~ok & fill_ok
        avg[hole] = fill[hole]
        ok = ok | hole
    return avg, ok


def _interp_bracketed(
    t_ns: np.ndarray, vals: np.ndarray, grid_ns: np.ndarray, max_gap_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation at grid times between neighbours at most max_gap_s apart."""
    n = len(t_ns)
    out = np.zeros((len(grid_ns), vals.shape[1]))
    if n == 0:
        return out, np.zeros(len(grid_ns), dtype=bool)
    b = np.searchsorted(t_ns, grid_ns, "left")  # first message at or after t
    exact = (b < n) & (t_ns[np.minimum(b, n - 1)] == grid_ns)
    a = b - 1
    inside = (a >= 0) & (b < n)
    ai, bi = np.clip(a, 0, n - 1), np.clip(b, 0, n - 1)
    span = (t_ns[bi] - t_ns[ai]).astype(np.float64)
    ok_interp = inside & (span <= max_gap_s * 1e9) & (span > 0)
    frac = np.where(ok_interp, (grid_ns - t_ns[ai]) / np.where(span > 0, span, 1.0), 0.0)
    out = vals[ai] + (vals[bi] - vals[ai]) * frac[:, None]
    out[exact] = vals[np.minimum(b, n - 1)[exact]]
    ok = ok_interp | exact
    out[~ok] = 0.0
    return out, ok


def _slow(period_s: float | None) -> bool:
    """An IMU slower than the grid: its interval means are interpolated (docs/bags.md, rule 3)."""
    return period_s is not None and period_s > DT * (1 + 1e-6)


def first_grid_index(imu_t: np.ndarray, wheel_t: np.ndarray, imu_period_s: float | None) -> int:
    """The first grid index n (t_n = n · 40 ms) at which both streams have started; for an IMU slower
    than the grid, the first whose whole interval the IMU has measured (its mean is interpolated)."""
    start_imu = int(imu_t.min()) + (GRID_NS if _slow(imu_period_s) else 0)
    return -(-max(start_imu, int(wheel_t.min())) // GRID_NS)


def fuse(
    streams: Streams,
    config: FusionConfig = FusionConfig(),
    *,
    span: tuple[int, int] | None = None,
    seq0: int | None = None,
    label_origin: np.ndarray | None = None,
) -> Fused:
    """Resamples the streams onto the 25 Hz grid (see the module docstring for every rule).

    A recording is fused whole (span None: the grid of the streams' overlap; seq 0 its first
    sample; labels relative to the first valid one). LiveFusion calls the same function on a
    sliding window: span = the absolute grid indices (t_n = n · 40 ms) to compute, seq0 = the grid
    index of seq 0, label_origin = the label pose that earlier windows made the odom origin.
    """
    summary = FusionSummary()
    imu_t, imu, st_imu = clean(streams.imu_t, streams.imu, "imu")
    wheel_t, wheel, st_wheel = clean(streams.wheel_t, streams.wheel, "wheels")
    summary.streams = {"imu": st_imu, "wheels": st_wheel}
    lab_t: np.ndarray | None = None
    if streams.label_t is not None and len(streams.label_t) > 0:
        lab = np.asarray(streams.label, dtype=np.float64).copy()
        lab_t, lab, st_lab = clean(streams.label_t, lab, "labels")
        summary.streams["labels"] = st_lab
        if span is None and st_lab.median_period_s and st_lab.median_period_s > config.label_gap_s:
            log.warning(
                "labels arrive every %.3f s (median) but label_gap_s is %.3f s: almost every "
                "label will be invalid; raise fusion.label_gap_s in the topic map",
                st_lab.median_period_s,
                config.label_gap_s,
            )
    if len(imu_t) == 0:
        raise FusionError("no usable IMU messages")
    if len(wheel_t) == 0:
        raise FusionError("no usable wheel messages")
    if span is None:
        n0, n1 = first_grid_index(imu_t, wheel_t, st_imu.median_period_s), int(min(imu_t[-1], wheel_t[-1])) // GRID_NS
        if n1 < n0:
            raise FusionError(
                f"the IMU ({imu_t[0] * 1e-9:.3f}–{imu_t[-1] * 1e-9:.3f} s) and wheel "
                f"({wheel_t[0] * 1e-9:.3f}–{wheel_t[-1] * 1e-9:.3f} s) streams do not overlap"
            )
    else:
        n0, n1 = span
    seq0 = n0 if seq0 is None else seq0
    origin = n0 * GRID_NS
    grid = origin + np.arange(n1 - n0 + 1, dtype=np.int64) * GRID_NS
    summary.grid_start_ns, summary.n_grid = int(seq0 * GRID_NS), len(grid)

    imu_avg, imu_ok = _imu_resample(imu_t, imu, grid, origin, config, st_imu.median_period_s or DT)
    wheel_v, wheel_ok = _interp_bracketed(wheel_t, wheel, grid, config.wheel_gap_s)
    publish = imu_ok & wheel_ok
    for name, mask in (("imu", ~imu_ok & wheel_ok), ("wheel", imu_ok & ~wheel_ok), ("imu+wheel", ~imu_ok & ~wheel_ok)):
        if mask.any():
            summary.skipped[name] = int(mask.sum())

    if lab_t is not None:
        unwrapped = lab.copy()
        unwrapped[:, 2] = np.unwrap(lab[:, 2])  # consecutive labels: interpolate yaw on the shorter arc
        label, label_ok = _interp_bracketed(lab_t, unwrapped, grid, config.label_gap_s)
        label[:, 2] = se2.wrap(label[:, 2])
    else:
        label, label_ok = np.zeros((len(grid), 3)), np.zeros(len(grid), dtype=bool)
    label_ok &= publish
    if label_origin is None and label_ok.any():
        label_origin = label[np.flatnonzero(label_ok)[0]].copy()
    if label_ok.any():
        label[label_ok] = se2.relative(label_origin, label[label_ok])
    label[~label_ok] = 0.0

    gaps = [
        Gap(kind, int(grid[a]), int(grid[b - 1]), b - a)
        for kind, mask in (("imu", ~imu_ok), ("wheel", ~wheel_ok))
        for a, b in _runs(mask)
    ]
    if lab_t is not None:
        # Label gaps only where samples are published (a skipped sample has no label to lose).
        gaps += [Gap("label", int(grid[a]), int(grid[b - 1]), b - a) for a, b in _runs(publish & ~label_ok)]
    gaps.sort(key=lambda g: (g.start_ns, g.kind))
    summary.gaps = gaps

    u = np.zeros((len(grid), N_CHANNELS))
    u[:, 0:2] = wheel_v
    u[:, 2:8] = imu_avg
    idx = np.flatnonzero(publish)
    summary.n_published = len(idx)
    summary.n_label_valid = int(label_ok.sum())
    return Fused(
        stamp_ns=grid[idx],
        seq=(idx + (n0 - seq0)).astype(np.int64),
        u=u[idx],
        label=label[idx],
        valid=label_ok[idx],
        summary=summary,
        label_origin=label_origin,
    )


def log_summary(summary: FusionSummary, logger: logging.Logger = log) -> None:
    for line in summary.lines():
        logger.info("%s", line)


# ----------------------------------------------------------------------------------------------
# Live streams: the same fuse() on a sliding window
# ----------------------------------------------------------------------------------------------


@dataclass
class LiveCounts:
    """What a LiveFusion has done so far (logged by the live source, answered in its status)."""

    received: dict[str, int] = field(default_factory=lambda: {"imu": 0, "wheels": 0, "labels": 0})
    late: dict[str, int] = field(default_factory=lambda: {"imu": 0, "wheels": 0, "labels": 0})
    published: int = 0
    label_valid: int = 0
    skipped: dict[str, int] = field(default_factory=dict)

    def line(self) -> str:
        skipped = sum(self.skipped.values())
        detail = f" ({', '.join(f'{k} gap: {v}' for k, v in sorted(self.skipped.items()))})" if skipped else ""
        late = sum(self.late.values())
        return (
            f"received {', '.join(f'{n} {k}' for k, n in self.received.items())}; "
            f"{self.published} samples published, {skipped} skipped{detail}, {self.label_valid} with a valid label"
            + (f"; {late} messages arrived too late to use" if late else "")
        )


class LiveFusion:
    """fuse() on live streams: messages are added as they arrive; step() fuses every grid time that
    all streams have passed, with exactly the rules (and the code) a recording is fused with.

    A grid time t is fused once the IMU and the wheels have a message at or after t, and the labels
    one too: or, when the labels have been silent for more than 2 × label_gap_s of sensor time
    (a VIO outage: waiting longer cannot make the label valid), without it. Everything depends on
    sensor stamps only, so a replay faster than real time fuses the same samples. Each window holds
    the history the rules look back over (the gap limits, one IMU period); older messages are dropped.
    """

    KINDS = ("imu", "wheels", "labels")

    def __init__(self, config: FusionConfig = FusionConfig(), has_labels: bool = True) -> None:
        self.config, self.has_labels = config, has_labels
        self._t: dict[str, list[np.ndarray]] = {k: [] for k in self.KINDS}
        self._v: dict[str, list[np.ndarray]] = {k: [] for k in self.KINDS}
        self.last: dict[str, int | None] = {k: None for k in self.KINDS}
        self.first_ns: int | None = None
        self.next_n: int | None = None  # next grid index to fuse
        self.seq0: int | None = None
        self.label_origin: np.ndarray | None = None
        self.counts = LiveCounts()
        self.history_ns = int((max(config.imu_gap_s, config.wheel_gap_s, config.label_gap_s) + 3 * DT) * 1e9)

    def add(self, kind: str, t_ns: int, values) -> None:
        self.counts.received[kind] += 1
        if self.next_n is not None and t_ns < self.next_n * GRID_NS - self.history_ns:
            self.counts.late[kind] += 1  # the window has moved on: this message can change nothing
            return
        self._t[kind].append(np.array([t_ns], dtype=np.int64))
        self._v[kind].append(np.asarray(values, dtype=np.float64).reshape(1, -1))
        last = self.last[kind]
        self.last[kind] = t_ns if last is None else max(last, t_ns)
        self.first_ns = t_ns if self.first_ns is None else min(self.first_ns, t_ns)

    def _arrays(self, kind: str) -> tuple[np.ndarray, np.ndarray]:
        if len(self._t[kind]) > 1:
            self._t[kind] = [np.concatenate(self._t[kind])]
            self._v[kind] = [np.concatenate(self._v[kind])]
        if not self._t[kind]:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 6 if kind == "imu" else 2 if kind == "wheels" else 3))
        return self._t[kind][0], self._v[kind][0]

    def horizon(self) -> int | None:
        """The last grid index that can be fused now, or None."""
        imu, wheels = self.last["imu"], self.last["wheels"]
        if imu is None or wheels is None or self.first_ns is None:
            return None
        h = min(imu, wheels)
        n_h = h // GRID_NS
        if self.has_labels:
            lab = self.last["labels"]
            if lab is None:
                lab = self.first_ns
            if h - lab <= 2 * self.config.label_gap_s * 1e9:  # the next label may still be on its way
                n_h = min(n_h, lab // GRID_NS)
        return int(n_h)

    def step(self) -> Fused | None:
        """The newly fusable samples (possibly none), or None when nothing is due yet."""
        n_h = self.horizon()
        if n_h is None:
            return None
        if self.next_n is None:
            imu_t, _ = self._arrays("imu")
            wheel_t, _ = self._arrays("wheels")
            if len(imu_t) < 3:
                return None  # the IMU's rate decides where the grid starts
            period = float(np.median(np.diff(np.sort(imu_t)))) * 1e-9
            self.next_n = first_grid_index(imu_t, wheel_t, period)
            self.seq0 = self.next_n
        if n_h < self.next_n:
            return None
        cut = self.next_n * GRID_NS - self.history_ns
        arrays: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for kind in self.KINDS:
            t_all, v_all = self._arrays(kind)
            keep = t_all >= cut
            t_k, v_k = t_all[keep], v_all[keep]
            self._t[kind], self._v[kind] = ([t_k], [v_k]) if len(t_k) else ([], [])
            arrays[kind] = (t_k, v_k)
        streams = Streams(
            arrays["imu"][0],
            arrays["imu"][1],
            arrays["wheels"][0],
            arrays["wheels"][1],
            arrays["labels"][0] if self.has_labels else None,
            arrays["labels"][1] if self.has_labels else None,
        )
        fused = fuse(streams, self.config, span=(self.next_n, n_h), seq0=self.seq0, label_origin=self.label_origin)
        self.label_origin = fused.label_origin
        self.next_n = n_h + 1
        self.counts.published += fused.summary.n_published
        self.counts.label_valid += fused.summary.n_label_valid
        for k, v in fused.summary.skipped.items():
            self.counts.skipped[k] = self.counts.skipped.get(k, 0) + v
        return fused

"""What every consistency check works with: the fused stream as arrays, its signal helpers, and the
Finding each check returns (common/io/consistency.py runs them)."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from odomlearn.common.io import fixes
from odomlearn.common.odometry import se2
from odomlearn.common.odometry.rotations import matrix_rpy
from odomlearn.common.wire.channels import DT

G = 9.80665
R_CLEAR = 0.5  # |r| above this: two signals clearly agree (r > 0) or are inverted (r < 0)
MIN_TURN_S, MIN_MOVE_S, MIN_STRETCHES = 3.0, 5.0, 10  # excitation needed for each estimate


@dataclass(frozen=True)
class Finding:
    level: str  # refuse | warn | info
    what: str  # imu.yaw_axis, wheels.sides, labels.scale, ...
    message: str  # one line, with the estimate and the fix
    fix: dict[str, Any] = field(default_factory=dict)  # the fix as keys (common/io/fixes.py); {} for none

    def __str__(self) -> str:
        return self.message


def finding(level: str, what: str, text: str, fix: dict[str, Any] | None = None, note: str = "") -> Finding:
    """A Finding whose line ends with its fix, rendered so that fixes.parse() reads it back."""
    if fix:
        text += "; fix: " + fixes.render(fix) + (f" ({note})" if note else "")
    return Finding(level, what, text, dict(fix or {}))


@dataclass
class Signals:
    """The 25 Hz fused stream as the arrays the analysis needs (base_link, REP-103)."""

    seq: np.ndarray  # (N,) grid index
    v_l: np.ndarray
    v_r: np.ndarray
    acc: np.ndarray  # (N, 3)
    gyro: np.ndarray  # (N, 3)
    label: np.ndarray  # (N, 3)
    valid: np.ndarray  # (N,) bool

    @classmethod
    def from_fused(cls, seq, u, label, valid) -> Signals:
        u = np.asarray(u, dtype=np.float64)
        return cls(
            seq=np.asarray(seq, dtype=np.int64),
            v_l=u[:, 0],
            v_r=u[:, 1],
            acc=u[:, 2:5],
            gyro=u[:, 5:8],
            label=np.asarray(label, dtype=np.float64),
            valid=np.asarray(valid, dtype=bool),
        )

    def __len__(self) -> int:
        return len(self.seq)

    def with_imu(self, acc: np.ndarray, gyro: np.ndarray) -> Signals:
        return Signals(self.seq, self.v_l, self.v_r, acc, gyro, self.label, self.valid)


def corr(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) < 10 or np.std(a) < 1e-9 or np.std(b) < 1e-9:
        return 0.0
    return float(np.corrcoef(a, b)[0, 1])


def smooth(x: np.ndarray, n: int = 5) -> np.ndarray:
    k = np.ones(n) / n
    if x.ndim == 1:
        return np.convolve(x, k, "same")
    return np.stack([np.convolve(x[:, j], k, "same") for j in range(x.shape[1])], axis=1)


def contiguous(seq: np.ndarray) -> np.ndarray:
    """(N,) bool: sample i follows sample i − 1 on the grid (no skipped sample in between)."""
    out = np.zeros(len(seq), dtype=bool)
    out[1:] = np.diff(seq) == 1
    return out


def rest(sig: Signals) -> np.ndarray:
    v, dv = 0.5 * (sig.v_l + sig.v_r), sig.v_r - sig.v_l
    return (np.abs(smooth(v, 9)) < 0.01) & (np.abs(smooth(dv, 9)) < 0.01)


def label_rates(sig: Signals) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mask, forward speed, yaw rate) of the labels between consecutive valid samples."""
    ok, d = label_steps(sig)
    return ok, d[:, 0] / DT, d[:, 2] / DT


def label_steps(sig: Signals) -> tuple[np.ndarray, np.ndarray]:
    """(mask, (N, 3) steps): each label step in the previous label pose's frame (x forward, y left,
    yaw), between consecutive valid samples; 0 across a gap (or from a held pose)."""
    ok = np.zeros(len(sig), dtype=bool)
    d = np.zeros((len(sig), 3))
    if len(sig) < 2:
        return ok, d
    ok[1:] = sig.valid[1:] & sig.valid[:-1] & contiguous(sig.seq)[1:]
    d[1:] = se2.relative(sig.label[:-1], sig.label[1:])
    d[~ok] = 0.0
    return ok, d


def lag(
    a: np.ndarray, b: np.ndarray, max_lag_s: float = 0.5, upsample: int = 16, mask: np.ndarray | None = None
) -> tuple[float, float]:
    """Lag [s] by which a follows b (a(t) ≈ b(t − lag)) and the correlation at it: the peak of the
    cross-correlation, band-limited-interpolated to DT/upsample (zero-padded cross spectrum), so that
    offsets of a fraction of a sample are not pulled toward whole samples.

    The signals are differenced first (pre-whitening): yaw rates are mostly plateaus, whose broad
    correlation peak the edges of the record can shift; their changes correlate sharply. When the
    changes are mostly noise (a controller's 10 Hz rolling-window twist interpolated to 25 Hz, a noisy
    VIO yaw), they are taken over 0.2 s instead (both signals smoothed first): still a change, so the
    peak stays sharp, without the sample-to-sample noise. mask: where a is measured (labels: not in a
    dropout); the changes of both are left out within 3 samples of a gap, so that its edges, which
    only one signal has, do not pull the peak."""
    keep = None
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        keep = np.convolve(m.astype(float), np.ones(7), "same") > 6.5  # ±3 samples of measured data
        keep = keep[1:] & keep[:-1]

    def changes(x: np.ndarray, n: int) -> np.ndarray:
        d = np.diff(smooth(x, n) if n > 1 else x)
        return np.where(keep, d, 0.0) if keep is not None else d

    d_lag, d_r = _xcorr_peak(changes(a, 1), changes(b, 1), max_lag_s, upsample)
    if d_r > R_CLEAR:
        return d_lag, d_r
    return _xcorr_peak(changes(a, 5), changes(b, 5), max_lag_s, upsample)


def lag_spread(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None, blocks: int = 8) -> float:
    """The standard error [s] of lag(a, b): a jackknife that leaves out each of `blocks` stretches
    of the record in turn (a lag resting on a few turns moves when one of them is left out)."""
    n = len(a)
    base = np.ones(n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    est = []
    for idx in np.array_split(np.arange(n), blocks):
        m = base.copy()
        m[idx] = False
        est.append(lag(a, b, mask=m)[0])
    e = np.array(est)
    return float(np.sqrt((blocks - 1) / blocks * np.sum((e - e.mean()) ** 2)))


def delay(a: np.ndarray, b: np.ndarray, max_lag_s: float = 1.0, upsample: int = 16) -> tuple[float, float]:
    """Group delay [s] of a behind b and their correlation at it: the peak of the cross-correlation
    of the signals themselves. For a filtered copy (a rolling mean: a boxcar of b) the changes that
    lag() correlates match over the whole window, a flat peak anywhere in it; the levels peak at the
    window's middle, which is the delay."""
    return _xcorr_peak(np.asarray(a, dtype=float), np.asarray(b, dtype=float), max_lag_s, upsample)


def _xcorr_peak(a: np.ndarray, b: np.ndarray, max_lag_s: float, upsample: int) -> tuple[float, float]:
    a, b = a - a.mean(), b - b.mean()  # changes have mean ≈ 0: the masked zeros stay ≈ 0
    n = len(a)
    max_lag = int(round(max_lag_s / DT))
    if n < 4 * max_lag or np.std(a) < 1e-9 or np.std(b) < 1e-9:
        return 0.0, 0.0
    m = 1 << int(np.ceil(np.log2(2 * n)))
    spec = np.fft.rfft(a, m) * np.conj(np.fft.rfft(b, m))
    c = np.fft.irfft(spec, m * upsample) * upsample / np.sqrt(np.dot(a, a) * np.dot(b, b))
    k = max_lag * upsample
    window = np.concatenate([c[-k:], c[: k + 1]])  # lags −max_lag … +max_lag
    i = int(np.argmax(window))
    return float((i - k) / upsample * DT), float(window[i])


def shifted(x: np.ndarray, seconds: float) -> np.ndarray:
    """x(t + seconds) on the same grid (linear interpolation, edges held): undoes a measured lag."""
    n = len(x)
    t = np.arange(n) + seconds / DT
    if x.ndim == 1:
        return np.interp(t, np.arange(n), x)
    return np.stack([np.interp(t, np.arange(n), x[:, j]) for j in range(x.shape[1])], axis=1)


def unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else v


def rpy_deg(R: np.ndarray, digits: int = 1) -> list[float]:
    """roll, pitch, yaw [deg] rounded, −180 written as 180 and −0 as 0."""
    out = [round(math.degrees(a), digits) + 0.0 for a in matrix_rpy(R)]
    return [180.0 if d == -180.0 else d for d in out]


def angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    """The angle of the rotation between A and B [deg]."""
    return math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(A.T @ B)) - 1) / 2))))


def axis_aligned(C: np.ndarray) -> tuple[np.ndarray, float]:
    """The axis-aligned rotation nearest to C, and the angle between them [deg]."""
    best, best_tr = np.eye(3), -np.inf
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            A = np.zeros((3, 3))
            for row, (col, s) in enumerate(zip(perm, signs)):
                A[row, col] = s
            if np.linalg.det(A) > 0 and np.trace(A.T @ C) > best_tr:
                best, best_tr = A, np.trace(A.T @ C)
    return best, math.degrees(math.acos(max(-1.0, min(1.0, (best_tr - 1) / 2))))


def near(x: float, target: float, tol: float = 0.15) -> bool:
    """x within a factor 1 ± tol of target (both positive)."""
    return x > 0 and target > 0 and abs(math.log(x / target)) < math.log(1 + tol)


@dataclass
class Analysis:
    n: int
    estimates: dict[str, float] = field(default_factory=dict)
    findings: list[Finding] = field(default_factory=list)
    mount: Any = None  # consistency.MountEstimate | None

    @property
    def refusals(self) -> list[Finding]:
        return [f for f in self.findings if f.level == "refuse"]

    def lines(self) -> list[str]:
        return [f"{f.level}: {f.message}" for f in self.findings]

    def add(self, level: str, what: str, text: str, fix: dict[str, Any] | None = None, note: str = "") -> Finding:
        f = finding(level, what, text, fix, note)
        self.findings.append(f)
        return f

    def has(self, what: str, levels: tuple[str, ...] = ("refuse", "warn")) -> bool:
        return any(f.what == what and f.level in levels for f in self.findings)

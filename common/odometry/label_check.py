"""Are the labels (VIO poses) telling the truth? Checked against the robot's own wheels and gyro.

A reference pose stream is only as good as the tracker behind it: a tracking camera can freeze (the
same pose repeated while the wheels turn), drift in scale, relocalise with a jump, or be replaced by
someone else's stream. Before a label teaches the model (common/learning/online.py) or drives the
fused odometry (common/odometry/fused.py), LabelCheck compares it with what the robot measured
itself over the same stretch of time: the wheels' forward speed (v = (v_l + v_r)/2) and the
bias-compensated gyro's yaw rate, integrated as a straight step then a turn per sample (at 25 Hz
the arc's difference is below 0.5 mm).

Per sample with a valid label it judges:

- **jump**: the label's step from the previous sample differs from the sensors' step by more than
  ``step_sigma`` robust standard deviations of such differences (the median of the last
  ``noise_memory`` steps: label jitter, whatever its size, sets the scale; a jump cannot), and by
  at least ``step_floor``; a step further off than ``jump_xy`` / ``jump_theta`` is a jump whatever
  the jitter (and, until ``noise_min_n`` steps are known, only such a step). A jump cuts the
  label line: later windows start after it, so a relocalised VIO is judged again within the
  shortest horizon.
- **noisy**: that robust σ of a step exceeds ``max_noise_xy`` / ``max_noise_theta``: labels too
  noisy to teach or follow.
- over each horizon H of ``horizons`` (the label ≥ H before, same contiguous stretch of samples):
  the label's displacement d_l and turn Δθ_l against the sensors' d_s and Δθ_s.

  - **scale**: |d_l − r̂·d_s| > ``scale_tol``·r̂·d_s + ``k_noise``·σ̂_xy + ``base_xy``, where r̂ is
    a running median of accepted label/sensor distance ratios (the wheels' own scale error is
    learned, not refused; bounded to ``ratio_bounds``; judged only once ``ratio_min_n`` ratios
    exist, and only when d_s ≥ ``min_motion``). **frozen** when, in addition, d_l < 0.3·r̂·d_s.
  - **yaw**: |Δθ_l − Δθ_s| > ``yaw_tol``·|Δθ_s| + ``k_noise``·σ̂_θ + ``base_theta`` +
    ``rate_bias``·H (a gyro bias not yet estimated must not lock the labels out) (**frozen**
    when |Δθ_l| < 0.3·|Δθ_s| as well). The gyro, not the wheels, is the reference: a skid-steer
    robot's wheel yaw is off by tens of per cent and that must not reject a good label.
  - **speed**: the label moves faster than ``speed_factor`` × the robot's limits (v_max, w_max).

The verdict is ``OK`` (at least one horizon judged, none failed), ``UNKNOWN`` (nothing to compare
yet: the start of a stream, after a gap or a jump) or the reason of the first failed check. What
is learned from the labels (the noise scale σ̂, the ratio r̂) is updated only from samples whose
verdict is OK, so a bad stretch cannot widen its own tolerance. An attacker (or a drifting VIO)
who changes the scale more slowly than the ratio's memory can still drag r̂: see docs/fused.md.

**Taken and taught** (LabelGate, the one rule every consumer of labels follows): a label is
*taken* (its heading feeds the gyro-bias estimator, its pose may be followed) when its verdict is
OK, or UNKNOWN while the previous label was taken. A training pair ending at sample s (labels
s−1 → s) is *taught* only once every stretch containing it was judged: it is held for the longest
horizon and one sample, then released if no label from s on was refused and at least one was
judged OK. The online learner (common/learning/online.LabelIntake) streams it; label_masks() runs
it over a recording's arrays for what learns or tunes offline (batch learning, the EKF tuning, the
evaluation's bias estimate), so both take exactly the same labels.

Pure code (no Zenoh, no torch, no numpy in the per-sample path); state() / restore() are JSON-able.
"""

from __future__ import annotations

import bisect
import collections
import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Generic, TypeVar

import numpy as np

from odomlearn.common.odometry.gyro_bias import WZ, BiasTrack, GyroBiasEstimator
from odomlearn.common.odometry.se2 import compose_scalar, relative_scalar, wrap_scalar
from odomlearn.common.wire.channels import DT

__all__ = ["LabelCheckConfig", "LabelCheck", "LabelGate", "LabelMasks", "label_masks", "OK", "UNKNOWN", "REASONS"]

OK, UNKNOWN = "ok", "unknown"
#: Why a label can be refused, in the order they are checked.
REASONS = ("jump", "noisy", "speed", "frozen", "scale", "yaw")
_RAYLEIGH_MEDIAN = math.sqrt(2.0 * math.log(2.0))  # median of |ν| for a 2-D ν with per-axis std 1

Pose = tuple[float, float, float]


@dataclass(frozen=True)
class LabelCheckConfig:
    """How labels are judged (configuration, not fitted; the defaults are documented in docs/fused.md)."""

    enabled: bool = True  # False: every valid label passes (what the project did before the check)
    horizons: tuple[float, ...] = (0.5, 2.0, 5.0)  # [s] stretches compared with the wheels and the gyro
    scale_tol: float = 0.25  # relative distance tolerance of a stretch
    yaw_tol: float = 0.25  # relative turn tolerance of a stretch
    base_xy: float = 0.02  # [m] absolute tolerances of a stretch …
    base_theta: float = 0.05  # [rad] … (timing, slip, gyro scale)
    rate_bias: float = 0.02  # [rad/s] gyro-bias residual a stretch may show (before the estimate converges)
    k_noise: float = 4.0  # label-noise standard deviations added to the stretch tolerances
    min_motion: float = 0.05  # [m] sensor displacement below which the scale is not judged
    min_turn: float = 0.1  # [rad] sensor turn below which a still label heading is not called frozen
    step_sigma: float = 5.0  # a label step this many robust σ from the sensors' step is a jump …
    step_floor_xy: float = 0.03  # [m] … and at least this far …
    step_floor_theta: float = 0.05  # [rad]
    jump_xy: float = 0.2  # [m] … and a step this far off is a jump whatever the label noise
    jump_theta: float = 0.3  # [rad]
    speed_factor: float = 1.5  # × the robot's velocity limits: faster labels are impossible
    max_noise_xy: float = 0.08  # [m] labels noisier than this (robust σ of a step) are not used …
    max_noise_theta: float = 0.08  # [rad]
    noise_memory: int = 250  # label steps in the robust noise estimate (10 s at 25 Hz)
    noise_min_n: int = 50  # steps needed before the noise sets the jump threshold (until then: jump_xy/θ)
    ratio_memory: int = 300  # distance ratios kept (one per second of motion: 5 min)
    ratio_min_n: int = 10  # ratios needed before the scale is judged
    ratio_bounds: tuple[float, float] = (0.5, 2.0)  # label/sensor distance ratios the robot can have
    max_gap: int = 5  # lost samples bridged at constant velocity; a longer gap restarts the stretches

    def __post_init__(self) -> None:
        if not self.horizons or any(not h > 0 for h in self.horizons):
            raise ValueError("horizons must be positive")
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not v >= 0:
                raise ValueError(f"{f.name} must be ≥ 0")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class LabelCheck:
    """The per-sample judge of labels (module docstring). v_max, w_max: the robot's limits (None: no
    speed check)."""

    def __init__(
        self, cfg: LabelCheckConfig | None = None, *, v_max: float | None, w_max: float | None, dt: float = DT
    ) -> None:
        self.cfg = cfg or LabelCheckConfig()
        self.v_max = math.inf if v_max is None else float(v_max)
        self.w_max = math.inf if w_max is None else float(w_max)
        self.dt = float(dt)
        c = self.cfg
        self.span = int(math.ceil(max(c.horizons) * 1.5 / self.dt)) + 2  # samples kept for the stretches
        self.noise_xy: collections.deque[float] = collections.deque(maxlen=c.noise_memory)
        self.noise_th: collections.deque[float] = collections.deque(maxlen=c.noise_memory)
        self.ratios: collections.deque[float] = collections.deque(maxlen=c.ratio_memory)
        self._sorted_xy: list[float] = []  # sorted copies of the noise windows (medians in O(log n))
        self._sorted_th: list[float] = []
        self._sorted_r: list[float] = []
        self.counts: collections.Counter[str] = collections.Counter()
        self.reset_stream()

    def reset_stream(self) -> None:
        """Forget the stretches (a new stream, or a gap too long to bridge); keep what was learned."""
        # (seq, t, sensor pose, label or None) of the recent samples, oldest first
        self.buf: collections.deque[tuple[int, float, Pose, Pose | None]] = collections.deque(maxlen=self.span)
        self.sensor: Pose = (0.0, 0.0, 0.0)
        self.floor_seq = -1  # label line cut here (a jump): stretches start after it
        self.judged_from: float | None = None  # time of the oldest label the last OK verdict was judged against
        self._ratio_t = -math.inf

    # -- learned scales --------------------------------------------------------------------------
    @staticmethod
    def _median(s: list[float]) -> float:
        n = len(s)
        return s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])

    def sigma(self) -> tuple[float, float]:
        """Robust per-axis std of a label step's difference from the sensors' step (xy [m], θ [rad])."""
        sxy = self._median(self._sorted_xy) / _RAYLEIGH_MEDIAN if self._sorted_xy else 0.0
        sth = self._median(self._sorted_th) / 0.6745 if self._sorted_th else 0.0  # |N(0,1)| median
        return sxy, sth

    def ratio(self) -> float | None:
        """The running label/sensor distance ratio, None until ratio_min_n are known."""
        if len(self._sorted_r) < self.cfg.ratio_min_n:
            return None
        lo, hi = self.cfg.ratio_bounds
        return min(max(self._median(self._sorted_r), lo), hi)

    @staticmethod
    def _push(dq: collections.deque, srt: list[float], v: float) -> None:
        if len(dq) == dq.maxlen:
            old = dq[0]
            del srt[bisect.bisect_left(srt, old)]
        dq.append(v)
        bisect.insort(srt, v)

    # -- the step --------------------------------------------------------------------------------
    def step(self, seq: int, t: float, v: float, wz: float, label: Pose | None, missing: int = 0) -> str:
        """One sample: v the wheels' forward speed [m/s], wz the bias-compensated yaw rate [rad/s],
        label the sample's valid label pose or None, missing the samples lost just before it.
        Returns OK, UNKNOWN or a reason of REASONS (counted in ``counts``)."""
        c = self.cfg
        if missing > c.max_gap or (self.buf and seq <= self.buf[-1][0]):
            self.reset_stream()
        k = (missing + 1) * self.dt if self.buf else 0.0
        self.sensor = compose_scalar(self.sensor, (v * k, 0.0, wz * k))
        if label is None:
            verdict = UNKNOWN
        else:
            verdict = self._judge(seq, t, label) if c.enabled else OK
        self.buf.append((seq, t, self.sensor, label))
        if label is not None:
            self.counts[verdict] += 1
        return verdict

    def _judge(self, seq: int, t: float, label: Pose) -> str:
        c = self.cfg
        sxy, sth = self.sigma()
        prev = self.buf[-1] if self.buf else None
        nu_xy = nu_th = None
        if prev is not None and prev[3] is not None and prev[0] == seq - 1 and prev[0] >= self.floor_seq:
            dl = relative_scalar(prev[3], label)
            ds = relative_scalar(prev[2], self.sensor)
            nu_xy, nu_th = math.hypot(dl[0] - ds[0], dl[1] - ds[1]), abs(wrap_scalar(dl[2] - ds[2]))
            if len(self._sorted_xy) < c.noise_min_n:  # the label noise is not known yet: only a hard jump
                thr_xy, thr_th = c.jump_xy, c.jump_theta
            else:
                thr_xy = min(max(c.step_sigma * sxy, c.step_floor_xy), c.jump_xy)
                thr_th = min(max(c.step_sigma * sth, c.step_floor_theta), c.jump_theta)
            if nu_xy > thr_xy or nu_th > thr_th:
                self.floor_seq = seq  # the label line starts again here
                if nu_xy <= c.jump_xy and nu_th <= c.jump_theta:  # within the hard limits: noise evidence
                    self._push(self.noise_xy, self._sorted_xy, nu_xy)
                    self._push(self.noise_th, self._sorted_th, nu_th)
                return "jump"
        if sxy > c.max_noise_xy or sth > c.max_noise_theta:
            verdict = "noisy"
        else:
            verdict = self._stretches(seq, t, label, sxy, sth)
        # Only an accepted label teaches the check what label noise looks like; a noisy one too, so
        # that labels which become quieter are taken again.
        if verdict in (OK, "noisy") and nu_xy is not None and nu_th is not None:
            self._push(self.noise_xy, self._sorted_xy, nu_xy)
            self._push(self.noise_th, self._sorted_th, nu_th)
        return verdict

    def _stretches(self, seq: int, t: float, label: Pose, sxy: float, sth: float) -> str:
        c = self.cfg
        r_hat = self.ratio()
        judged, ratio_sample = False, None
        self.judged_from = None
        for h in c.horizons:
            old = self._at_least(t - h, seq)
            if old is None:
                continue
            _, t0, s0, l0 = old
            assert l0 is not None
            span = t - t0
            if span > 1.5 * h:
                continue
            dl = relative_scalar(l0, label)
            ds = relative_scalar(s0, self.sensor)
            d_l, d_s = math.hypot(dl[0], dl[1]), math.hypot(ds[0], ds[1])
            th_l, th_s = abs(dl[2]), abs(ds[2])
            judged = True
            self.judged_from = t0 if self.judged_from is None else min(self.judged_from, t0)
            slack_xy, slack_th = c.k_noise * sxy + c.base_xy, c.k_noise * sth + c.base_theta
            if (
                d_l > c.speed_factor * self.v_max * span + slack_xy
                or th_l > c.speed_factor * self.w_max * span + slack_th
            ):
                return "speed"
            if r_hat is not None and d_s >= c.min_motion:
                tol = c.scale_tol * r_hat * d_s + slack_xy
                if abs(d_l - r_hat * d_s) > tol:
                    return "frozen" if d_l < 0.3 * r_hat * d_s else "scale"
            tol_th = c.yaw_tol * th_s + slack_th + c.rate_bias * span
            if abs(wrap_scalar(dl[2] - ds[2])) > tol_th:
                return "frozen" if th_s >= c.min_turn and th_l < 0.3 * th_s else "yaw"
            if h == c.horizons[-1] and d_s >= 2 * c.min_motion:
                ratio_sample = d_l / d_s
        if not judged:
            return UNKNOWN
        lo, hi = c.ratio_bounds
        if ratio_sample is not None and lo <= ratio_sample <= hi and t - self._ratio_t >= 1.0:
            self._ratio_t = t
            self._push(self.ratios, self._sorted_r, ratio_sample)
        return OK

    def _at_least(self, t_old: float, seq: int) -> tuple[int, float, Pose, Pose | None] | None:
        """The newest buffered labelled sample at or before t_old, after the last cut of the label line."""
        buf = self.buf
        if not buf or buf[0][1] > t_old + 1e-9:
            return None
        # Index by time from the end (exact for contiguous samples), then settle on the newest ≤ t_old.
        i = max(0, len(buf) - 1 - int((buf[-1][1] - t_old) / self.dt))
        while i + 1 < len(buf) and buf[i + 1][1] <= t_old + 1e-9:
            i += 1
        while i > 0 and buf[i][1] > t_old + 1e-9:
            i -= 1
        while i >= 0:
            e = buf[i]
            if e[0] < self.floor_seq:
                return None
            if e[3] is not None:
                return e
            i -= 1
        return None

    # -- status and persistence ------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        sxy, sth = self.sigma()
        return {
            "verdicts": dict(self.counts),
            "label_noise_xy": sxy,
            "label_noise_theta": sth,
            "distance_ratio": self.ratio(),
        }

    def state(self) -> dict[str, Any]:
        """What was learned (noise, ratios, counts); the stretches start afresh after a restore."""
        return {
            "noise_xy": list(self.noise_xy),
            "noise_th": list(self.noise_th),
            "ratios": list(self.ratios),
            "counts": dict(self.counts),
        }

    def restore(self, d: dict[str, Any]) -> None:
        vals = {k: [float(v) for v in d[k]] for k in ("noise_xy", "noise_th", "ratios")}
        if not all(math.isfinite(v) and v >= 0 for vs in vals.values() for v in vs):
            raise ValueError("label check state: bad values")
        for dq, srt, k in (
            (self.noise_xy, self._sorted_xy, "noise_xy"),
            (self.noise_th, self._sorted_th, "noise_th"),
            (self.ratios, self._sorted_r, "ratios"),
        ):
            dq.clear()
            dq.extend(vals[k][-(dq.maxlen or 0) :])
            srt[:] = sorted(dq)
        self.counts = collections.Counter({str(k): int(v) for k, v in dict(d.get("counts", {})).items()})
        self.reset_stream()


# ---------------------------------------------------------------------------------------------
# Which labels are taken, which pairs are taught (module docstring): one rule, streamed or over arrays

Item = TypeVar("Item")


class LabelGate(Generic[Item]):
    """The LabelCheck of one input stream with the rule of what it lets through (module docstring).

    Per in-order sample: offer() judges its label and says whether it is taken (updating the gyro-bias
    estimator, if given, with its heading when it is); hold() queues the sample's training pair (any
    item: a (window, target) pair, or an index); release() hands back the held items whose stretches
    have all been judged, each with whether it is taught. Samples whose seq does not increase start a
    new stream (what the check learned is kept; held items are dropped, never judged)."""

    def __init__(
        self, cfg: LabelCheckConfig | None = None, *, v_max: float | None, w_max: float | None, dt: float = DT
    ):
        self.check = LabelCheck(cfg, v_max=v_max, w_max=w_max, dt=dt)
        # A pair waits until every stretch containing it was judged: the longest horizon and one sample.
        self.hold_samples = int(math.ceil(max(self.check.cfg.horizons) / dt)) + 1
        self._new_stream()

    def new_stream(self) -> None:
        """A new stream (a restarted robot): held items and stretches start afresh."""
        self._new_stream()
        self.check.reset_stream()

    def _new_stream(self) -> None:
        self.holding: collections.deque[tuple[int, Item]] = collections.deque()
        self.last_seq: int | None = None
        self.last_bad = self.last_ok = -1  # seqs of the last refused and the last judged-good label
        self.taken = True  # the previous label was taken (the first of a stream has nothing against it)

    def restarts(self, seq: int) -> bool:
        """Whether a sample with this seq starts a new stream (its seq does not increase)."""
        return self.last_seq is not None and seq <= self.last_seq

    def offer(
        self, seq: int, t: float, u, pose: Pose | None, bias: GyroBiasEstimator | None = None
    ) -> tuple[bool, float]:
        """One sample: u its 8 raw channels, pose its valid label or None, bias the stream's gyro-bias
        estimator (None: wz is used as it is). Returns (label taken, the bias estimate that compensates
        this sample: the one before it, 0 without an estimator)."""
        if self.restarts(seq):
            self._new_stream()
        missing = 0 if self.last_seq is None else max(seq - self.last_seq - 1, 0)
        b = 0.0 if bias is None else bias.bias
        verdict = self.check.step(seq, t, 0.5 * (float(u[0]) + float(u[1])), float(u[WZ]) - b, pose, missing)
        taken = pose is not None and (verdict == OK or (verdict == UNKNOWN and self.taken))
        self.taken = taken
        if verdict == OK:
            self.last_ok = seq
        elif pose is not None and verdict != UNKNOWN:
            self.last_bad = seq
        if bias is not None:
            contiguous = self.last_seq is not None and missing == 0
            bias.update(u, pose[2] if taken and pose is not None else None, contiguous=contiguous)
        self.last_seq = seq
        return taken, b

    def hold(self, seq: int, item: Item) -> None:
        """Queue the training pair that ends at sample seq (offered last)."""
        self.holding.append((seq, item))

    def release(self, seq: int) -> list[tuple[Item, bool]]:
        """The held items whose stretches are all judged by sample seq, each with whether it is taught."""
        out = []
        while self.holding and self.holding[0][0] <= seq - self.hold_samples:
            s0, item = self.holding.popleft()
            out.append((item, not (self.last_bad >= s0 or self.last_ok < s0)))
        return out


@dataclass
class LabelMasks:
    """label_masks() of a recording: per sample n."""

    taken: np.ndarray  # (N,) bool: label n taken (its heading fed the bias estimator)
    taught: np.ndarray  # (N,) bool: a training pair ending at n (labels n−1 → n) would be taught
    counts: dict[str, int]  # the check's verdicts on the valid labels, by reason
    bias: BiasTrack | None  # the gyro-bias estimate along the recording (when an estimator was given)


def label_masks(
    u,
    labels,
    valid,
    *,
    seq=None,
    t=None,
    dt: float = DT,
    limits: tuple[float, float] | None = None,
    cfg: LabelCheckConfig | None = None,
    bias: GyroBiasEstimator | None = None,
) -> LabelMasks:
    """LabelGate over a recording's arrays, in order: u (N, 8) raw samples, labels (N, 3), valid (N,),
    seq (N,) sample numbers (default 0 … N−1), t (N,) seconds (default seq·dt), limits the robot's
    (v_max, w_max) (None: no speed check), bias an estimator to run alongside (its estimate before
    each sample compensates that sample's wz for the check, and it takes the headings of the labels
    taken: what the online learner's own estimator does). A pair held when the recording ends is not
    taught, as in the streaming learner."""
    u = np.asarray(u, dtype=np.float64).reshape(-1, 8)
    n = len(u)
    labels = np.asarray(labels, dtype=np.float64).reshape(n, 3)
    valid = np.asarray(valid, dtype=bool).reshape(n) & np.all(np.isfinite(labels), axis=1)
    seqs = np.arange(n) if seq is None else np.asarray(seq).reshape(n)
    times = seqs * dt if t is None else np.asarray(t, dtype=np.float64).reshape(n)
    v_max, w_max = limits if limits is not None else (None, None)
    gate: LabelGate[int] = LabelGate(cfg, v_max=v_max, w_max=w_max, dt=dt)
    taken, taught = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    b_after, b_std, still = np.empty(n), np.empty(n), np.zeros(n, dtype=bool)
    initial = 0.0 if bias is None else bias.bias
    rows, poses, sq, ts = u.tolist(), labels.tolist(), seqs.tolist(), times.tolist()
    for i in range(n):
        pose = (poses[i][0], poses[i][1], poses[i][2]) if valid[i] else None
        before = 0 if bias is None else bias.n_still
        taken[i], _ = gate.offer(int(sq[i]), float(ts[i]), rows[i], pose, bias)
        if bias is not None:
            b_after[i], b_std[i], still[i] = bias.bias, bias.std, bias.n_still > before
        gate.hold(int(sq[i]), i)
        for j, ok in gate.release(int(sq[i])):
            taught[j] = ok
    track = None if bias is None else BiasTrack(b_after, b_std, still, True, bias.status(), initial)
    return LabelMasks(taken, taught, dict(gate.check.counts), track)

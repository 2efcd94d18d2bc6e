"""One odometry a robot can drive on: VIO while it is healthy, the learned δx while it is not, and a
hand-over between them that never jumps (REP-105: the odom frame is continuous).

Pure code (no Zenoh): FusedOdometry.step() is fed one sample at a time — sensor time, the VIO pose
if the sample has a valid one, the dead-reckoning step (the learned δx, or the wheel δ when no model
is loaded) — and returns the fused estimate. The inference service runs it; tests script it.

**Health of VIO.** A VIO pose is *accepted* when the sample's label is valid and the label check
(common/odometry/label_check.py) finds it consistent with the robot's own wheels and gyro: no jump
from the previous label beyond the label noise, no stretch of the last 0.5–5 s whose distance,
turn or speed the sensors contradict (frozen, scaled, impossible). A pose the check cannot judge yet
(the stream's start; just after an outage or a jump) is accepted only while VIO was already being
followed: after a rejection or an outage, VIO must show a judged, consistent stretch (the shortest
horizon, 0.5 s) before it is followed again, and a relocalisation jump is then handed over like the
end of an outage, not copied into the odom frame. The dead-reckoned motion does *not* decide: on a
robot whose dead-reckoning is poor (a wheel yaw 1.5× off, a first model) a healthy reference must
still be followed. How far VIO's steps fall from the dead-reckoned ones is measured all the same
(the innovation ν = VIO − (previous VIO ⊞ dead-reckoned steps), its Mahalanobis distance under the
dead-reckoning error model, robot_localization's test), and a persistent disagreement is reported
in status as the dead-reckoner's, while the fused odometry keeps following the reference. Without
an accepted pose for more than ``stale_after`` seconds VIO is in an *outage* (``outage`` is true:
the gyro-bias estimate is frozen, the metrics count outage time).

**Following, dead-reckoning, converging.** On an accepted sample the fused pose moves with VIO's
own relative motion; if it differs from VIO (after dead-reckoning) the difference c = fused⁻¹ ⊞ VIO
is removed gradually (unless VIO's own line ran on through the gap: see below): a progress p goes
from 0 to 1 over ``converge_time`` seconds and/or ``converge_distance`` metres of VIO motion, each
step applies the fraction Δp / (1 − p) of what is left, and no step corrects faster than
``max_correction_speed`` / ``max_correction_rate``. The first accepted sample after dead-reckoning
applies nothing (its ``correction`` is the whole error at the end of the outage; it is still
dead-reckoned and carries the dead-reckoning covariance: the estimate whose error at the end of an
outage the metrics score). On a sample without an accepted VIO pose the fused pose is the previous one ⊞
the dead-reckoning step: the odom frame never jumps, whatever VIO does, with one exception. When VIO
comes back from a short dropout (or a refused stretch) and the label check judged its pose against
a VIO pose at or before the last one followed, VIO's line is continuous across the gap: the whole
difference is the dead-reckoning's error, so the fused pose *re-anchors* on VIO at once (counted,
``reanchors``), as a filter fusing an absolute pose would. After an outage too long for any of the
check's stretches, or after a jump, VIO may have relocalised, and the hand-over is gradual.

**Covariance.** Following VIO: the noise of one VIO pose plus the square of what is still to be
corrected; that noise is the dead-reckoners' fitted one (their windows' two-ended constants, halved)
once the learned model has been fitted, ``vio_std_xy`` / ``vio_std_theta`` before.
Dead-reckoning: the covariance when it began, propagated with its lever arm, plus the error model
of each step's source propagated through the integration (common/odometry/error_model.Propagation),
plus the VIO noise of the pose it will be compared with, plus the heading-rate error of the gyro-bias
estimate frozen for the outage (error_model.RateWalk: the estimate's own variance when dead-reckoning
began, ``rate_var``, and the bias random walk, ``rate_walk``, on the learned steps, whose heading is
the compensated gyro's; both as the owner fits them online: common/odometry/frozen_bias.py); lost
samples add the motion the robot could have made (its velocity limits) in the time they cover.

**Gaps.** Up to ``bridge_gap`` seconds of lost samples are bridged at the step's own velocity (the
dead-reckoning step covers them, as every other source's does); a longer gap is not integrated
across: the pose holds, the covariance grows by what the robot could have moved, and VIO, when it
is accepted again, is handed over (common/odometry/outputs.py states the rule for all sources).
"""

from __future__ import annotations

import collections
import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from odomlearn.common.odometry.error_model import ErrorModel, Propagation, RateWalk, cap_heading
from odomlearn.common.odometry.label_check import OK, UNKNOWN, LabelCheck, LabelCheckConfig
from odomlearn.common.odometry.se2 import compose_scalar, relative_scalar, wrap_scalar
from odomlearn.common.wire.channels import DT

__all__ = ["FusedConfig", "FusedOdometry", "FusedEstimate", "DRIVERS", "DEAD_RECKONING"]

#: What drives a fused message (Odometry.driven_by).
DRIVERS = ("vio", "learned", "wheel")
#: The dead-reckoning sources, in Propagation kind order.
DEAD_RECKONING = ("learned", "wheel")

Pose = tuple[float, float, float]
_RECENT = 250  # followed VIO steps over which the dead-reckoning's disagreement is reported (10 s)


@dataclass(frozen=True)
class FusedConfig:
    """Hand-over settings (configuration, not fitted)."""

    stale_after: float = 0.5  # [s] without an accepted VIO pose: an outage
    gate_sigma: float = 5.0  # a VIO step this many σ from the dead-reckoned one is a disagreement [3 DOF]
    gate_floor_xy: float = 0.002  # [m] noise assumed at least for each VIO pose in that test …
    gate_floor_theta: float = 0.002  # [rad] … so that a fit that became too confident does not flag good poses
    bridge_gap: float = 0.5  # [s] lost samples bridged at the step's velocity; a longer gap holds
    converge_time: float | None = 4.0  # [s] a correction is spread over this much time …
    converge_distance: float | None = None  # [m] … and/or over this much VIO motion (None: not used)
    max_correction_speed: float = 0.1  # [m/s] no correction step is faster than this …
    max_correction_rate: float = 0.1  # [rad/s] … or turns faster than this
    done_xy: float = 1e-4  # [m] a correction smaller than this is complete
    done_theta: float = 1e-4  # [rad]
    vio_std_xy: float = 0.01  # [m] std of a followed VIO pose until the learned error model is fitted
    vio_std_theta: float = 0.01  # [rad] (then the fitted VIO noise is published)

    def __post_init__(self) -> None:
        if self.converge_time is None and self.converge_distance is None:
            raise ValueError("set converge_time and/or converge_distance")
        for name in ("stale_after", "gate_sigma", "max_correction_speed", "max_correction_rate"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive")
        for name in ("converge_time", "converge_distance"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"{name} must be positive or None")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> FusedConfig:
        known = {f.name for f in fields(cls)}
        if set(d) - known:
            raise ValueError(f"unknown FusedConfig keys: {sorted(set(d) - known)}")
        return cls(**d)


@dataclass(frozen=True)
class FusedEstimate:
    pose: Pose
    delta: Pose  # this step's motion (VIO's or the dead-reckoning δ), without the correction
    covariance: np.ndarray  # 3×3 (x, y, θ), odom frame
    driven_by: str  # "vio", "learned" or "wheel"
    vio_age: float | None  # [s] since the last accepted VIO pose; None if there never was one
    correction: Pose | None  # fused − VIO (x, y, wrapped θ; odom frame) still to remove; None without VIO
    outage: bool  # no accepted VIO pose for more than stale_after
    rejected: bool  # this sample's VIO pose failed the label check
    verdict: str = UNKNOWN  # the label check's verdict on this sample's VIO pose (label_check.OK, a reason …)


class FusedOdometry:
    """The hand-over state machine (module docstring). models: the error model of each
    dead-reckoning source (DEAD_RECKONING order). v_max, w_max: the robot's velocity limits, for
    the motion lost samples may hide and the labels' plausibility. check: the label check's settings."""

    def __init__(
        self,
        cfg: FusedConfig | None,
        models: dict[str, ErrorModel],
        *,
        v_max: float,
        w_max: float,
        dt: float = DT,
        rate_walk: float = 0.0,
        check: LabelCheckConfig | None = None,
    ) -> None:
        self.cfg = cfg or FusedConfig()
        # [rad²/s³] the gyro-bias random walk's density (the estimator's model); rate_var [(rad/s)²] is
        # the estimate's variance, set by the owner before each step and latched when dead-reckoning begins.
        self.rate_walk = float(rate_walk)
        self.rate_var = 0.0
        self.models = models
        self.v_max, self.w_max, self.dt = float(v_max), float(w_max), float(dt)
        c = self.cfg
        self.P_vio = np.diag([c.vio_std_xy**2, c.vio_std_xy**2, c.vio_std_theta**2])
        self.gate_floor_diag = (2.0 * c.gate_floor_xy**2, 2.0 * c.gate_floor_xy**2, 2.0 * c.gate_floor_theta**2)
        self.check = LabelCheck(check, v_max=v_max, w_max=w_max, dt=dt)
        self.rejections = 0
        self.rejected_by: collections.Counter[str] = collections.Counter()  # label-check reason → VIO poses
        self.outages = 0  # outages begun
        self.last_d2 = 0.0  # squared Mahalanobis distance of the last VIO step from the dead-reckoned one
        self.disagreements = 0  # followed VIO steps beyond gate_sigma of the dead-reckoned ones
        self.reanchors = 0  # returns of a continuous VIO line that the fused pose jumped back onto
        self._recent: collections.deque[bool] = collections.deque(maxlen=_RECENT)  # … of the last followed ones
        self.reset()

    def reset(self) -> None:
        """Forget everything: the next sample anchors the fused pose (a new stream, a new odom frame)."""
        self.pose: Pose | None = None
        self.cov = np.zeros((3, 3))
        self.t: float | None = None  # sensor time of the last sample
        self.n = 0  # sample index in the stream (lost samples counted)
        self.t_good: float | None = None  # of the last accepted VIO pose
        self.vio_prev: Pose | None = None  # the last valid VIO pose received (the innovation's reference)
        self.t_vio_prev: float | None = None
        self.gate: Propagation | None = None  # dead-reckoned since vio_prev
        self.dr: Propagation | None = None  # dead-reckoned since following stopped (None: following)
        self.walk: RateWalk | None = None  # the frozen bias estimate's error over dr
        self.walk_p = 0.0  # rate_var when dr began
        self.following = False  # the previous sample was an accepted VIO pose
        self.progress = 1.0  # of the current correction, 0 … 1
        self._vio_last: Pose | None = None  # the last accepted VIO pose
        self.in_outage = False
        self.check.reset_stream()

    # -- helpers -----------------------------------------------------------------------------
    def _thetas(self) -> list[np.ndarray]:
        return [self.models[k].theta for k in DEAD_RECKONING]

    def _p_vio(self) -> np.ndarray:
        """Covariance of a followed VIO pose: its noise as fitted online (what the dead-reckoners'
        windows measure of VIO) once the learned model has been fitted; the configured one before."""
        if self.models["learned"].fitted:
            return np.diag(self._noise())
        return self.P_vio.copy()

    def _noise(self) -> np.ndarray:
        """Label noise of one VIO pose: half the fitted two-ended constants of the learned model."""
        return 0.5 * self.models["learned"].label_noise

    def lost_motion(self, n: int) -> np.ndarray:
        """Covariance of the motion n lost samples may hide: uniform within the velocity limits."""
        span = n * self.dt
        xy, th = (self.v_max * span) ** 2 / 3.0, (self.w_max * span) ** 2 / 3.0
        return cap_heading(np.diag([xy, xy, th]))

    def bridged(self, missing: int) -> int:
        """How many sample periods a step after `missing` lost samples covers: all of them up to
        bridge_gap, else one (the pose holds across the gap)."""
        return missing + 1 if missing * self.dt <= self.cfg.bridge_gap + 1e-9 else 1

    @property
    def vio_age(self) -> float | None:
        return None if self.t_good is None or self.t is None else max(0.0, self.t - self.t_good)

    def disagreement(self) -> float:
        """Fraction of the last followed VIO steps that the dead-reckoning disagreed with."""
        return sum(self._recent) / len(self._recent) if self._recent else 0.0

    # -- the step ------------------------------------------------------------------------------
    def step(
        self,
        t: float,
        vio: Pose | None,
        delta,
        driver: str,
        missing: int = 0,
        sensor: tuple[float, float] | None = None,
    ) -> FusedEstimate:
        """One sample at sensor time t [s]: vio the VIO pose if the sample's label is valid (else
        None), delta the dead-reckoning step of source `driver` ("learned" or "wheel"), missing the
        number of samples lost just before this one, sensor the sample's (wheel forward speed [m/s],
        bias-compensated yaw rate [rad/s]) for the label check (None: the caller vouches for vio)."""
        if driver not in DEAD_RECKONING:
            raise ValueError(f"driver must be one of {DEAD_RECKONING}, got {driver!r}")
        kind = DEAD_RECKONING.index(driver)
        c = self.cfg
        k = self.bridged(missing)
        delta = (float(delta[0]) * k, float(delta[1]) * k, float(delta[2]) * k)
        if vio is not None:
            vio = (float(vio[0]), float(vio[1]), wrap_scalar(float(vio[2])))
        self.n += missing + 1
        if sensor is None:
            verdict = UNKNOWN if vio is None else OK
        else:
            verdict = self.check.step(self.n, t, float(sensor[0]), float(sensor[1]), vio, missing)
        if self.pose is None:
            return self._first(t, vio, driver, verdict)
        dt_s = max(t - self.t, 0.0) if self.t is not None else self.dt
        self.t = t
        if missing > 0:
            lost = self.lost_motion(missing)
            for prop in (self.gate, self.dr):  # while following, the hidden motion is VIO's to tell
                if prop is not None:
                    prop.inject(lost)
        if self.gate is not None:
            self.gate.step(delta, kind)
        accepted = rejected = False
        if vio is not None:
            healthy = verdict == OK or (verdict == UNKNOWN and self.following)
            if not healthy and verdict != UNKNOWN:
                rejected = True
                self.rejections += 1
                self.rejected_by[verdict] += 1
            accepted = healthy
            if accepted:
                self._disagrees(vio)
            self.vio_prev, self.t_vio_prev = vio, t
            self.gate = Propagation(vio, len(DEAD_RECKONING), self.dt)
        if accepted:
            assert vio is not None
            pending, motion = self._follow(t, vio, delta, kind, dt_s, k)
        else:
            pending, motion = None, self._dead_reckon(delta, kind, dt_s, k)
        outage = self.t_good is None or (t - self.t_good) > c.stale_after + 1e-9
        if outage and not self.in_outage and self.t_good is not None:
            self.outages += 1
        self.in_outage = outage
        return FusedEstimate(
            pose=self.pose,
            delta=motion,
            covariance=self.cov.copy(),
            driven_by="vio" if accepted else driver,
            vio_age=self.vio_age,
            correction=pending,
            outage=outage,
            rejected=rejected,
            verdict=verdict,
        )

    def _disagrees(self, vio: Pose) -> None:
        """Measures a followed VIO pose against the dead-reckoned motion since the previous VIO pose
        (robot_localization's Mahalanobis test); a disagreement is counted, never acted on."""
        if self.gate is None:
            return
        g = self.gate.pose
        nu = (vio[0] - g[0], vio[1] - g[1], wrap_scalar(vio[2] - g[2]))
        # S = model + floor ⪰ floor, so νᵀS⁻¹ν ≤ νᵀ floor⁻¹ ν: within the gate under the floor alone
        # means within it under S (most poses; S is then not needed).
        f = self.gate_floor_diag
        d2 = nu[0] * nu[0] / f[0] + nu[1] * nu[1] / f[1] + nu[2] * nu[2] / f[2]
        if d2 > self.cfg.gate_sigma**2:
            S = self.gate.covariance(self._thetas(), intercept=self.models["learned"].label_noise)
            S[np.diag_indices(3)] += f
            try:
                d2 = float(np.dot(nu, np.linalg.solve(S, nu)))
            except np.linalg.LinAlgError:
                d2 = math.inf
        self.last_d2 = d2
        bad = d2 > self.cfg.gate_sigma**2
        self.disagreements += bad
        self._recent.append(bad)

    def _first(self, t: float, vio: Pose | None, driver: str, verdict: str) -> FusedEstimate:
        self.t = t
        if vio is not None:
            self.pose, self.t_good, self.following, self._vio_last = vio, t, True, vio
            self.vio_prev, self.t_vio_prev = vio, t
            self.gate = Propagation(vio, len(DEAD_RECKONING), self.dt)
            self.cov = self._p_vio()
        else:  # no VIO yet: the odom frame starts at the origin, dead-reckoned
            self.pose = (0.0, 0.0, 0.0)
            self.dr = Propagation(self.pose, len(DEAD_RECKONING), self.dt)
            self.cov = np.zeros((3, 3))
        self.in_outage = vio is None
        return FusedEstimate(
            pose=self.pose,
            delta=(0.0, 0.0, 0.0),
            covariance=self.cov.copy(),
            driven_by="vio" if vio is not None else driver,
            vio_age=self.vio_age,
            correction=(0.0, 0.0, 0.0) if vio is not None else None,
            outage=vio is None,
            rejected=False,
            verdict=verdict,
        )

    def _follow(self, t: float, vio: Pose, delta: Pose, kind: int, dt_s: float, k: int) -> tuple[Pose, Pose]:
        """An accepted VIO pose: move with VIO, remove part of the difference. Returns the correction
        still pending (odom frame) and the step's motion without the correction."""
        c = self.cfg
        assert self.pose is not None
        resumed = not (self.following and self._vio_last is not None)
        if not resumed:
            assert self._vio_last is not None
            vio_step = relative_scalar(self._vio_last, vio)
            motion = vio_step
            pre = compose_scalar(self.pose, vio_step)
            p0 = self.progress
            p1 = 1.0 if p0 >= 1.0 else min(1.0, p0 + _progress(c, dt_s, math.hypot(vio_step[0], vio_step[1])))
            frac = 1.0 if p0 >= 1.0 else (p1 - p0) / (1.0 - p0)
            self.progress = p1
        elif self.t_good is None or self._continuous():
            # The first VIO pose ever accepted (the odom frame had started at the origin, without VIO),
            # or VIO's own line ran on through the gap (judged against a pose the fused odometry
            # followed): what separates them is the dead-reckoning's error, so the fused pose
            # re-anchors on VIO.
            motion = self._dead_reckon(delta, kind, dt_s, k)
            self.reanchors += 1
            self.pose, self.progress = vio, 1.0
            self.t_good, self._vio_last, self.following, self.dr, self.walk = t, vio, True, None, None
            self.cov = self._p_vio()
            return (0.0, 0.0, 0.0), motion
        else:  # the first accepted pose after dead-reckoning: still dead-reckoned; the correction begins next
            motion = self._dead_reckon(delta, kind, dt_s, k)  # its pose and covariance: the outage's end
            pre = self.pose
            self.progress, frac = 0.0, 0.0
        err = relative_scalar(pre, vio)  # what is left to correct, in the fused frame
        step = [frac * err[0], frac * err[1], frac * err[2]]
        lin, ang = math.hypot(step[0], step[1]), abs(step[2])
        cap = min(
            1.0,
            c.max_correction_speed * dt_s / lin if lin > 0 else 1.0,
            c.max_correction_rate * dt_s / ang if ang > 0 else 1.0,
        )
        pose = compose_scalar(pre, (cap * step[0], cap * step[1], cap * step[2]))
        left = relative_scalar(pose, vio)
        if math.hypot(left[0], left[1]) < c.done_xy and abs(left[2]) < c.done_theta:
            pose, self.progress = vio, 1.0
        self.pose = pose
        self.t_good, self._vio_last, self.following, self.dr, self.walk = t, vio, True, None, None
        pending = (pose[0] - vio[0], pose[1] - vio[1], wrap_scalar(pose[2] - vio[2]))
        if not resumed:
            self.cov = self._p_vio() + np.diag(np.square(pending))
        return pending, motion

    def _continuous(self) -> bool:
        """Whether the accepted VIO pose was judged against one at or before the last followed pose."""
        f = self.check.judged_from
        return f is not None and self.t_good is not None and f <= self.t_good + 1e-9

    def _dead_reckon(self, delta: Pose, kind: int, elapsed: float, k: int) -> Pose:
        """One dead-reckoned step (delta covers k sample periods) after `elapsed` seconds."""
        assert self.pose is not None
        if self.dr is None:  # following stopped: propagate from the covariance we had
            self.dr = Propagation(self.pose, len(DEAD_RECKONING), self.dt)
            self.dr.inject(self.cov)
            self.walk, self.walk_p = RateWalk(self.pose), self.rate_var
        self.following = False
        self.pose = self.dr.step(delta, kind)
        P = self.dr.covariance(self._thetas(), intercept=self._noise())
        if self.walk is not None:
            self.walk.step(self.pose, elapsed, k * self.dt if kind == 0 else 0.0)
            P += self.walk.covariance(self.pose, self.walk_p, self.rate_walk)
        self.cov = cap_heading(P)
        return delta

    # -- status and persistence ----------------------------------------------------------------
    def status(self) -> dict:
        return {
            "outage": self.in_outage,
            "vio_age": self.vio_age,
            "rejections": self.rejections,
            "rejected": dict(self.rejected_by),
            "outages": self.outages,
            "correcting": self.following and self.progress < 1.0,
            "labels": self.check.status(),
            "dr_disagreement": self.disagreement(),
            "disagreements": self.disagreements,
            "reanchors": self.reanchors,
        }

    def state(self) -> dict:
        """Everything needed to continue exactly (restart safety); JSON-able."""
        prop = lambda p: None if p is None else p.state()  # noqa: E731
        pose = lambda p: None if p is None else list(p)  # noqa: E731
        return {
            "cfg": self.cfg.to_dict(),
            "pose": pose(self.pose),
            "cov": self.cov.ravel().tolist(),
            "t": self.t,
            "n": self.n,
            "t_good": self.t_good,
            "vio_prev": pose(self.vio_prev),
            "t_vio_prev": self.t_vio_prev,
            "vio_last": pose(self._vio_last),
            "gate": prop(self.gate),
            "dr": prop(self.dr),
            "walk": None if self.walk is None else self.walk.state(),
            "walk_p": self.walk_p,
            "following": self.following,
            "progress": self.progress,
            "in_outage": self.in_outage,
            "rejections": self.rejections,
            "rejected_by": dict(self.rejected_by),
            "outages": self.outages,
            "disagreements": self.disagreements,
            "reanchors": self.reanchors,
        }

    def restore(self, d: dict) -> None:
        """Continue from state() (the caller validated its types; values are checked here). The label
        check's learned scales are restored separately (check_state: they change slowly)."""
        tup = lambda v: None if v is None else (float(v[0]), float(v[1]), float(v[2]))  # noqa: E731
        prop = lambda v: None if v is None else Propagation.from_state(v)  # noqa: E731
        cov = np.asarray(d["cov"], dtype=float).reshape(3, 3)
        if not np.all(np.isfinite(cov)):
            raise ValueError("fused state: non-finite covariance")
        self.pose, self.cov, self.t, self.t_good = tup(d["pose"]), cov, d["t"], d["t_good"]
        self.n = int(d.get("n", 0))
        self.vio_prev, self.t_vio_prev = tup(d["vio_prev"]), d["t_vio_prev"]
        self._vio_last = tup(d["vio_last"])
        self.gate, self.dr = prop(d["gate"]), prop(d["dr"])
        walk = d.get("walk")  # absent in states saved before it existed: no bias-walk term for that outage
        self.walk = None if walk is None else RateWalk.from_state(walk)
        self.walk_p = float(d.get("walk_p", 0.0))
        if not (math.isfinite(self.walk_p) and self.walk_p >= 0.0):
            raise ValueError("fused state: bad walk_p")
        self.following = bool(d["following"])
        self.progress = float(d["progress"])
        self.in_outage = bool(d["in_outage"])
        self.rejections, self.outages = int(d["rejections"]), int(d["outages"])
        self.rejected_by = collections.Counter({str(k): int(v) for k, v in dict(d.get("rejected_by", {})).items()})
        self.disagreements = int(d.get("disagreements", 0))
        self.reanchors = int(d.get("reanchors", 0))
        self.check.reset_stream()
        if self.following and self._vio_last is None:
            raise ValueError("fused state: following without a VIO pose")


def _progress(c: FusedConfig, dt_s: float, ds: float) -> float:
    """Progress of a correction over one step of dt_s seconds and ds metres of VIO motion."""
    p = 0.0
    if c.converge_time is not None:
        p += dt_s / c.converge_time
    if c.converge_distance is not None:
        p += ds / c.converge_distance
    return p

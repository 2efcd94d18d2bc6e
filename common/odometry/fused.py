"""One odometry a robot can drive on: VIO while it is healthy, the learned δx while it is not, and a
hand-over between them that never jumps (REP-105: the odom frame is continuous).

Pure code (no Zenoh): FusedOdometry.step() is fed one sample at a time — sensor time, the VIO pose
if the sample has a valid one, the dead-reckoning step (the learned δx, or the wheel δ when no model
is loaded) — and returns the fused estimate. The inference service runs it; tests script it.

**Health of VIO.** A VIO pose is *accepted* when the sample's label is valid and its motion since
the previous VIO pose agrees with the dead-reckoned motion over the same interval: the innovation
ν = VIO − (previous VIO ⊞ dead-reckoned steps) is gated by its Mahalanobis distance
√(νᵀ S⁻¹ ν) ≤ ``gate_sigma``, S the dead-reckoning error model's covariance of that interval plus
the VIO noise of its two ends (both from common/odometry/error_model.py), as robot_localization
gates a measurement. A rejected pose is counted; after a rejection VIO must deliver consistent
steps for ``requalify`` seconds before it is followed again (a relocalisation jump is then handed
over like the end of an outage, not copied into the odom frame). Without an accepted pose for more
than ``stale_after`` seconds VIO is in an *outage* (``outage`` is true: the gyro-bias estimate is
frozen, the metrics count outage time).

**Following, dead-reckoning, converging.** On an accepted sample the fused pose moves with VIO's
own relative motion; if it differs from VIO (after dead-reckoning) the difference c = fused⁻¹ ⊞ VIO
is removed gradually: a progress p goes from 0 to 1 over ``converge_time`` seconds and/or
``converge_distance`` metres of VIO motion, each step applies the fraction Δp / (1 − p) of what is
left, and no step corrects faster than ``max_correction_speed`` / ``max_correction_rate``. The first
accepted sample after dead-reckoning applies nothing (its ``correction`` is the whole error at the
end of the outage). On a sample without an accepted VIO pose the fused pose is the previous one ⊞
the dead-reckoning step: the odom frame never jumps, whatever VIO does.

**Covariance.** Following VIO: diag(vio_std²) plus the square of what is still to be corrected.
Dead-reckoning: the covariance when it began, propagated with its lever arm, plus the error model
of each step's source propagated through the integration (common/odometry/error_model.Propagation),
plus the VIO noise of the pose it will be compared with, plus the heading-rate error of the gyro-bias
estimate frozen for the outage (error_model.RateWalk: the estimate's own variance when dead-reckoning
began, ``rate_var``, and the estimator's bias random walk, ``rate_walk``, on the learned steps, whose
heading is the compensated gyro's); lost samples add the motion the robot could have made (its
velocity limits) in the time they cover.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from odomlearn.common.odometry.error_model import ErrorModel, Propagation, RateWalk, cap_heading
from odomlearn.common.odometry.se2 import compose_scalar, relative_scalar, wrap_scalar
from odomlearn.common.wire.channels import DT

__all__ = ["FusedConfig", "FusedOdometry", "FusedEstimate", "DRIVERS", "DEAD_RECKONING"]

#: What drives a fused message (Odometry.driven_by).
DRIVERS = ("vio", "learned", "wheel")
#: The dead-reckoning sources, in Propagation kind order.
DEAD_RECKONING = ("learned", "wheel")

Pose = tuple[float, float, float]


@dataclass(frozen=True)
class FusedConfig:
    """Hand-over settings (configuration, not fitted)."""

    stale_after: float = 0.5  # [s] without an accepted VIO pose: an outage
    gate_sigma: float = 5.0  # Mahalanobis gate of a VIO step [standard deviations, 3 DOF]
    gate_floor_xy: float = 0.002  # [m] noise assumed at least for each VIO pose in the gate …
    gate_floor_theta: float = 0.002  # [rad] … so that a fit that became too confident cannot reject good poses
    requalify: float = 0.4  # [s] of consistent VIO steps after a rejection before VIO is followed again
    converge_time: float | None = 4.0  # [s] a correction is spread over this much time …
    converge_distance: float | None = None  # [m] … and/or over this much VIO motion (None: not used)
    max_correction_speed: float = 0.1  # [m/s] no correction step is faster than this …
    max_correction_rate: float = 0.1  # [rad/s] … or turns faster than this
    done_xy: float = 1e-4  # [m] a correction smaller than this is complete
    done_theta: float = 1e-4  # [rad]
    vio_std_xy: float = 0.01  # [m] std of a followed VIO pose (the published covariance)
    vio_std_theta: float = 0.01  # [rad]

    def __post_init__(self) -> None:
        if self.converge_time is None and self.converge_distance is None:
            raise ValueError("set converge_time and/or converge_distance")
        for name in ("stale_after", "gate_sigma", "requalify", "max_correction_speed", "max_correction_rate"):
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
    rejected: bool  # this sample's VIO pose failed the gate


class FusedOdometry:
    """The hand-over state machine (module docstring). models: the error model of each
    dead-reckoning source (DEAD_RECKONING order). v_max, w_max: the robot's velocity limits, for
    the motion lost samples may hide."""

    def __init__(
        self,
        cfg: FusedConfig | None,
        models: dict[str, ErrorModel],
        *,
        v_max: float,
        w_max: float,
        dt: float = DT,
        rate_walk: float = 0.0,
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
        self.rejections = 0
        self.outages = 0  # outages begun
        self.last_d2 = 0.0  # squared Mahalanobis distance of the last gated VIO pose (a bound when small)
        self.reset()

    def reset(self) -> None:
        """Forget everything: the next sample anchors the fused pose (a new stream, a new odom frame)."""
        self.pose: Pose | None = None
        self.cov = np.zeros((3, 3))
        self.t: float | None = None  # sensor time of the last sample
        self.t_good: float | None = None  # of the last accepted VIO pose
        self.vio_prev: Pose | None = None  # the last valid VIO pose received (the gate's reference)
        self.t_vio_prev: float | None = None
        self.gate: Propagation | None = None  # dead-reckoned since vio_prev
        self.dr: Propagation | None = None  # dead-reckoned since following stopped (None: following)
        self.walk: RateWalk | None = None  # the frozen bias estimate's error over dr
        self.walk_p = 0.0  # rate_var when dr began
        self.following = False  # the previous sample was an accepted VIO pose
        self.trusted = True  # False after a rejection until VIO has requalified
        self.qualify = 0.0  # [s] of consistent VIO since the last rejection
        self.progress = 1.0  # of the current correction, 0 … 1
        self._vio_last: Pose | None = None  # the last accepted VIO pose
        self.in_outage = False

    # -- helpers -----------------------------------------------------------------------------
    def _thetas(self) -> list[np.ndarray]:
        return [self.models[k].theta for k in DEAD_RECKONING]

    def _noise(self) -> np.ndarray:
        """Label noise of one VIO pose: half the fitted two-ended constants of the learned model."""
        return 0.5 * self.models["learned"].label_noise

    def lost_motion(self, n: int) -> np.ndarray:
        """Covariance of the motion n lost samples may hide: uniform within the velocity limits."""
        span = n * self.dt
        xy, th = (self.v_max * span) ** 2 / 3.0, (self.w_max * span) ** 2 / 3.0
        return cap_heading(np.diag([xy, xy, th]))

    @property
    def vio_age(self) -> float | None:
        return None if self.t_good is None or self.t is None else max(0.0, self.t - self.t_good)

    # -- the step ------------------------------------------------------------------------------
    def step(self, t: float, vio: Pose | None, delta, driver: str, missing: int = 0) -> FusedEstimate:
        """One sample at sensor time t [s]: vio the VIO pose if the sample's label is valid (else
        None), delta the dead-reckoning step of source `driver` ("learned" or "wheel"), missing the
        number of samples lost just before this one."""
        if driver not in DEAD_RECKONING:
            raise ValueError(f"driver must be one of {DEAD_RECKONING}, got {driver!r}")
        kind = DEAD_RECKONING.index(driver)
        c = self.cfg
        delta = (float(delta[0]), float(delta[1]), float(delta[2]))
        if self.pose is None:
            return self._first(t, vio, driver)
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
            vio = (float(vio[0]), float(vio[1]), wrap_scalar(float(vio[2])))
            consistent = True
            if self.gate is not None:
                g = self.gate.pose
                nu = (vio[0] - g[0], vio[1] - g[1], wrap_scalar(vio[2] - g[2]))
                # S = model + floor ⪰ floor, so νᵀS⁻¹ν ≤ νᵀ floor⁻¹ ν: within the gate under the floor
                # alone means within it under S (most poses; S is then not needed).
                f = self.gate_floor_diag
                d2 = nu[0] * nu[0] / f[0] + nu[1] * nu[1] / f[1] + nu[2] * nu[2] / f[2]
                if d2 > c.gate_sigma**2:
                    S = self.gate.covariance(self._thetas(), intercept=self.models["learned"].label_noise)
                    S[np.diag_indices(3)] += f
                    try:
                        d2 = float(np.dot(nu, np.linalg.solve(S, nu)))
                    except np.linalg.LinAlgError:
                        d2 = math.inf
                self.last_d2 = d2
                consistent = d2 <= c.gate_sigma**2
            if not consistent:
                rejected = True
                self.rejections += 1
                self.trusted, self.qualify = False, 0.0
            elif not self.trusted:
                self.qualify += max(t - self.t_vio_prev, 0.0) if self.t_vio_prev is not None else 0.0
                self.trusted = self.qualify >= c.requalify - 1e-9
            accepted = consistent and self.trusted
            self.vio_prev, self.t_vio_prev = vio, t
            self.gate = Propagation(vio, len(DEAD_RECKONING), self.dt)
        if accepted:
            assert vio is not None
            pending, motion = self._follow(t, vio, delta, dt_s)
        else:
            pending, motion = None, self._dead_reckon(delta, kind, self.dt * (missing + 1))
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
        )

    def _first(self, t: float, vio: Pose | None, driver: str) -> FusedEstimate:
        self.t = t
        if vio is not None:
            vio = (float(vio[0]), float(vio[1]), wrap_scalar(float(vio[2])))
            self.pose, self.t_good, self.following, self._vio_last = vio, t, True, vio
            self.vio_prev, self.t_vio_prev = vio, t
            self.gate = Propagation(vio, len(DEAD_RECKONING), self.dt)
            self.cov = self.P_vio.copy()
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
        )

    def _follow(self, t: float, vio: Pose, delta: Pose, dt_s: float) -> tuple[Pose, Pose]:
        """An accepted VIO pose: move with VIO, remove part of the difference. Returns the correction
        still pending (odom frame) and the step's motion without the correction."""
        c = self.cfg
        assert self.pose is not None
        if self.following and self._vio_last is not None:
            vio_step = relative_scalar(self._vio_last, vio)
            motion = vio_step
            pre = compose_scalar(self.pose, vio_step)
            p0 = self.progress
            p1 = 1.0 if p0 >= 1.0 else min(1.0, p0 + _progress(c, dt_s, math.hypot(vio_step[0], vio_step[1])))
            frac = 1.0 if p0 >= 1.0 else (p1 - p0) / (1.0 - p0)
            self.progress = p1
        else:  # the first accepted pose after dead-reckoning: the correction begins at the next one
            motion = delta
            pre = compose_scalar(self.pose, delta)
            self.progress, frac = 0.0, 0.0
        err = relative_scalar(pre, vio)  # what is left to correct, in the fused frame
        step = [frac * err[0], frac * err[1], frac * err[2]]
        lin, ang = math.hypot(step[0], step[1]), abs(step[2])
        k = min(
            1.0,
            c.max_correction_speed * dt_s / lin if lin > 0 else 1.0,
            c.max_correction_rate * dt_s / ang if ang > 0 else 1.0,
        )
        pose = compose_scalar(pre, (k * step[0], k * step[1], k * step[2]))
        left = relative_scalar(pose, vio)
        if math.hypot(left[0], left[1]) < c.done_xy and abs(left[2]) < c.done_theta:
            pose, self.progress = vio, 1.0
        self.pose = pose
        self.t_good, self._vio_last, self.following, self.dr, self.walk = t, vio, True, None, None
        pending = (pose[0] - vio[0], pose[1] - vio[1], wrap_scalar(pose[2] - vio[2]))
        self.cov = self.P_vio + np.diag(np.square(pending))
        return pending, motion

    def _dead_reckon(self, delta: Pose, kind: int, w: float) -> Pose:
        assert self.pose is not None
        if self.dr is None:  # following stopped: propagate from the covariance we had
            self.dr = Propagation(self.pose, len(DEAD_RECKONING), self.dt)
            self.dr.inject(self.cov)
            self.walk, self.walk_p = RateWalk(self.pose), self.rate_var
        self.following = False
        self.pose = self.dr.step(delta, kind)
        P = self.dr.covariance(self._thetas(), intercept=self._noise())
        if self.walk is not None:
            self.walk.step(self.pose, w, self.dt if kind == 0 else 0.0)
            P += self.walk.covariance(self.pose, self.walk_p, self.rate_walk)
        self.cov = cap_heading(P)
        return delta

    # -- status and persistence ----------------------------------------------------------------
    def status(self) -> dict:
        return {
            "outage": self.in_outage,
            "vio_age": self.vio_age,
            "trusted": self.trusted,
            "rejections": self.rejections,
            "outages": self.outages,
            "correcting": self.following and self.progress < 1.0,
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
            "t_good": self.t_good,
            "vio_prev": pose(self.vio_prev),
            "t_vio_prev": self.t_vio_prev,
            "vio_last": pose(self._vio_last),
            "gate": prop(self.gate),
            "dr": prop(self.dr),
            "walk": None if self.walk is None else self.walk.state(),
            "walk_p": self.walk_p,
            "following": self.following,
            "trusted": self.trusted,
            "qualify": self.qualify,
            "progress": self.progress,
            "in_outage": self.in_outage,
            "rejections": self.rejections,
            "outages": self.outages,
        }

    def restore(self, d: dict) -> None:
        """Continue from state() (the caller validated its types; values are checked here)."""
        tup = lambda v: None if v is None else (float(v[0]), float(v[1]), float(v[2]))  # noqa: E731
        prop = lambda v: None if v is None else Propagation.from_state(v)  # noqa: E731
        cov = np.asarray(d["cov"], dtype=float).reshape(3, 3)
        if not np.all(np.isfinite(cov)):
            raise ValueError("fused state: non-finite covariance")
        self.pose, self.cov, self.t, self.t_good = tup(d["pose"]), cov, d["t"], d["t_good"]
        self.vio_prev, self.t_vio_prev = tup(d["vio_prev"]), d["t_vio_prev"]
        self._vio_last = tup(d["vio_last"])
        self.gate, self.dr = prop(d["gate"]), prop(d["dr"])
        walk = d.get("walk")  # absent in states saved before it existed: no bias-walk term for that outage
        self.walk = None if walk is None else RateWalk.from_state(walk)
        self.walk_p = float(d.get("walk_p", 0.0))
        if not (math.isfinite(self.walk_p) and self.walk_p >= 0.0):
            raise ValueError("fused state: bad walk_p")
        self.following, self.trusted = bool(d["following"]), bool(d["trusted"])
        self.qualify, self.progress = float(d["qualify"]), float(d["progress"])
        self.in_outage = bool(d["in_outage"])
        self.rejections, self.outages = int(d["rejections"]), int(d["outages"])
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

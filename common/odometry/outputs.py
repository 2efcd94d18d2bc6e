"""Every odometry the inference service publishes, per sample, as pure code (no Zenoh, no torch).

    corrected  the learned δx (the kinematic fallback, flagged, while no model can predict), open-loop
    wheel      the robot description's stock wheel odometry, open-loop
    ekf        the planar EKF baseline (common/odometry/ekf.py), open-loop
    fused      VIO while healthy, the learned δx through outages (common/odometry/fused.py)

All start at the first VIO pose seen (the origin if the first sample has none); a new stream (a
restarted bridge: a new odom frame) starts them afresh.

**Gaps** (lost samples; one rule for every source): up to ``FusedConfig.bridge_gap`` seconds are
bridged at the sample's own velocity (each source's step covers the lost sample periods too: the
learned and wheel δ scaled, the EKF predicting over them) and every covariance adds the motion the
robot could have made meanwhile (its velocity limits). A longer gap is never integrated across:
the open-loop sources restart from the sample's VIO pose if it has one that the label check does not
refuse (``gap_restarts``), else hold their pose (``gap_holds``), their covariance grown the same
way; the fused odometry holds and hands over to VIO when it is accepted again. The covariance of the corrected, wheel
and EKF odometries is their online-fitted error model (common/odometry/error_model.py) propagated
from the anchor (the EKF's own P is not published: its process noise is tuned for its path, and its
σ is metres for centimetres of error); the fits use only VIO poses the fused odometry accepted (a
VIO jump never enters them). The corrected and EKF odometries, whose headings are the compensated
gyro's, add for every outage they crossed the heading drift of the bias estimate frozen there
(error_model.OutageWalks: the walk under way and the ended ones), with the terms of the frozen-bias
fit (common/odometry/frozen_bias.py), as the fused odometry does.
The gyro-bias estimator (common/odometry/gyro_bias.py) is fed the same accepted VIO headings and is
frozen while VIO is out; its estimate before each sample compensates that sample's wz for the EKF (and,
in the service, for the model's window), as everywhere else (docs/model.md).

state() / restore() carry everything across a restart of the service (saved as JSON by the node):
poses, propagations (covariances), the EKF, the error-model fits, the fused state machine and the
bias estimate. A restored state applies only to the stream it was saved from, and only if the
first new sample follows it; samples lost in between add the motion they may hide to every
covariance (the robot's velocity limits), they are never invented.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from odomlearn.common.odometry.ekf import EkfNoise, PlanarEkf
from odomlearn.common.odometry.error_model import (
    LEARNED_PRIOR,
    WHEEL_PRIOR,
    ErrorModel,
    ErrorModelConfig,
    OutageWalks,
    Propagation,
    publishable,
)
from odomlearn.common.odometry.frozen_bias import FrozenBiasFit
from odomlearn.common.odometry.fused import FusedConfig, FusedOdometry
from odomlearn.common.odometry.gyro_bias import GyroBiasConfig, GyroBiasEstimator, compensate
from odomlearn.common.odometry.kinematics import gyro_wheel_step
from odomlearn.common.odometry.label_check import OK, UNKNOWN, LabelCheckConfig
from odomlearn.common.odometry.robot import RobotDescription
from odomlearn.common.odometry.se2 import as_tuple, relative_scalar

log = logging.getLogger(__name__)

__all__ = ["Estimate", "Odometries", "STATE_FORMAT"]

Pose = tuple[float, float, float]
STATE_FORMAT = 1
_LEARNED, _KINEMATIC = 0, 1  # Propagation kinds of the corrected odometry's steps (model, gyro-wheel fallback)


@dataclass(frozen=True)
class Estimate:
    """One source's estimate for one sample (the fields of an Odometry message)."""

    source: str  # common/wire/keys.ODOM_SOURCES
    pose: Pose
    delta: Pose
    covariance: np.ndarray  # 3×3 (x, y, θ)
    fallback: bool = False
    driven_by: str | None = None  # fused only
    vio_age: float | None = None  # fused only
    correction: Pose | None = None  # fused only


class Odometries:
    """The four odometries of one robot (module docstring)."""

    def __init__(
        self,
        robot: RobotDescription,
        *,
        ekf_noise: EkfNoise | None = None,
        gyro_bias: float = 0.0,
        fused: FusedConfig | None = None,
        error_model: ErrorModelConfig | None = None,
        bias: GyroBiasConfig | None = None,
        check: LabelCheckConfig | None = None,
    ) -> None:
        self.robot = robot
        self.dt = robot.sample_period
        self.ekf_noise, self.gyro_bias = ekf_noise or EkfNoise(), gyro_bias
        self.em_cfg = error_model or ErrorModelConfig(dt=self.dt)
        self.fused_cfg = fused or FusedConfig()
        self.bias_cfg = bias or GyroBiasConfig()
        self.check_cfg = check or LabelCheckConfig()
        # Without limits in the description, the paper's indoor limits bound the motion lost samples hide.
        lim = robot.limits
        self.v_max, self.w_max = (lim.v_max, lim.w_max) if lim is not None else (0.4, 1.0)
        self.lost_samples = 0
        self.integrated = 0  # samples whose motion every odometry holds (this process, since start)
        self.gap_restarts = self.gap_holds = 0
        self.restored = False
        self._fresh()

    def _rate_walk(self) -> float:
        """[rad²/s³] the gyro-bias random walk the estimator assumes: a frozen estimate drifts by it."""
        return self.bias_cfg.bias_walk**2

    def _fresh(self) -> None:
        self.stream: int | None = None
        self.seq: int | None = None
        self.stamp: int | None = None
        self.models = _fresh_models(self.em_cfg)
        self.fused = self._fused_machine(self.models)
        self.bias = GyroBiasEstimator(self.bias_cfg, self.dt)
        self.frozen = FrozenBiasFit(self.bias_cfg)
        self.corrected: Propagation | None = None
        self.wheel: Propagation | None = None
        self.ekf: PlanarEkf | None = None
        self.ekf_prop: Propagation | None = None  # the EKF's path as steps: its fitted covariance
        # The frozen-bias heading terms of the open-loop sources whose heading is the compensated gyro's.
        self.walks = {"model": OutageWalks(), "ekf": OutageWalks()}

    def _fused_machine(self, models: dict[str, ErrorModel]) -> FusedOdometry:
        return FusedOdometry(
            self.fused_cfg,
            models,
            v_max=self.v_max,
            w_max=self.w_max,
            dt=self.dt,
            rate_walk=self._rate_walk(),
            check=self.check_cfg,
        )

    # -- per sample ----------------------------------------------------------------------------
    def fallback_delta(self, u_comp) -> Pose:
        """The step the corrected and fused odometries take when no model can predict (no snapshot yet,
        its window filling, an implausible prediction): the gyro-wheel prior of the bias-compensated
        sample, i.e. what an untrained model predicts (its last layer starts at zero). Not the raw
        wheel δ: the wheels' heading drifts (a skid-steer robot's effective track changes with the
        floor), and an open-loop odometry keeps every early heading error for good."""
        return gyro_wheel_step(float(u_comp[0]), float(u_comp[1]), float(u_comp[7]), self.dt)

    def step(
        self,
        stream: int,
        seq: int,
        stamp: int,
        u,
        label: Pose | None,
        d_model: Pose | None,
        d_wheel: Pose | None = None,
    ) -> Iterator[Estimate]:
        """One accepted (in-order) sample: u the 8 channels, label the VIO pose or None, d_model the
        learned δx or None when no model could predict it (the corrected odometry then takes the
        kinematic fallback, flagged: see fallback_delta), d_wheel the sample's wheel δ if the caller
        has it already. Yields the estimates in publishing order — the
        corrected one as soon as it is known, then the fused one, then wheel and EKF — and must be
        run to its end."""
        if self.stream is not None and stream != self.stream:
            log.info("new stream %d (was %d): every odometry starts afresh", stream, self.stream)
            self._fresh()
        missing = 0 if self.seq is None else max(seq - self.seq - 1, 0)
        self.stream, self.seq, self.stamp = stream, seq, stamp
        self.integrated += 1
        t = stamp * 1e-9
        if d_wheel is None:
            d_wheel = self.robot.wheel_step(u[0], u[1])
        fallback = d_model is None
        b_applied = self.bias.bias
        u_comp = compensate(u, b_applied)  # wz − the estimate before this sample: the EKF's input
        d_corr = self.fallback_delta(u_comp) if d_model is None else as_tuple(d_model)
        zero = (0.0, 0.0, 0.0)
        first = self.corrected is None
        if first:  # anchor every odometry at the first VIO pose seen (the origin until there is one)
            self._anchor(label or zero)
        assert self.corrected is not None and self.wheel is not None and self.ekf is not None
        k = self.fused.bridged(missing)  # sample periods this step covers (1: a gap too long, held)
        if missing:
            self.lost_samples += missing
            lost = self.fused.lost_motion(missing)
            for m in self.models.values():
                m.reset_windows()
        # What an outage beginning now freezes with the estimate: its error variance and the bias walk,
        # as measured by acting out freezes while VIO is healthy (the configured ones until fitted).
        self.fused.rate_var = self.frozen.k * self.bias.std**2
        self.fused.rate_walk = self.frozen.q
        # The label check (inside the fused odometry) compares VIO with the wheels' speed and the gyro.
        sensor = (0.5 * (float(u[0]) + float(u[1])), float(u_comp[7]))
        never_vio = self.fused.t_good is None  # no VIO pose accepted yet: the odom frame is a placeholder
        fe = self.fused.step(t, label, d_corr, "wheel" if fallback else "learned", missing, sensor=sensor)
        restart = None
        if missing and k == 1:  # a gap too long to bridge: restart from this VIO pose, or hold
            if label is not None and fe.verdict in (OK, UNKNOWN):
                restart, self.gap_restarts = label, self.gap_restarts + 1
            else:
                self.gap_holds += 1
        if restart is None and never_vio and not first and label is not None and fe.driven_by == "vio":
            restart = label  # the first VIO pose accepted: the open-loop sources start there, not at the origin
        if restart is not None:
            self._anchor(restart)
        elif missing:
            self.corrected.inject(lost)
            self.wheel.inject(lost)
            self.ekf.inject(lost)
            assert self.ekf_prop is not None
            self.ekf_prop.inject(lost)
        scaled = lambda d: d if k == 1 else (d[0] * k, d[1] * k, d[2] * k)  # noqa: E731
        moved = not first and restart is None
        # The bias estimate freezes for an outage: the gyro headings drift; what it cost stays after.
        self.walks["model"].update(fe.outage, self.corrected.pose, self.fused.rate_var, self.fused.rate_walk)
        self.walks["ekf"].update(fe.outage, as_tuple(self.ekf.pose), self.fused.rate_var, self.fused.rate_walk)
        if moved:
            self.corrected.step(scaled(d_corr), _KINEMATIC if fallback else _LEARNED)
            self.walks["model"].step(self.corrected.pose, k * self.dt, 0.0 if fallback else k * self.dt)
        yield Estimate("model", self.corrected.pose, scaled(d_corr) if moved else zero, self._cov_corrected(), fallback)
        yield Estimate(
            "fused",
            fe.pose,
            fe.delta,
            publishable(fe.covariance),
            fallback=fe.driven_by == "wheel",
            driven_by=fe.driven_by,
            vio_age=fe.vio_age,
            correction=fe.correction,
        )
        good = label if fe.driven_by == "vio" else None  # only what the fused odometry accepted
        self.bias.frozen = fe.outage
        self.bias.update(u, None if good is None else good[2], contiguous=missing == 0)
        self.frozen.update(  # the corrected odometry's heading step, as if the estimate had frozen earlier
            t,
            float(d_corr[2]),
            b_applied,
            self.dt,
            None if good is None else good[2],
            self.bias.bias,
            self.bias.std**2,
            contiguous=missing == 0,
        )
        if not moved:
            yield Estimate("wheel", self.wheel.pose, zero, self._cov_wheel())
            yield Estimate("ekf", as_tuple(self.ekf.pose), zero, self._cov_ekf())
            return
        self.models["learned"].observe(t, self.corrected, good, kind=_LEARNED)
        self.wheel.step(scaled(d_wheel))
        self.models["wheel"].observe(t, self.wheel, good)
        yield Estimate("wheel", self.wheel.pose, scaled(d_wheel), self._cov_wheel())
        prev_ekf = as_tuple(self.ekf.pose)
        ekf_pose, _ = self.ekf.step(u_comp, self.dt * k)
        pose = as_tuple(ekf_pose)
        step = relative_scalar(prev_ekf, pose)
        assert self.ekf_prop is not None
        self.ekf_prop.step(step)
        self.walks["ekf"].step(pose, k * self.dt, k * self.dt)
        self.models["ekf"].observe(t, self.ekf_prop, good)
        yield Estimate("ekf", pose, step, self._cov_ekf())

    def _anchor(self, start: Pose) -> None:
        """(Re)start the open-loop odometries at a pose: the first sample's, or after a long gap."""
        self.corrected = Propagation(start, 2, self.dt)
        self.wheel = Propagation(start, 1, self.dt)
        self.ekf = PlanarEkf(self.ekf_noise, self.robot.track_eff, start=start, gyro_bias=self.gyro_bias)
        self.ekf_prop = Propagation(start, 1, self.dt)
        self.walks = {"model": OutageWalks(start), "ekf": OutageWalks(start)}

    def _cov_corrected(self) -> np.ndarray:
        assert self.corrected is not None
        th = [self.models["learned"].theta, self.models["wheel"].theta]
        P = self.corrected.covariance(th, intercept=self.models["learned"].label_noise)
        return publishable(P + self.walks["model"].covariance(self.corrected.pose, self.fused.rate_walk))

    def _cov_ekf(self) -> np.ndarray:
        """The EKF's path under its own fitted error model, like the wheel odometry's: its filter P
        only says what its tuned process noise implies (metres of σ for centimetres of error)."""
        assert self.ekf_prop is not None
        m = self.models["ekf"]
        P = self.ekf_prop.covariance([m.theta], intercept=m.label_noise)
        return publishable(P + self.walks["ekf"].covariance(self.ekf_prop.pose, self.fused.rate_walk))

    def _cov_wheel(self) -> np.ndarray:
        assert self.wheel is not None
        m = self.models["wheel"]
        return publishable(self.wheel.covariance([m.theta], intercept=m.label_noise))

    # -- status --------------------------------------------------------------------------------
    def status(self) -> dict:
        return {
            "fused": self.fused.status(),
            "error_model": {k: m.status() for k, m in self.models.items()},
            "gyro_bias": self.bias.status(),
            "frozen_bias": self.frozen.status(),
            "lost_samples": self.lost_samples,
            "integrated": self.integrated,
            "gap_restarts": self.gap_restarts,
            "gap_holds": self.gap_holds,
            "restored": self.restored,
        }

    # -- persistence ---------------------------------------------------------------------------
    def state(self, models: bool = True) -> dict[str, Any]:
        """JSON-able state of everything ({} before the first sample). models=False leaves out the
        error-model fits: the small part that changes every sample (a service saves it often and
        the whole state now and then; restore() takes the whole, then the newer small part)."""
        if self.corrected is None or self.wheel is None or self.ekf is None:
            return {}
        st = {
            "format": STATE_FORMAT,
            "robot": self.robot.name,
            "stream": self.stream,
            "seq": self.seq,
            "stamp": self.stamp,
            "corrected": self.corrected.state(),
            "wheel": self.wheel.state(),
            "ekf_state": self.ekf.state.tolist(),
            "ekf_cov": self.ekf.full_covariance.ravel().tolist(),
            "fused": self.fused.state(),
            "bias": self.bias.state(),
            "lost_samples": self.lost_samples,
            "ekf_prop": None if self.ekf_prop is None else self.ekf_prop.state(),
            "walks": {k: w.state() for k, w in self.walks.items()},
        }
        if models:
            st["models"] = {k: m.state() for k, m in self.models.items()}
            st["labels"] = self.fused.check.state()
            st["frozen_bias"] = self.frozen.state()
        return st

    def restore(self, raw: dict, recent: dict | None = None) -> None:
        """Continue from state(); recent: a newer state(models=False) of the same stream, applied over
        it (ignored if it is not newer). Raises ValueError (one line) if the state cannot be used."""
        st = _validated(raw)
        saved_models, saved_labels, saved_frozen = st.models, st.labels, st.frozen_bias
        if saved_models is None:
            raise ValueError("no error models in the state")
        if st.robot != self.robot.name:
            raise ValueError(f"saved for robot {st.robot!r}, this is {self.robot.name!r}")
        if recent:
            r = _validated(recent)
            if r.robot == st.robot and r.stream == st.stream and r.seq > st.seq:
                st = r
        try:
            models = {k: ErrorModel.from_state(v) for k, v in saved_models.items()}
            # States saved before the EKF had its own fit: it starts one afresh.
            models = _fresh_models(self.em_cfg, only={"ekf"} - set(models)) | models
            if set(models) != set(_PRIORS):
                raise ValueError("error models missing or unknown")
            fused = self._fused_machine(models)
            fused.restore(st.fused)
            if saved_labels is not None:
                fused.check.restore(saved_labels)
            corrected, wheel = Propagation.from_state(st.corrected), Propagation.from_state(st.wheel)
            ekf = PlanarEkf(self.ekf_noise, self.robot.track_eff, gyro_bias=self.gyro_bias)
            ekf.restore(st.ekf_state, st.ekf_cov)
            bias = GyroBiasEstimator.from_state(st.bias)
            frozen = FrozenBiasFit(self.bias_cfg) if saved_frozen is None else FrozenBiasFit.from_state(saved_frozen)
            frozen.break_link()  # its open probes lost the samples in between: the fit stays
            ekf_prop = (
                Propagation(as_tuple(ekf.pose), 1, self.dt)
                if st.ekf_prop is None
                else Propagation.from_state(st.ekf_prop)
            )
            walks = {k: OutageWalks(corrected.pose) for k in ("model", "ekf")}
            walks |= {k: OutageWalks.from_state(v) for k, v in (st.walks or {}).items()}
            if set(walks) != {"model", "ekf"}:
                raise ValueError("unknown outage walks")
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"inconsistent ({exc})") from None
        self.models, self.fused, self.bias, self.frozen = models, fused, bias, frozen
        self.corrected, self.wheel, self.ekf, self.ekf_prop = corrected, wheel, ekf, ekf_prop
        self.walks = walks
        self.stream, self.seq, self.stamp = st.stream, st.seq, st.stamp
        self.lost_samples = st.lost_samples
        self.restored = True

    def accepts(self, stream: int, seq: int, stamp: int, max_gap_s: float) -> str | None:
        """Whether a restored state may continue with this first sample; None if yes, else why not."""
        if self.stream is None or self.seq is None or self.stamp is None:
            return None
        if stream != self.stream:
            return f"saved for stream {self.stream}, the data is stream {stream}"
        if seq <= self.seq or stamp <= self.stamp:
            return f"saved at seq {self.seq}, the data is at seq {seq} (older)"
        gap = (stamp - self.stamp) * 1e-9
        if gap > max_gap_s:
            return f"saved {gap:.1f} s of sensor time before this sample (more than {max_gap_s:g} s)"
        return None


Finite = Annotated[float, Field(allow_inf_nan=False)]


class SavedState(BaseModel):
    """The saved state's top level, validated before any part of it is used."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    format: Literal[1]
    robot: str
    stream: Annotated[int, Field(ge=0)]
    seq: Annotated[int, Field(ge=0)]
    stamp: Annotated[int, Field(ge=0)]
    corrected: dict[str, Any]
    wheel: dict[str, Any]
    ekf_state: Annotated[list[Finite], Field(min_length=7, max_length=7)]
    ekf_cov: Annotated[list[Finite], Field(min_length=49, max_length=49)]
    models: dict[str, dict[str, Any]] | None = None  # absent in the small, frequent part
    labels: dict[str, Any] | None = None  # the label check's learned scales (the full part only)
    fused: dict[str, Any]
    bias: dict[str, Any]
    lost_samples: Annotated[int, Field(ge=0)] = 0
    # Absent in states saved before they existed (then started afresh):
    ekf_prop: dict[str, Any] | None = None
    walks: dict[str, dict[str, Any]] | None = None
    frozen_bias: dict[str, Any] | None = None  # the full part only


_PRIORS = {"learned": LEARNED_PRIOR, "wheel": WHEEL_PRIOR, "ekf": LEARNED_PRIOR}  # the EKF's heading is the gyro's too


def _fresh_models(cfg: ErrorModelConfig, only: set[str] | None = None) -> dict[str, ErrorModel]:
    """The error models of the open-loop sources (all, or only those named), before any fit."""
    return {k: ErrorModel(p, cfg) for k, p in _PRIORS.items() if only is None or k in only}


def _validated(raw: dict) -> SavedState:
    try:
        return SavedState.model_validate(raw)
    except ValidationError as exc:  # summarised in one line
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ()))
        raise ValueError(f"malformed ({where}: {first.get('msg')})") from None

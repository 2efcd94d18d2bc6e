"""Online gyro (yaw-rate) bias estimation: the one estimator every method uses.

A MEMS gyro's z bias is a turn-on offset (a new one at every power-up) that then random-walks. Any
odometry that integrates the gyro drifts in heading by it, and a learner trained on one session
learns that session's bias. This estimator gives every consumer (the trainer, the inference
service, the EKF baseline, the offline evaluation) the same estimate from the same information:

- **standstill** (always): both wheel speeds below ``still_speed`` for more than ``still_settle``
  consecutive samples; then the gyro reads bias + white noise, and every such sample is a direct
  measurement of the bias;
- **VIO heading** (only while labels are valid and consecutive): the raw gyro integrated since the
  label run began, φ, minus the VIO heading θ drifts at the bias rate. A two-state Kalman filter on
  (d, b) with d = φ − θ − noise, ḋ = b + gyro noise + VIO heading walk, ḃ = bias random walk, keeps
  the link; a label gap, a lost sample or a VIO heading jump (gated) restarts the link (the bias
  and its variance are kept).

State x = (d, b), covariance P (2 × 2), per sample of period dt:

    predict   d ← d + b·dt,  P ← F P Fᵀ + diag(q_d, q_b),  F = [[1, dt], [0, 1]]
              q_d = gyro_noise_density²·dt + vio_yaw_walk²·|v|·dt,  q_b = bias_walk²·dt
    VIO       z = wrap(φ − θ_VIO),  H = (1, 0),  R = vio_yaw_noise²
    still     z = wz,               H = (0, 1),  R = gyro_noise_density² / dt

Both updates are gated at ``gate_sigma`` standard deviations of the innovation. Without VIO, only
the b row is ever updated and the filter is a recursive mean of the standstill samples, shrunk
toward ``initial_bias`` with the turn-on uncertainty ``initial_std``.

Pure numpy/float arithmetic, no torch: the inference service imports it. Sample n is compensated
with the estimate *before* it (from samples 0 … n−1), then fed to the estimator — the order every
consumer can follow, whatever else it decides about the sample first:

    est = GyroBiasEstimator(GyroBiasConfig(), dt)
    u_c = compensate(u, est.bias)    # wz − b: what the network, the prior and the EKF consume
    est.update(u, label_theta)       # then the sample: u the 8 channels, label_theta the VIO yaw or None
    track = estimate_bias(u, label_theta, valid)   # the same, causally over arrays (evaluation)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from odomlearn.common.odometry.kinematics import STILL_SPEED
from odomlearn.common.wire.channels import CHANNELS, DT

__all__ = [
    "GyroBiasConfig",
    "GyroBiasEstimator",
    "BiasTrack",
    "estimate_bias",
    "compensate",
    "WZ",
]

_VL, _VR = CHANNELS.index("v_l"), CHANNELS.index("v_r")
WZ = CHANNELS.index("wz")  # the channel the bias is removed from
_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class GyroBiasConfig:
    """Noise model of the estimator: IMU/VIO datasheet-class numbers, not fitted on any session.

    The defaults are generic MEMS gyro and tracking-camera values, each a little conservative; they
    are configuration (like the EKF's noise), never tuned on test data.
    """

    initial_bias: float = 0.0  # [rad/s] prior mean of a new power-up's bias (the IMU's start-up calibration)
    initial_std: float = 2e-3  # [rad/s] prior std: turn-on bias repeatability after start-up calibration
    bias_walk: float = 3e-5  # [rad/s²/√Hz] bias random walk (rate random walk)
    gyro_noise_density: float = 5e-4  # [rad/s/√Hz] gyro white noise (angle random walk)
    vio_yaw_noise: float = 2e-3  # [rad] white noise of one VIO heading
    vio_yaw_walk: float = 2e-3  # [rad/√m] VIO heading drift per √(distance travelled)
    still_speed: float = STILL_SPEED  # [m/s] both |v_l|, |v_r| below this: a standstill candidate
    still_settle: int = 10  # [samples] candidate standstill samples skipped before they count (0.4 s)
    gate_sigma: float = 4.0  # innovation gate [standard deviations]

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> GyroBiasConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown GyroBiasConfig keys: {sorted(unknown)}")
        return cls(**d)


class GyroBiasEstimator:
    """Streaming estimator; one instance per IMU power-up (per session). See the module docstring.

    update() takes one sample and returns the estimate after it, the one that compensates the *next*
    sample (compensate a sample with ``bias`` read before its update). ``frozen = True`` stops every
    update (the estimate is held, e.g. during a VIO outage); counters keep running.
    """

    def __init__(self, cfg: GyroBiasConfig | None = None, dt: float = DT) -> None:
        self.cfg = cfg or GyroBiasConfig()
        self.dt = float(dt)
        if self.dt <= 0:
            raise ValueError("dt must be positive")
        self.frozen = False
        self._r_still = self.cfg.gyro_noise_density**2 / self.dt
        self._r_vio = self.cfg.vio_yaw_noise**2
        self._q_b = self.cfg.bias_walk**2 * self.dt
        self._q_g = self.cfg.gyro_noise_density**2 * self.dt
        self._q_v = self.cfg.vio_yaw_walk**2 * self.dt
        self.reset()

    def reset(self) -> None:
        """A new power-up: the prior bias, no VIO link, no standstill run, counters zero."""
        c = self.cfg
        self.b = float(c.initial_bias)
        self.p_bb = float(c.initial_std) ** 2
        self._unlink()
        self.still_run = 0
        self.n_samples = 0
        self.n_still = 0  # standstill samples fused
        self.n_vio = 0  # VIO headings fused
        self.rejected_still = 0
        self.rejected_vio = 0
        self.link_restarts = 0

    def _unlink(self) -> None:
        self.linked = False
        self.phi = 0.0  # raw gyro integrated since the link began [rad]
        self.d = 0.0
        self.p_dd = 0.0
        self.p_bd = 0.0

    def _link(self, label_theta: float) -> None:
        """Begin a link at this VIO heading: d is the offset between VIO and the raw gyro integral."""
        self.linked = True
        self.phi = 0.0
        self.d = -float(label_theta)
        self.p_dd = self._r_vio
        self.p_bd = 0.0

    # -- properties -----------------------------------------------------------------------
    @property
    def bias(self) -> float:
        return self.b

    @property
    def std(self) -> float:
        return math.sqrt(max(self.p_bb, 0.0))

    @property
    def still(self) -> bool:
        """True while the last sample counted as a standstill measurement."""
        return self.still_run > self.cfg.still_settle

    # -- the filter -----------------------------------------------------------------------
    def update(self, u, label_theta: float | None = None, *, contiguous: bool = True) -> float:
        """One sample: u the 8 channels (CHANNELS order), label_theta the VIO yaw [rad] if the sample
        has a valid label (None otherwise, and always None where labels must not be used),
        contiguous False if samples were lost just before this one. Returns the bias estimate."""
        self.n_samples += 1
        v_l, v_r, wz = float(u[_VL]), float(u[_VR]), float(u[WZ])
        if not (math.isfinite(v_l) and math.isfinite(v_r) and math.isfinite(wz)):
            self._unlink()
            self.still_run = 0
            return self.b
        if not contiguous:
            self._unlink()
            self.still_run = 0
        c = self.cfg
        if abs(v_l) <= c.still_speed and abs(v_r) <= c.still_speed:
            self.still_run += 1
        else:
            self.still_run = 0
        if self.frozen:
            return self.b
        dt = self.dt
        # Predict: the bias walks; the link offset d integrates it.
        self.p_bb += self._q_b
        if self.linked:
            self.phi += wz * dt
            self.d += self.b * dt
            speed = 0.5 * abs(v_l + v_r)
            self.p_dd += 2.0 * dt * self.p_bd + dt * dt * (self.p_bb - self._q_b) + self._q_g + self._q_v * speed
            self.p_bd += dt * (self.p_bb - self._q_b)
        # VIO heading.
        if label_theta is None or not math.isfinite(label_theta):
            if self.linked:
                self._unlink()
        elif not self.linked:
            self._link(label_theta)
        else:
            nu = (self.phi - float(label_theta) - self.d + math.pi) % _TWO_PI - math.pi
            s = self.p_dd + self._r_vio
            if nu * nu > c.gate_sigma**2 * s:
                self.rejected_vio += 1  # a VIO heading jump (relocalisation): restart the link
                self.link_restarts += 1
                self._link(label_theta)
            else:
                k_d, k_b = self.p_dd / s, self.p_bd / s
                self.d += k_d * nu
                self.b += k_b * nu
                p_dd, p_bd, p_bb = self.p_dd, self.p_bd, self.p_bb
                self.p_dd = p_dd - k_d * p_dd
                self.p_bd = p_bd - k_d * p_bd
                self.p_bb = p_bb - k_b * p_bd
                self.n_vio += 1
        # Standstill: the gyro reads the bias.
        if self.still_run > c.still_settle:
            nu = wz - self.b
            s = self.p_bb + self._r_still
            if nu * nu > c.gate_sigma**2 * s:
                self.rejected_still += 1  # still wheels but turning (slipping, creeping, lifted)
            else:
                k_b = self.p_bb / s
                p_bb, p_bd = self.p_bb, self.p_bd
                self.b += k_b * nu
                self.p_bb = p_bb - k_b * p_bb
                if self.linked:
                    k_d = p_bd / s
                    self.d += k_d * nu
                    self.p_dd -= k_d * p_bd
                    self.p_bd = p_bd - k_b * p_bd
                self.n_still += 1
        return self.b

    # -- persistence and status -----------------------------------------------------------
    def state(self) -> dict[str, Any]:
        """Everything needed to continue exactly (checkpoints, snapshots of a frozen estimate)."""
        keys = ("b", "p_bb", "linked", "phi", "d", "p_dd", "p_bd", "still_run", "frozen")
        counters = ("n_samples", "n_still", "n_vio", "rejected_still", "rejected_vio", "link_restarts")
        return {"cfg": self.cfg.to_dict(), "dt": self.dt, **{k: getattr(self, k) for k in keys + counters}}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> GyroBiasEstimator:
        est = cls(GyroBiasConfig.from_dict(state["cfg"]), float(state["dt"]))
        for k, v in state.items():
            if k not in ("cfg", "dt"):
                setattr(est, k, v)
        return est

    def copy(self) -> GyroBiasEstimator:
        return GyroBiasEstimator.from_state(self.state())

    def status(self) -> dict[str, Any]:
        """What a service reports: the estimate, its std, and where it came from."""
        return {
            "bias": self.b,
            "std": self.std,
            "still": self.still,
            "vio_linked": self.linked,
            "frozen": self.frozen,
            "n_still": self.n_still,
            "n_vio": self.n_vio,
            "rejected_still": self.rejected_still,
            "rejected_vio": self.rejected_vio,
        }


def compensate(u, bias) -> np.ndarray:
    """Samples with the bias removed from wz: (8,) or (N, 8), bias a scalar or (N,). A copy."""
    out = np.array(u, dtype=np.float64, copy=True)
    out[..., WZ] -= bias
    return out


@dataclass
class BiasTrack:
    """The estimator run causally over a recording: bias[n] is the estimate after sample n, applied[n]
    the one before it (what compensates sample n: bias[n − 1], the prior for n = 0)."""

    bias: np.ndarray  # (N,) rad/s
    std: np.ndarray  # (N,) rad/s
    still: np.ndarray  # (N,) bool, sample n was fused as a standstill measurement
    used_labels: bool  # whether VIO headings were given
    final: dict[str, Any]  # the estimator's status after the last sample
    initial: float = 0.0  # the estimate before sample 0

    @property
    def applied(self) -> np.ndarray:
        """(N,) the estimate each sample is compensated with."""
        return np.concatenate([[self.initial], self.bias[:-1]]) if len(self.bias) else self.bias.copy()

    def compensated(self, u) -> np.ndarray:
        return compensate(u, self.applied)

    def frozen_from(self, n0: int) -> np.ndarray:
        """(N,) the applied estimates when the estimator is frozen right after sample n0 (an outage
        that begins after it): every later sample gets the estimate after n0."""
        b = self.applied
        b[n0 + 1 :] = self.bias[n0]
        return b


def estimate_bias(
    u,
    label_theta=None,
    valid=None,
    *,
    seq=None,
    cfg: GyroBiasConfig | None = None,
    dt: float = DT,
    estimator: GyroBiasEstimator | None = None,
) -> BiasTrack:
    """GyroBiasEstimator.update over a recording, sample by sample (the live code path).

    u (N, 8); label_theta (N,) VIO yaw and valid (N,) its validity, or None where labels must not
    be used (test sessions of the paper protocol: standstill only); seq (N,) sample numbers, to
    break the VIO link and the standstill run at lost samples. ``estimator`` continues a given one.
    """
    u = np.asarray(u, dtype=np.float64).reshape(-1, len(CHANNELS))
    n = len(u)
    est = estimator if estimator is not None else GyroBiasEstimator(cfg, dt)
    initial = est.bias
    use = label_theta is not None
    ths: list[float | None] = [None] * n
    if label_theta is not None:
        th = np.asarray(label_theta, dtype=np.float64).reshape(n)
        ok = np.ones(n, dtype=bool) if valid is None else np.asarray(valid, dtype=bool).reshape(n)
        ths = [float(t) if k else None for t, k in zip(th.tolist(), ok.tolist())]
    cont = np.ones(n, dtype=bool)
    if seq is not None:
        s = np.asarray(seq).reshape(n)
        cont[1:] = np.diff(s) == 1
    bias, std, still = np.empty(n), np.empty(n), np.zeros(n, dtype=bool)
    vl, vr, wz = u[:, _VL].tolist(), u[:, _VR].tolist(), u[:, WZ].tolist()
    conts = cont.tolist()
    row = [0.0] * len(CHANNELS)
    for i in range(n):
        row[_VL], row[_VR], row[WZ] = vl[i], vr[i], wz[i]
        before = est.n_still
        bias[i] = est.update(row, ths[i], contiguous=conts[i])
        std[i] = est.std
        still[i] = est.n_still > before
    return BiasTrack(bias, std, still, use, est.status(), initial)

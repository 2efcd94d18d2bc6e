"""Planar EKF baseline of the robot_localization kind (docs/evaluation.md describes both variants).

Model: the 2D subset of robot_localization's 15-state omnidirectional constant-acceleration model,
state s = (x, y, θ, vx, vy, ω, ax) with the velocities and the acceleration in the body frame:

    x' = x + cosθ·(vx·dt + ½·ax·dt²) − sinθ·vy·dt
    y' = y + sinθ·(vx·dt + ½·ax·dt²) + cosθ·vy·dt
    θ' = wrap(θ + ω·dt),  vx' = vx + ax·dt,  vy' = vy,  ω' = ω,  ax' = ax

(ay is dropped: the robot is non-holonomic and vy is pinned by the vy = 0 pseudo-measurement.)
Prediction P ← F P Fᵀ + dt·Q with F the Jacobian; initial covariance 1e-9·I as robot_localization.
Order per sample: robot_localization's, predict to the sample's stamp and then fuse it (the pose
integrates the previous sample's velocities), or with EkfNoise.rates_over_interval fuse first and then
integrate over the interval the sample's rates were averaged over.

Measurements of one 25 Hz sample are fused in one stacked linear update z = H s in Joseph form,
P ← (I − K H) P (I − K H)ᵀ + K R Kᵀ, R diagonal (equal to sequential scalar updates, with fewer
numpy calls); innovations of angle states are wrapped; optional Mahalanobis gating tests each
scalar measurement against the predicted covariance and fuses only the accepted ones:

    wheel twist  vx = (v_l + v_r)/2,  vy = 0 (pseudo),  ω = (v_r − v_l)/track_eff
    IMU gyro     ω = wz − gyro_bias
    IMU accel    ax (planar robot, gravity on +z, so ax is the body x acceleration); optional

The core works on a batch of independent filters (leading axis B) so that tuning can run all its
evaluation windows in parallel; PlanarEkf is the B = 1 case of the same code.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np

from odomlearn.common.odometry.kinematics import wheel_twist
from odomlearn.common.odometry.se2 import relative, wrap
from odomlearn.common.wire.channels import DT

log = logging.getLogger(__name__)

__all__ = ["EkfNoise", "PlanarEkf", "run_ekf", "run_ekf_batch", "tune_ekf", "load_ekf_config", "STATE"]

STATE = ("x", "y", "theta", "vx", "vy", "vyaw", "ax")
_X, _Y, _TH, _VX, _VY, _W, _AX = range(7)
_N = 7
_P0 = 1e-9  # robot_localization's initial_estimate_covariance default
_I = np.eye(_N)

# Channel indices in the fused sample (common/wire/channels.py: v_l, v_r, ax, ay, az, wx, wy, wz).
_C_VL, _C_VR, _C_AX, _C_WZ = 0, 1, 2, 7


@dataclass
class EkfNoise:
    """Process noise diagonal (per second; multiplied by dt) and measurement variances.

    Process defaults are robot_localization's; wheel twist variances are the Jackal
    diff_drive_controller's twist_covariance_diagonal (vx, vy 1e-3, vyaw 0.03). The gyro and
    accelerometer defaults are plausible MEMS values. A measurement variance of None means the
    quantity is not fused.
    """

    q_x: float = 0.05
    q_y: float = 0.05
    q_yaw: float = 0.06
    q_vx: float = 0.025
    q_vy: float = 0.025
    q_vyaw: float = 0.02
    q_ax: float = 0.01
    r_wheel_vx: float | None = 1e-3
    r_wheel_vy: float | None = 1e-3
    r_wheel_vyaw: float | None = 0.03
    r_gyro_vyaw: float | None = 1e-4
    r_accel_ax: float | None = 1e-2
    # Timing of a sample's rates. False: robot_localization's order, predict to the sample's stamp
    # with the state's velocities, then fuse the sample (so the pose lags the rates by one sample,
    # 40 ms at 25 Hz). True: a fused sample's rates are averages over the interval it ends
    # (common/wire/channels.py), so fuse them first and then integrate the updated state over that
    # interval, as the prior and wheel odometry do.
    rates_over_interval: bool = False

    def q_diag(self) -> np.ndarray:
        return np.array([self.q_x, self.q_y, self.q_yaw, self.q_vx, self.q_vy, self.q_vyaw, self.q_ax])

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> EkfNoise:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:  # a typo in a config file must not silently fall back to a default
            raise ValueError(f"unknown EkfNoise keys: {sorted(unknown)}")
        unset = sorted(k for k, v in d.items() if v is None and not k.startswith("r_"))
        if unset:  # only a measurement can be "not fused"; process noise must have a value
            raise ValueError(f"EkfNoise process noise cannot be null: {unset}")
        flag = d.get("rates_over_interval", False)
        if not isinstance(flag, bool):
            raise ValueError(f"EkfNoise rates_over_interval must be true or false, not {flag!r}")
        values: dict[str, Any] = {
            k: (None if v is None else float(v)) for k, v in d.items() if k != "rates_over_interval"
        }
        return cls(**values, rates_over_interval=flag)


# --------------------------------------------------------------------------------------------
# Batched core: s (B, 7), P (B, 7, 7), all filters share dt and noise.


# Entries of F that depend on the state, as flat indices into the 7×7 matrix.
_F_FLAT = np.array(
    [
        _X * _N + _TH,
        _Y * _N + _TH,
        _X * _N + _VX,
        _X * _N + _VY,
        _Y * _N + _VX,
        _Y * _N + _VY,
        _X * _N + _AX,
        _Y * _N + _AX,
    ]
)
_F_BASE: dict[float, np.ndarray] = {}


def _f_base(dt: float) -> np.ndarray:
    """The state-independent part of F (identity plus the dt couplings), cached per dt."""
    base = _F_BASE.get(dt)
    if base is None:
        base = _I.copy()
        base[_TH, _W] = dt
        base[_VX, _AX] = dt
        _F_BASE[dt] = base = base.reshape(-1)
    return base


def _predict(s: np.ndarray, P: np.ndarray, dt: float, Q_dt: np.ndarray) -> None:
    """In place: s ← f(s), P ← F P Fᵀ + dt·Q (Q_dt is the 7×7 matrix dt·diag(q)).

    Written to keep the number of numpy calls small: at B = 1 the cost is call overhead.
    """
    B = len(s)
    th, vx, vy, ax = s[:, _TH], s[:, _VX], s[:, _VY], s[:, _AX]
    c, sn = np.cos(th), np.sin(th)
    half_dt2 = 0.5 * dt * dt
    fwd = vx * dt + half_dt2 * ax  # body-frame displacement over dt
    lat = vy * dt
    cf, sf, cl, sl = c * fwd, sn * fwd, c * lat, sn * lat
    cdt, sdt = c * dt, sn * dt
    F: np.ndarray = np.empty((B, _N * _N))
    F[:] = _f_base(dt)
    F[:, _F_FLAT] = np.array([-sf - cl, cf - sl, cdt, -sdt, sdt, cdt, half_dt2 * c, half_dt2 * sn]).T
    F = F.reshape(B, _N, _N)
    s[:, _X] += cf - sl
    s[:, _Y] += sf + cl
    th = th + s[:, _W] * dt
    # Cheap wrap to (-π, π]: the angle moves by |ω·dt| ≪ 2π per step.
    th[th > np.pi] -= 2.0 * np.pi
    th[th <= -np.pi] += 2.0 * np.pi
    s[:, _TH] = th
    s[:, _VX] += ax * dt
    P[:] = F @ P @ F.transpose(0, 2, 1) + Q_dt


class _Fused:
    """The fused measurement set of one noise configuration: z = H s + noise, R diagonal."""

    def __init__(self, noise: EkfNoise, track_eff: float, gyro_bias: float):
        spec = [
            (_VX, noise.r_wheel_vx, "wheel_vx"),
            (_VY, noise.r_wheel_vy, "wheel_vy"),
            (_W, noise.r_wheel_vyaw, "wheel_vyaw"),
            (_W, noise.r_gyro_vyaw, "gyro_vyaw"),
            (_AX, noise.r_accel_ax, "accel_ax"),
        ]
        self.all_names = [name for _, _, name in spec]
        self.used_list = [r is not None for _, r, _ in spec]
        self.used = np.array(self.used_list)
        self.idx = np.array([j for j, r, _ in spec if r is not None], dtype=int)
        self.r = np.array([r for _, r, _ in spec if r is not None], dtype=float)
        self.names = [name for _, r, name in spec if r is not None]
        self.H = _I[self.idx]
        self.R = np.diag(self.r)
        self.idx_list, self.r_list = [int(j) for j in self.idx], [float(v) for v in self.r]
        self.track_eff = float(track_eff)
        self.gyro_bias = float(gyro_bias)

    def z(self, u: np.ndarray) -> np.ndarray:
        """Measurement vectors (..., m) of samples u (..., 8)."""
        v, w = wheel_twist(u[..., _C_VL], u[..., _C_VR], self.track_eff)
        all_z = np.array([v, np.zeros_like(v), w, u[..., _C_WZ] - self.gyro_bias, u[..., _C_AX]])
        return np.moveaxis(all_z[self.used], 0, -1)

    def z_one(self, u) -> list[float]:
        """z() of one sample in plain floats: the per-step hot path of PlanarEkf."""
        v, w = wheel_twist(float(u[_C_VL]), float(u[_C_VR]), self.track_eff)
        all_z = (v, 0.0, w, float(u[_C_WZ]) - self.gyro_bias, float(u[_C_AX]))
        return [v for v, used in zip(all_z, self.used_list) if used]


def _update(s: np.ndarray, P: np.ndarray, z: np.ndarray, idx: np.ndarray, H: np.ndarray, R: np.ndarray) -> None:
    """Stacked linear update z = H s (H selects states idx), Joseph form, in place.

    K = P Hᵀ S⁻¹, P ← (I − K H) P (I − K H)ᵀ + K R Kᵀ.
    """
    if len(idx) == 0:
        return
    nu = z - s[:, idx]
    if np.any(idx == _TH):  # angle innovations are wrapped
        nu[:, idx == _TH] = wrap(nu[:, idx == _TH])
    PHt = P[:, :, idx]  # P Hᵀ
    S = PHt[:, idx, :] + R
    K = PHt @ np.linalg.inv(S)
    s += (K @ nu[:, :, None])[:, :, 0]
    A = _I - K @ H
    KR = K * np.diagonal(R)  # K R with R diagonal
    P[:] = A @ P @ A.transpose(0, 2, 1) + KR @ K.transpose(0, 2, 1)


def _initial(starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    starts = np.asarray(starts, dtype=float).reshape(-1, 3)
    s = np.zeros((len(starts), _N))
    s[:, :3] = starts
    s[:, _TH] = wrap(s[:, _TH])
    P = np.broadcast_to(_P0 * _I, (len(starts), _N, _N)).copy()
    return s, P


# --------------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------------
# One filter in plain floats: the same predict and update as the batched core (tests check they
# agree), for the services' per-sample step, where numpy's per-call cost on 7×7 matrices is most of
# the time. F = I + E with E non-zero in rows x, y, θ, vx only, so F P Fᵀ changes only those rows and
# columns; the stacked update with diagonal R equals one scalar update per measurement.


def _predict_one(s: list[float], P: list[list[float]], dt: float, q_dt: list[float]) -> None:
    th, vx, vy, ax = s[_TH], s[_VX], s[_VY], s[_AX]
    c, sn = math.cos(th), math.sin(th)
    half_dt2 = 0.5 * dt * dt
    fwd, lat = vx * dt + half_dt2 * ax, vy * dt
    cf, sf, cl, sl = c * fwd, sn * fwd, c * lat, sn * lat
    # The changed rows of F, as {column: value} beside the identity's 1.
    rows = {
        _X: ((_TH, -sf - cl), (_VX, c * dt), (_VY, -sn * dt), (_AX, half_dt2 * c)),
        _Y: ((_TH, cf - sl), (_VX, sn * dt), (_VY, c * dt), (_AX, half_dt2 * sn)),
        _TH: ((_W, dt),),
        _VX: ((_AX, dt),),
    }
    s[_X] += cf - sl
    s[_Y] += sf + cl
    th = th + s[_W] * dt
    if th > math.pi:
        th -= 2.0 * math.pi
    elif th <= -math.pi:
        th += 2.0 * math.pi
    s[_TH] = th
    s[_VX] += ax * dt
    # A = F P: rows of P plus the couplings.
    A = [row[:] for row in P]
    for i, terms in rows.items():
        a = A[i]
        for k, f in terms:
            pk = P[k]
            for j in range(_N):
                a[j] += f * pk[j]
    # P = A Fᵀ: columns of A plus the couplings, then + dt·Q on the diagonal.
    for i in range(_N):
        a = A[i]
        row = a[:]
        for j, terms in rows.items():
            v = a[j]
            for k, f in terms:
                v += a[k] * f
            row[j] = v
        row[i] += q_dt[i]
        P[i] = row


def _update_one(s: list[float], P: list[list[float]], idx: int, z: float, r: float) -> None:
    """One scalar measurement z of state idx with variance r. With K = P_j / S (P_j the idx-th column
    of P, S = P_jj + r) the Joseph form (I − K e_jᵀ) P (I − K e_jᵀ)ᵀ + K r Kᵀ is P − P_j P_jᵀ / S,
    written that way: symmetric by construction, and a third of the arithmetic."""
    pj = [P[i][idx] for i in range(_N)]
    S = pj[idx] + r
    k = [v / S for v in pj]
    nu = z - s[idx]
    for i in range(_N):
        s[i] += k[i] * nu
        ki, row = k[i], P[i]
        for j in range(_N):
            row[j] -= ki * pj[j]


class PlanarEkf:
    """One planar EKF; step() = predict by dt + fuse one 8-channel sample.

    gate: Mahalanobis threshold in standard deviations (|ν|/√S > gate rejects the scalar
    measurement), None = no gating (robot_localization's default). Rejections are counted in
    `rejected` by measurement name.
    """

    def __init__(
        self,
        noise: EkfNoise | None,
        track_eff: float,
        start=(0.0, 0.0, 0.0),
        gyro_bias: float = 0.0,
        gate: float | None = None,
    ):
        self.noise = noise if noise is not None else EkfNoise()
        self.track_eff = float(track_eff)
        self.gyro_bias = float(gyro_bias)
        self.gate = gate
        self.rejected: dict[str, int] = {}
        self._dt_cache: tuple[float, list[float]] | None = None
        self._fused = _Fused(self.noise, self.track_eff, self.gyro_bias)
        self.reset(start)

    def reset(self, start=(0.0, 0.0, 0.0)) -> None:
        """Pose ← start, velocities ← 0, covariance ← 1e-9·I."""
        s, P = _initial(np.asarray(start, dtype=float))
        self._load(s[0], P[0])

    def _load(self, s: np.ndarray, P: np.ndarray) -> None:
        self._s: list[float] = [float(v) for v in s]
        self._P: list[list[float]] = [[float(v) for v in row] for row in P]

    def restore(self, state, covariance) -> None:
        """Continue from a saved full state (7,) and covariance (7, 7) (restart safety)."""
        s = np.asarray(state, dtype=float).reshape(_N)
        P = np.asarray(covariance, dtype=float).reshape(_N, _N)
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(P))):
            raise ValueError("EKF state: non-finite values")
        self._load(s, 0.5 * (P + P.T))

    def _q_dt(self, dt: float) -> list[float]:
        if self._dt_cache is None or self._dt_cache[0] != dt:
            self._dt_cache = (dt, [float(q) * dt for q in self.noise.q_diag()])
        return self._dt_cache[1]

    def step(self, u, dt: float = DT) -> tuple[np.ndarray, np.ndarray]:
        interval = self.noise.rates_over_interval
        if not interval:
            _predict_one(self._s, self._P, dt, self._q_dt(dt))
        self._fuse(u)
        if interval:
            _predict_one(self._s, self._P, dt, self._q_dt(dt))
        # Joseph form keeps P symmetric in exact arithmetic; remove rounding asymmetry each step.
        P = self._P
        for i in range(_N):
            for j in range(i + 1, _N):
                P[i][j] = P[j][i] = 0.5 * (P[i][j] + P[j][i])
        return self.pose, self.covariance

    def _fuse(self, u) -> None:
        f = self._fused
        z = f.z_one(u)
        idx, r = f.idx_list, f.r_list
        if self.gate is None:
            ok = [True] * len(idx)
        else:  # per-scalar Mahalanobis test against the predicted covariance; fuse the accepted ones
            g2 = self.gate * self.gate
            ok = [(z[m] - self._s[j]) ** 2 <= g2 * (self._P[j][j] + r[m]) for m, j in enumerate(idx)]
            for m, good in enumerate(ok):
                if not good:
                    self.rejected[f.names[m]] = self.rejected.get(f.names[m], 0) + 1
        for m, j in enumerate(idx):
            if ok[m]:
                _update_one(self._s, self._P, j, float(z[m]), r[m])

    def inject(self, P3) -> None:
        """Adds a pose covariance (3×3: x, y, θ; e.g. the motion lost samples may hide)."""
        P3 = np.asarray(P3, dtype=float)
        for i in range(3):
            for j in range(3):
                self._P[i][j] += float(P3[i, j])

    @property
    def pose(self) -> np.ndarray:
        return np.array(self._s[:3])

    @property
    def covariance(self) -> np.ndarray:
        return np.array([row[:3] for row in self._P[:3]])

    @property
    def state(self) -> np.ndarray:
        """Full state (x, y, θ, vx, vy, ω, ax)."""
        return np.array(self._s)

    @property
    def full_covariance(self) -> np.ndarray:
        return np.array(self._P)


def run_ekf(
    u,
    noise: EkfNoise | None,
    track_eff: float,
    start=(0.0, 0.0, 0.0),
    gyro_bias: float = 0.0,
    dt: float = DT,
    gate: float | None = None,
) -> np.ndarray:
    """Run one filter over samples u (N, 8); returns the pose after each sample, (N, 3)."""
    u = np.asarray(u, dtype=float).reshape(-1, 8)
    ekf = PlanarEkf(noise, track_eff=track_eff, start=start, gyro_bias=gyro_bias, gate=gate)
    out = np.empty((len(u), 3))
    for n in range(len(u)):
        out[n] = ekf.step(u[n], dt)[0]
    return out


def _run_batch(
    u_win: np.ndarray,
    starts: np.ndarray,
    v0: np.ndarray,
    noise: EkfNoise,
    track_eff: float,
    gyro_bias: float,
    dt: float,
) -> np.ndarray:
    """Run B independent filters; u_win (B, T, 8), starts (B, 3), v0 (B, 4) initial (vx, vy, ω, ax).

    Returns poses (B, T, 3) after each sample. Same arithmetic as PlanarEkf, batched over B.
    """
    B, T, _ = u_win.shape
    s, P = _initial(starts)
    s[:, 3:] = v0
    q_dt = np.diag(noise.q_diag() * dt)
    out = np.empty((B, T, 3))
    f = _Fused(noise, track_eff, gyro_bias)
    z = f.z(u_win)
    interval = noise.rates_over_interval
    for t in range(T):
        if not interval:
            _predict(s, P, dt, q_dt)
        _update(s, P, z[:, t], f.idx, f.H, f.R)
        if interval:
            _predict(s, P, dt, q_dt)
        P[:] = 0.5 * (P + P.transpose(0, 2, 1))
        out[:, t] = s[:, :3]
    return out


def run_ekf_batch(
    u_win,
    starts,
    noise: EkfNoise | None,
    track_eff: float,
    gyro_bias: float = 0.0,
    first=None,
    dt: float = DT,
) -> np.ndarray:
    """B independent filters over u_win (B, T, 8), each from its start pose (B, 3). The velocity state
    starts from the readings of `first` (B, 8), the sample that ended at the start pose (wheel vx,
    vy = 0, wz − gyro_bias, ax = 0), or at rest if None. Returns poses (B, T, 3) after each sample of
    u_win; the same arithmetic as PlanarEkf."""
    u_win = np.asarray(u_win, dtype=float)
    if u_win.ndim != 3 or u_win.shape[2] != 8:
        raise ValueError("u_win must be (B, T, 8)")
    v0 = np.zeros((len(u_win), 4))
    if first is not None:
        first = np.asarray(first, dtype=float).reshape(len(u_win), 8)
        v0[:, 0], _ = wheel_twist(first[:, _C_VL], first[:, _C_VR], track_eff)
        v0[:, 2] = first[:, _C_WZ] - gyro_bias
    return _run_batch(u_win, np.asarray(starts, dtype=float), v0, noise or EkfNoise(), track_eff, gyro_bias, dt)


# --------------------------------------------------------------------------------------------
# Tuning on training data.


def _label_rates(labels: np.ndarray, valid: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame label twist (vx, vy, ω) of sample n from poses n-1 → n, and its validity (N,)."""
    rates = np.zeros((len(labels), 3))
    ok = np.zeros(len(labels), dtype=bool)
    if len(labels) > 1:
        rates[1:] = relative(labels[:-1], labels[1:]) / dt
        ok[1:] = valid[1:] & valid[:-1]
    return rates, ok


def _windows(valid: np.ndarray, win: int, min_len: int) -> list[tuple[int, int]]:
    """(start, length) of consecutive windows inside runs of valid labels.

    A window starting at label index s covers samples s+1 … s+length (pose s is the start pose).
    """
    out = []
    n = len(valid)
    i = 0
    while i < n:
        if not valid[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and valid[j + 1]:
            j += 1
        s = i
        while j - s >= min_len:
            length = min(win, j - s)
            out.append((s, length))
            s += length
        i = j + 1
    return out


def _score(u, labels, windows, v0, noise, track_eff, gyro_bias, dt, heading_weight) -> float:
    """Mean over windows of (m-ATE_xy + heading_weight·m-ATE_θ) of the open-loop EKF."""
    T = max(length for _, length in windows)
    starts = np.array([s for s, _ in windows])
    lengths = np.array([length for _, length in windows])
    idx = np.minimum(starts[:, None] + 1 + np.arange(T)[None, :], len(u) - 1)
    mask = np.arange(T)[None, :] < lengths[:, None]
    est = _run_batch(u[idx], labels[starts], v0, noise, track_eff, gyro_bias, dt)
    gt = labels[idx]
    d = gt - est
    e_xy = np.hypot(d[..., 0], d[..., 1])
    e_th = np.abs(wrap(d[..., 2]))
    per_window = ((e_xy + heading_weight * e_th) * mask).sum(axis=1) / lengths
    return float(per_window.mean())


@dataclass(frozen=True)
class _TrainingData:
    """Samples u (N, 8), label poses (N, 3), their validity (N,), and the label twist of each sample."""

    u: np.ndarray
    labels: np.ndarray
    valid: np.ndarray
    rates: np.ndarray  # (N, 3) body-frame label twist (vx, vy, ω) from pose n-1 → n
    ok: np.ndarray  # (N,) the twist of sample n is valid (both poses valid)

    @classmethod
    def of(cls, u, labels, valid, dt: float) -> _TrainingData:
        """Checked arrays; samples or labels that are not finite count as invalid labels."""
        u = np.asarray(u, dtype=float).reshape(-1, 8)
        labels = np.asarray(labels, dtype=float).reshape(-1, 3)
        if len(labels) != len(u):
            raise ValueError("u and labels must have the same length")
        valid = np.ones(len(u), dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
        valid = valid & np.all(np.isfinite(labels), axis=1) & np.all(np.isfinite(u), axis=1)
        rates, ok = _label_rates(labels, valid, dt)
        if ok.sum() < 10:
            raise ValueError("too few valid label samples to tune the EKF")
        return cls(u, labels, valid, rates, ok)


def _gyro_bias(data: _TrainingData, dt: float) -> tuple[float, bool]:
    """Gyro bias = mean(wz − label yaw rate) over still periods (wheels and label at rest) if there are
    ≥ 2 s of them, else over all valid samples. Returns (bias, whether still periods were used)."""
    u, rates, ok = data.u, data.rates, data.ok
    still = ok & (np.abs(u[:, _C_VL]) < 1e-3) & (np.abs(u[:, _C_VR]) < 1e-3) & (np.abs(rates[:, 2]) < 0.02)
    from_still = bool(still.sum() >= int(2.0 / dt))
    use = still if from_still else ok
    return float(np.mean(u[use, _C_WZ] - rates[use, 2])), from_still


def _measurement_variances(data: _TrainingData, track_eff: float, gyro_bias: float, dt: float) -> dict[str, float]:
    """Variances of the fused measurements from their residuals against the label twist: wheel vx,
    vy = 0, wheel ω, gyro ω (after bias), accelerometer ax (vs. the derivative of the label vx).
    Floored: a perfect simulated sensor must not give a zero variance."""

    def var(x: np.ndarray) -> float:
        return max(float(np.mean(x**2)), 1e-8)

    u, rates, ok = data.u, data.rates, data.ok
    wheel_vx, wheel_w = wheel_twist(u[:, _C_VL], u[:, _C_VR], track_eff)
    ax_ok = ok.copy()
    ax_ok[1:] &= ok[:-1]
    label_ax = np.zeros(len(u))
    label_ax[1:] = np.diff(rates[:, 0]) / dt
    return {
        "r_wheel_vx": var((wheel_vx - rates[:, 0])[ok]),
        "r_wheel_vy": var(rates[ok, 1]),
        "r_wheel_vyaw": var((wheel_w - rates[:, 2])[ok]),
        "r_gyro_vyaw": var((u[:, _C_WZ] - gyro_bias - rates[:, 2])[ok]),
        "r_accel_ax": var((u[:, _C_AX] - label_ax)[ax_ok]) if ax_ok.any() else 1e-2,
    }


def _track_lsq(data: _TrainingData) -> float:
    """Least-squares effective track from wheel speed differences and the label yaw rate (information only)."""
    dv = (data.u[:, _C_VR] - data.u[:, _C_VL])[data.ok]
    w_l = data.rates[data.ok, 2]
    return float(np.dot(dv, dv) / np.dot(dv, w_l)) if abs(np.dot(dv, w_l)) > 1e-9 else float("nan")


def _tuning_windows(valid: np.ndarray, segment_s: float, dt: float) -> list[tuple[int, int]]:
    """Consecutive windows of segment_s seconds in runs of valid labels; a run's tail shorter than a
    quarter window is dropped, unless no window would be left."""
    win = max(1, int(round(segment_s / dt)))
    windows = _windows(valid, win, min_len=max(1, win // 4))
    if not windows:
        windows = _windows(valid, win, min_len=1)
    if not windows:
        raise ValueError("no valid label window to tune the EKF on")
    return windows


def _window_velocities(u: np.ndarray, windows: list[tuple[int, int]], track_eff: float, gyro_bias: float) -> np.ndarray:
    """Initial velocity states (vx, vy, ω, ax) of each window, from its start sample's wheel and gyro readings."""
    st = np.array([s for s, _ in windows])
    wheel_vx, _ = wheel_twist(u[st, _C_VL], u[st, _C_VR], track_eff)
    return np.stack([wheel_vx, np.zeros(len(st)), u[st, _C_WZ] - gyro_bias, np.zeros(len(st))], axis=1)


class _Scorer:
    """Scores a noise setting (and gyro bias) on the tuning windows; keeps a record of every evaluation."""

    def __init__(
        self,
        data: _TrainingData,
        windows: list[tuple[int, int]],
        v0: np.ndarray,
        track_eff: float,
        dt: float,
        heading_weight: float,
    ):
        self.data, self.windows, self.v0 = data, windows, v0
        self.track_eff, self.dt, self.heading_weight = track_eff, dt, heading_weight
        self.tried: list[dict[str, Any]] = []

    def __call__(self, noise: EkfNoise, bias: float, label: str) -> float:
        d = self.data
        score = _score(d.u, d.labels, self.windows, self.v0, noise, self.track_eff, bias, self.dt, self.heading_weight)
        self.tried.append({"label": label, "gyro_bias": bias, "score": score, "noise": noise.to_dict()})
        return score


@dataclass(frozen=True)
class _Scales:
    """Log-scale factors of the four searched groups; accel None = the accelerometer is not fused."""

    gyro: float = 1.0
    wheel: float = 1.0
    q: float = 1.0  # velocity process noise q_vx, q_vy, q_vyaw, q_ax
    accel: float | None = 1.0

    def noise(self, variances: dict[str, float]) -> EkfNoise:
        """The default noise with the measured variances, each group scaled by its factor."""
        default = EkfNoise()
        q_vel = np.array([default.q_vx, default.q_vy, default.q_vyaw, default.q_ax]) * self.q
        qv = [float(q) for q in q_vel]
        return replace(
            default,
            q_vx=qv[0],
            q_vy=qv[1],
            q_vyaw=qv[2],
            q_ax=qv[3],
            r_wheel_vx=variances["r_wheel_vx"] * self.wheel,
            r_wheel_vy=variances["r_wheel_vy"] * self.wheel,
            r_wheel_vyaw=variances["r_wheel_vyaw"] * self.wheel,
            r_gyro_vyaw=variances["r_gyro_vyaw"] * self.gyro,
            r_accel_ax=None if self.accel is None else variances["r_accel_ax"] * self.accel,
        )

    def candidates(self, group: str, factors: tuple[float, ...]) -> list[_Scales]:
        """Neighbours along one group: its factor times each step factor; for accel also on ↔ off."""
        cur: float | None = getattr(self, group)
        values: list[float | None] = [] if cur is None else [cur * f for f in factors]
        if group == "accel":
            values.append(None if cur is not None else 1.0)
        changes: list[dict[str, Any]] = [{group: v} for v in values]  # group names a field: checked at run time
        return [replace(self, **c) for c in changes]


def _coordinate_search(
    score: Callable[[_Scales, str], float], factors: tuple[float, ...], passes: int
) -> tuple[_Scales, float]:
    """Greedy coordinate search over the groups, starting at all factors 1 (the measured variances);
    each pass tries every neighbour of one group at a time, then refines the steps to their square roots."""
    best = _Scales()
    best_score = score(best, "estimated variances")
    for p in range(passes):
        for group in ("gyro", "wheel", "q", "accel"):
            for cand in best.candidates(group, factors):
                sc = score(cand, f"pass {p}: {group}={getattr(cand, group)}")
                if sc < best_score:
                    best_score, best = sc, cand
        factors = tuple(float(np.sqrt(f)) for f in factors)  # refine around the optimum
    return best, best_score


def tune_ekf(
    u,
    labels,
    valid,
    track_eff: float,
    segment_s: float = 60.0,
    dt: float = DT,
    heading_weight: float = 1.0,
    passes: int = 2,
    factors: tuple[float, ...] = (0.1, 0.3, 3.0, 10.0),
    gyro_bias: float | None = None,
    not_fused: tuple[str, ...] = (),
    rates_over_interval: bool = False,
) -> tuple[EkfNoise, dict[str, Any]]:
    """Tune the EKF noise on TRAINING data (never on test sets).

    u (N, 8) samples, labels (N, 3) label poses at the same instants (sample n's motion is the
    label motion n-1 → n), valid (N,) label validity. gyro_bias: None = measure one constant bias
    (step 1); a number = use it (0 for samples the shared estimator, common/odometry/gyro_bias.py,
    already compensated). not_fused: measurement variances (EkfNoise r_* names) that are never fused,
    by the defaults nor by any candidate (e.g. ("r_wheel_vyaw",): yaw rate from the gyro only).
    rates_over_interval: the timing every candidate uses (EkfNoise.rates_over_interval).

    1. Gyro bias (_gyro_bias): mean(wz − label yaw rate) over still periods, else over all valid samples.
    2. Measurement variances (_measurement_variances) from residuals against the label twist.
    3. Coordinate search (_coordinate_search) over log-scale factors of four groups — velocity process
       noise (q_vx, q_vy, q_vyaw, q_ax), wheel variances, gyro variance, accelerometer variance (with
       "not fused" as a candidate) — minimising the mean (m-ATE_xy + heading_weight·m-ATE_θ) of the
       EKF run open-loop over consecutive windows of `segment_s` seconds (_tuning_windows), each
       starting from the label pose with the velocity state set from that sample's wheel and gyro
       readings (_window_velocities).

    Returns (noise, report); report["gyro_bias"] is the bias to pass to PlanarEkf/run_ekf, and the
    returned noise never scores worse than the defaults (they are candidates too).
    """
    t0 = time.perf_counter()
    unknown = [k for k in not_fused if not (k.startswith("r_") and k in EkfNoise.__dataclass_fields__)]
    if unknown:
        raise ValueError(f"not_fused: unknown measurement variances {unknown}")
    # Held fixed in every candidate: the measurements never fused (name → None) and the timing.
    fixed: dict[str, Any] = {**dict.fromkeys(not_fused), "rates_over_interval": bool(rates_over_interval)}
    data = _TrainingData.of(u, labels, valid, dt)
    bias_given = gyro_bias is not None
    if gyro_bias is None:
        gyro_bias, bias_from_still = _gyro_bias(data, dt)
    else:
        gyro_bias, bias_from_still = float(gyro_bias), False
    variances = _measurement_variances(data, track_eff, gyro_bias, dt)
    windows = _tuning_windows(data.valid, segment_s, dt)
    score = _Scorer(
        data, windows, _window_velocities(data.u, windows, track_eff, gyro_bias), track_eff, dt, heading_weight
    )

    default = replace(EkfNoise(), **fixed)
    default_score = score(default, 0.0, "default, no bias")
    default_bias_score = score(default, gyro_bias, "default, estimated bias")
    scales, best_score = _coordinate_search(
        lambda k, label: score(replace(k.noise(variances), **fixed), gyro_bias, label), tuple(factors), passes
    )
    best_noise, best_bias = replace(scales.noise(variances), **fixed), gyro_bias
    for cand_noise, cand_bias, cand_score in ((default, 0.0, default_score), (default, gyro_bias, default_bias_score)):
        if cand_score < best_score:  # the defaults win: keep them rather than a worse tuned set
            best_noise, best_bias, best_score = cand_noise, cand_bias, cand_score

    report = {
        "gyro_bias": best_bias,
        "gyro_bias_estimate": gyro_bias,
        "gyro_bias_from_still": bias_from_still,
        "gyro_bias_given": bias_given,
        "not_fused": list(not_fused),
        "rates_over_interval": bool(rates_over_interval),
        "variances_from_data": variances,
        "track_eff": float(track_eff),
        "track_eff_lsq": _track_lsq(data),
        "scale_factors": asdict(scales),
        "default_score": default_score,
        "default_with_bias_score": default_bias_score,
        "best_score": best_score,
        "score": f"mean over windows of m-ATE_xy + {heading_weight}·m-ATE_theta",
        "n_windows": len(windows),
        "segment_s": segment_s,
        "n_evaluations": len(score.tried),
        "tried": score.tried,
        "seconds": time.perf_counter() - t0,
    }
    log.info(
        "EKF tuned on %d windows in %.1f s: score %.4f (default %.4f), gyro bias %.5f rad/s",
        len(windows),
        report["seconds"],
        best_score,
        default_score,
        best_bias,
    )
    return best_noise, report


def load_ekf_config(path: str | None) -> tuple[EkfNoise, float]:
    """EKF noise and the constant gyro bias to subtract on top of the shared estimator's compensation
    (0 in files written by `odomlearn tune-ekf`; the robot description names the file)."""
    if not path or not os.path.exists(path):
        log.warning("no EKF config at %s: using default noise (untuned)", path)
        return EkfNoise(), 0.0
    with open(path) as f:
        d = json.load(f)
    if d.get("inputs") != "bias_compensated":
        # Tuned on raw samples with one constant bias: the shared estimator compensates now, and
        # subtracting that constant too would count the bias twice.
        log.warning(
            "EKF config %s was tuned on raw gyro samples: its constant gyro bias is ignored; re-run "
            "`odomlearn tune-ekf`",
            path,
        )
        return EkfNoise.from_dict(d["noise"]), 0.0
    return EkfNoise.from_dict(d["noise"]), float(d.get("gyro_bias", 0.0))

"""What a frozen gyro-bias estimate costs in heading, fitted online from the healthy VIO stretches.

Through a VIO outage the inference service freezes its gyro-bias estimate (common/odometry/gyro_bias.py),
so a bias-compensated gyro heading drifts by the estimate's error at the freeze (a constant) plus
the bias's random walk from then on. The fused odometry's outage covariance carries both terms
(error_model.RateWalk: p·t² and q·t³/3); taken from the estimator's configuration they are datasheet
guesses (its ``bias_walk`` and its own variance, which that walk also inflates). This fit measures
them instead, while VIO is healthy, by acting out the freeze: every ``every`` seconds of accepted,
contiguous VIO a *probe* keeps the estimate b̂₀ and its variance p₀ of that moment; at each horizon H
after it, the heading the dead-reckoner's steps turned through had their gyro been compensated with
b̂₀ (each step's turn δθ, taken with the estimate b̂ applied to it, plus (b̂ − b̂₀)·dt), minus the
heading VIO turned through, is the error an outage beginning there would have had after H seconds:

    e(H) = Σ (δθ + (b̂ − b̂₀)·dt) − Δθ_VIO,   E[e²] = c₀ + c₁·H + k·p₀·H² + q·H³/3

(c₀ the two VIO headings' noise, c₁ white noise per second: the gyro's, VIO's heading walk; k·p₀ the
frozen estimate's error, q the walk of what the estimate tracks). The steps are the corrected
odometry's, what an outage integrates. What the estimate tracks is not only the bias: on the
simulated Jackal (a 1 % gyro scale error) it follows scale × turn rate too, the fitted walk is
1.6–10× the simulator's bias walk, and a frozen estimate costs that much more heading; the fit sees
it, the configuration cannot (docs/fused.md). Its turn-related part may also be in the learned error model
(its persistent rotation terms): counted twice, which errs on the conservative side. Terms per
radian turned were tried and dropped: on steady turning they are collinear with the time terms.
Weighted least squares on e² (weights 1/(2 m²), m the predicted E[e²]), forgotten over
``forget_s`` of sensor time, non-negative, each parameter pulled toward the estimator's
configuration (k = 1, q = bias_walk²) by what ``prior_weight`` average errors say about it. The
owner publishes k·p and q in place of p and the configured walk once ``min_obs`` errors are in.

Label gaps up to ``bridge_s`` are bridged (the VIO heading unwrapped with the gyro); a longer gap, a
lost sample or an error beyond ``gate`` predicted standard deviations of e (a VIO heading that
jumped) ends every open probe. Pure float arithmetic; state() / from_state() for restarts.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from odomlearn.common.odometry.error_model import ridge_nnls
from odomlearn.common.odometry.gyro_bias import GyroBiasConfig

__all__ = ["FrozenBiasConfig", "FrozenBiasFit"]

_N = 4  # c0, c1, k, q
PARAMS = ("c0", "c1", "k", "q")
_K, _Q = 2, 3


@dataclass(frozen=True)
class FrozenBiasConfig:
    """Probes and fit of FrozenBiasFit (module docstring); every default documented here."""

    horizons: tuple[float, ...] = (15.0, 30.0, 60.0, 120.0, 240.0)  # [s] errors taken after a probe
    every: float = 10.0  # [s] between two probe starts
    bridge_s: float = 5.0  # [s] label gaps bridged (longer: the probes end)
    forget_s: float = 1800.0  # [s] forgetting time constant of the fit (sensor time)
    prior_weight: float = 4.0  # pull toward the estimator's configuration, in errors' worth of information
    min_obs: int = 40  # errors before the fit is used
    gate: float = 10.0  # [σ of e] an error beyond this ends the probes and is not fitted (a VIO jump)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["horizons"] = list(self.horizons)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> FrozenBiasConfig:
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown FrozenBiasConfig keys: {sorted(unknown)}")
        d = dict(d)
        if "horizons" in d:
            d["horizons"] = tuple(float(h) for h in d["horizons"])
        return cls(**d)


class FrozenBiasFit:
    """Online fit of the frozen-bias heading error (module docstring)."""

    def __init__(self, bias: GyroBiasConfig | None = None, cfg: FrozenBiasConfig | None = None) -> None:
        self.bias_cfg = bias or GyroBiasConfig()
        self.cfg = cfg or FrozenBiasConfig()
        b = self.bias_cfg
        # Prior values (the estimator's model), also the units the fit works in.
        self.prior = np.array([2.0 * b.vio_yaw_noise**2, b.gyro_noise_density**2, 1.0, b.bias_walk**2])
        self.phi = np.ones(_N)  # fitted parameters / prior
        self.A = np.zeros((_N, _N))
        self.b = np.zeros(_N)
        self.n_eff = 0.0  # forgotten count of the errors in A, b
        self.t_fit: float | None = None
        self.n_obs = 0
        self.rejected = 0
        self.breaks = 0
        self._unlink()

    def _unlink(self) -> None:
        self.linked = False
        self.phi_int = 0.0  # Σ δθ + b̂·dt since the link began: the raw gyro's turn [rad]
        self.theta = 0.0  # accepted VIO heading since the link began, unwrapped [rad]
        self.t_label: float | None = None
        self.phi_label = 0.0  # phi_int at the last label
        self.theta_raw = 0.0  # that label's heading as given
        self.probes: list[tuple[float, ...]] = []  # t0, Φ0, Θ0, b̂0, p0
        self.due: list[tuple[float, int, int]] = []  # heap of (due time, probe, horizon index)
        self.next_probe = -math.inf

    # -- results ----------------------------------------------------------------------------
    @property
    def fitted(self) -> bool:
        return self.n_obs >= self.cfg.min_obs

    @property
    def k(self) -> float:
        """Factor on the estimator's variance: the frozen estimate's actual error variance / its own."""
        return float(self.phi[_K]) if self.fitted else 1.0

    @property
    def q(self) -> float:
        """[rad²/s³] the bias walk's density (the configured one until fitted)."""
        return float(self.phi[_Q] * self.prior[_Q]) if self.fitted else float(self.prior[_Q])

    def params(self) -> dict[str, float]:
        return dict(zip(PARAMS, (float(v) for v in self.phi * self.prior)))

    def status(self) -> dict[str, Any]:
        return {
            "fitted": self.fitted,
            "errors": self.n_obs,
            "rejected": self.rejected,
            "k": self.k,
            "bias_walk": math.sqrt(self.q),  # rad/s²/√Hz, comparable with GyroBiasConfig.bias_walk
            "params": self.params(),
        }

    # -- per sample -------------------------------------------------------------------------
    def update(
        self,
        t: float,
        turn: float,
        b_applied: float,
        dt: float,
        theta: float | None,
        b_hat: float,
        p_hat: float,
        *,
        contiguous: bool = True,
    ) -> None:
        """One sample at sensor time t [s] of period dt: turn the dead-reckoner's heading step [rad],
        taken with the bias estimate b_applied [rad/s] compensating its gyro; theta the accepted VIO
        heading or None; b_hat and p_hat the estimate and its variance after this sample (what an
        outage beginning now would freeze)."""
        if not (contiguous and math.isfinite(turn) and math.isfinite(b_applied)):
            self.break_link()
            return
        if self.linked:
            self.phi_int += turn + b_applied * dt
        if theta is None or not math.isfinite(theta):
            if self.linked and self.t_label is not None and t - self.t_label > self.cfg.bridge_s:
                self.break_link()
            return
        if not self.linked:
            self._unlink()
            self.linked, self.t_label, self.theta_raw = True, t, float(theta)
            self._probe(t, b_hat, p_hat)
            return
        turned = self.phi_int - self.phi_label  # the gyro's turn since the last label unwraps VIO's
        self.theta += turned + _wrap(float(theta) - self.theta_raw - turned)
        self.t_label, self.phi_label, self.theta_raw = t, self.phi_int, float(theta)
        while self.due and self.due[0][0] <= t + 1e-9:
            _, i, h = heapq.heappop(self.due)
            if not self._error(t, self.probes[i]):
                self.break_link()
                return
            if h + 1 < len(self.cfg.horizons):
                heapq.heappush(self.due, (self.probes[i][0] + self.cfg.horizons[h + 1], i, h + 1))
        self._probe(t, b_hat, p_hat)

    def _probe(self, t: float, b_hat: float, p_hat: float) -> None:
        if t < self.next_probe - 1e-9:
            return
        self.probes.append((t, self.phi_int, self.theta, float(b_hat), max(float(p_hat), 0.0)))
        heapq.heappush(self.due, (t + self.cfg.horizons[0], len(self.probes) - 1, 0))
        self.next_probe = t + self.cfg.every
        # Probes past every horizon are done: drop them from the front (indices in `due` stay valid).
        if len(self.probes) > 4 * (1 + int(max(self.cfg.horizons) / self.cfg.every)):
            live = min((i for _, i, _ in self.due), default=len(self.probes))
            self.probes = self.probes[live:]
            self.due = [(d, i - live, h) for d, i, h in self.due]
            heapq.heapify(self.due)

    def break_link(self) -> None:
        if self.linked and self.due:
            self.breaks += 1
        self._unlink()

    def _error(self, t: float, probe: tuple[float, ...]) -> bool:
        """Fit the error of one probe at this label; False if it is beyond the gate."""
        t0, phi0, theta0, b0, p0 = probe
        H = t - t0
        # Φ − Φ0 is the steps' turn plus the estimates applied to them: less b̂0·H, re-compensated with b̂0.
        e = (self.phi_int - phi0) - b0 * H - (self.theta - theta0)
        g = np.array([1.0, H, p0 * H * H, H**3 / 3.0]) * self.prior  # features in units of the prior
        m = max(float(g @ self.phi), 1e-18)
        if e * e > self.cfg.gate**2 * m:
            self.rejected += 1
            return False
        w = 1.0 / (2.0 * m * m)
        lam = 1.0 if self.t_fit is None else math.exp(-max(t - self.t_fit, 0.0) / self.cfg.forget_s)
        self.A = lam * self.A + w * np.outer(g, g)
        self.b = lam * self.b + w * g * (e * e)
        self.n_eff = lam * self.n_eff + 1.0
        self.t_fit = t
        self.n_obs += 1
        if self.n_obs >= self.cfg.min_obs:
            self._solve()
        return True

    def _solve(self) -> None:
        """NNLS on the normal equations plus a ridge toward the prior worth prior_weight errors."""
        alpha = self.cfg.prior_weight * np.diag(self.A) / max(self.n_eff, 1.0)  # per parameter: scale-free
        phi = ridge_nnls(self.A, self.b, alpha)
        if phi is not None:
            self.phi = phi

    # -- persistence ------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        """The fit and the open probes: a restart continues exactly. JSON-able."""
        keys = ("linked", "phi_int", "theta", "t_label", "phi_label", "theta_raw", "next_probe")
        st = {k: getattr(self, k) for k in keys}
        st["next_probe"] = None if math.isinf(self.next_probe) else self.next_probe
        return st | {
            "cfg": self.cfg.to_dict(),
            "bias_cfg": self.bias_cfg.to_dict(),
            "phi": self.phi.tolist(),
            "A": self.A.ravel().tolist(),
            "b": self.b.tolist(),
            "n_eff": self.n_eff,
            "t_fit": self.t_fit,
            "n_obs": self.n_obs,
            "rejected": self.rejected,
            "breaks": self.breaks,
            "probes": [list(p) for p in self.probes],
            "due": [list(d) for d in self.due],
        }

    @classmethod
    def from_state(cls, st: dict[str, Any]) -> FrozenBiasFit:
        """Raises ValueError (or KeyError/TypeError) on a state that cannot be used."""
        fit = cls(GyroBiasConfig.from_dict(st["bias_cfg"]), FrozenBiasConfig.from_dict(st["cfg"]))
        fit.phi = np.asarray(st["phi"], dtype=float).reshape(_N)
        fit.A = np.asarray(st["A"], dtype=float).reshape(_N, _N)
        fit.b = np.asarray(st["b"], dtype=float).reshape(_N)
        for k in ("phi_int", "theta", "phi_label", "theta_raw", "n_eff"):
            setattr(fit, k, float(st[k]))
        fit.linked = bool(st["linked"])
        fit.t_label = None if st["t_label"] is None else float(st["t_label"])
        fit.t_fit = None if st["t_fit"] is None else float(st["t_fit"])
        fit.next_probe = -math.inf if st["next_probe"] is None else float(st["next_probe"])
        fit.n_obs, fit.rejected, fit.breaks = int(st["n_obs"]), int(st["rejected"]), int(st["breaks"])
        fit.probes = [tuple(float(v) for v in p) for p in st["probes"]]
        fit.due = [(float(d), int(i), int(h)) for d, i, h in st["due"]]
        heapq.heapify(fit.due)
        arrays = (fit.phi, fit.A, fit.b)
        if not all(np.all(np.isfinite(a)) for a in arrays) or np.any(fit.phi < 0):
            raise ValueError("frozen-bias fit: bad parameters")
        if any(not 0 <= i < len(fit.probes) or not 0 <= h < len(fit.cfg.horizons) for _, i, h in fit.due):
            raise ValueError("frozen-bias fit: bad probe index")
        return fit


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi

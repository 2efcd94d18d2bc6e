"""The error model of a dead-reckoned δx source, fitted online against the VIO labels, and its
propagation through the integration: what gives every odometry its pose covariance.

Per sample n the source gives δ_n = (dx, dy, dθ) in the frame of pose n−1; the true step is
δ_n + e_n with

    e_n = w_n + J_n β                                        (per component k = x, y, θ)
    w_n ~ N(0, diag_k(q_kt·dt + q_ks·s_n + q_kr·r_n))        white, speed-dependent:
                                                             s_n = |(dx, dy)| [m], r_n = |dθ| [rad]
    β: errors that persist over an outage (random constants, zero mean, variances fitted):
        β_θt [rad/s]  heading-rate bias (the gyro-bias residual)       e_θ += β_θt·dt
        β_θs [rad/m]  heading change per metre (radius asymmetry)      e_θ += β_θs·dx
        β_θr [-]      rotation scale error                             e_θ += β_θr·dθ
        β_xs [-]      distance scale error                             e_x += β_xs·dx
        β_ys [-]      lateral drift per metre (skid, misalignment)     e_y += β_ys·dx

The pose error in the odom frame obeys d_n = F_n d_{n−1} + G_n e_n (F the SE(2) composition's
Jacobian in the pose, G = R(θ_{n−1}) in the step), so after any stretch of samples

    P = Σ_j θ_j B_j        θ = the 9 white rates, the 5 β variances and 3 constants (see below)

is *linear* in the parameters, and every basis matrix B_j is a polynomial in prefix sums along
the trajectory (Σ f, Σ f·x, Σ f·y, Σ f·x², …, evaluated at the stretch's end): O(1) per sample, and
the covariance of any stretch is the difference of two sums. The 3 constants c_k are the noise of
the two VIO poses a stretch is compared between.

Fitting (online, from residuals against labels): windows of several horizons (0.2 s … 4 min) are
opened at labelled samples and closed at the first labelled sample after their horizon; each
gives the observed error E = (relative VIO motion) − (relative source motion) in the window's start
frame, and E Eᵀ ≈ Σ_j θ_j B_j(window). White and persistent parts separate because they grow
differently with the horizon (∝ H and ∝ H²). The 6 distinct entries of each window enter a
weighted least-squares problem (weights 1/(P_ii P_jj + P_ij²), the variance of E_i E_j for a
Gaussian E, times the horizon's start spacing, so that every horizon weighs the same per unit of
time and the many short windows do not decide alone how errors grow over an outage) with
exponential forgetting over sensor time, solved with non-negative parameters
(NNLS) and a weak pull toward the prior, which also carries the model before any window closed.
Windows do not span lost samples (the source did not integrate them).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np
from scipy.optimize import nnls

from odomlearn.common.odometry.se2 import as_tuple, compose_scalar, relative_scalar, wrap_scalar
from odomlearn.common.wire.channels import DT

__all__ = [
    "ErrorModelConfig",
    "ErrorModel",
    "Propagation",
    "RateWalk",
    "EndedWalks",
    "OutageWalks",
    "PARAMS",
    "N_PARAMS",
    "covariance",
    "LEARNED_PRIOR",
    "WHEEL_PRIOR",
    "cap_heading",
    "publishable",
    "ridge_nnls",
]

#: The parameters θ, in order (units: x, y in m, θ in rad).
PARAMS = (
    "q_xt",  # m²/s      white x per second
    "q_xs",  # m²/m      white x per metre
    "q_xr",  # m²/rad    white x per radian turned
    "q_yt",
    "q_ys",
    "q_yr",
    "q_tt",  # rad²/s
    "q_ts",  # rad²/m
    "q_tr",  # rad²/rad
    "b_tt",  # (rad/s)²  heading-rate bias variance
    "b_ts",  # (rad/m)²  heading per metre
    "b_tr",  # -         rotation scale
    "b_xs",  # -         distance scale
    "b_ys",  # -         lateral per metre
    "c_x",  # m²        label noise of a window's two ends
    "c_y",
    "c_t",  # rad²
)
N_PARAMS = len(PARAMS)
_IU = (np.array([0, 1, 2, 0, 0, 1]), np.array([0, 1, 2, 1, 2, 2]))  # xx yy θθ xy xθ yθ

# Layout of the prefix-sum vector (see Propagation.step).
_WXY = 0  # 3 features (t, s, r) × (f c², f c s, f s²)
_WT = 9  # 3 features × (f, f x, f y, f x², f y², f x y) at the pose after the step
_BT = 27  # 3 features (dt, dx, dθ) × (g, g x, g y)
_BXY = 36  # dx·c, dx·s
N_SUMS = 38
_N_INJ = 17  # injected covariances: Σ P (6), Σ x·P[:, θ] (3), Σ y·P[:, θ] (3), Σ P_θθ·(x, y, x², y², xy) (5)
_C = 14  # index of the first label-noise constant

#: Priors: what the covariance says before the first window has been fitted, and where a weak
#: ridge pulls parameters the data cannot separate. Datasheet-class, deliberately modest; the fit
#: replaces them within minutes of labelled driving.
LEARNED_PRIOR = dict(
    q_xt=1e-8,
    q_xs=2.5e-5,
    q_xr=1e-6,
    q_yt=1e-8,
    q_ys=2.5e-5,
    q_yr=1e-6,
    q_tt=2.5e-7,
    q_ts=2.5e-5,
    q_tr=1e-5,
    b_tt=2.5e-7,
    b_ts=1e-6,
    b_tr=1e-4,
    b_xs=1e-4,
    b_ys=1e-4,
    c_x=1e-5,
    c_y=1e-5,
    c_t=1e-5,
)
WHEEL_PRIOR = dict(
    LEARNED_PRIOR,
    q_xs=1e-4,
    q_ys=1e-4,
    q_ts=1e-4,
    q_tr=1e-3,
    b_ts=1e-4,
    b_tr=4e-3,
    b_xs=4e-4,
    b_ys=4e-4,
)

#: Heading variance above which a heading is simply unknown: covariances are capped here (π²).
HEADING_VAR_MAX = math.pi**2


@dataclass(frozen=True)
class ErrorModelConfig:
    """How the online fit runs; none of it is fitted to any data set."""

    horizons: tuple[float, ...] = (0.2, 2.0, 10.0, 30.0, 90.0, 240.0)  # [s] window lengths
    starts_per_horizon: int = 2  # a new window of horizon H every H / this seconds …
    min_spacing: float = 1.0  # [s] … but not more often than this
    forget_s: float = 900.0  # [s of sensor time] time constant of the exponential forgetting
    prior_weight: float = 1.0  # ridge weight of each parameter's pull toward its prior (≈ one equation)
    refit_every: int = 5  # windows closed between NNLS solves
    min_windows: int = 20  # windows closed before the fit replaces the prior
    dt: float = DT

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> ErrorModelConfig:
        known = {f.name for f in fields(cls)}
        if set(d) - known:
            raise ValueError(f"unknown ErrorModelConfig keys: {sorted(set(d) - known)}")
        args: dict[str, Any] = {k: tuple(v) if k == "horizons" else v for k, v in d.items()}
        return cls(**args)


class Propagation:
    """Prefix sums of the error-model features along one dead-reckoned trajectory.

    step(δ, kind) integrates a step from the current pose and adds its features to the sums of its
    kind (a trajectory may mix steps of several sources, e.g. learned and wheel, each with its own
    parameters); inject(P) adds a covariance at the current pose (the anchor's own uncertainty, the
    unknown motion of lost samples), propagated from there with its lever arm. mark() and
    covariance() give the covariance of any stretch.
    """

    __slots__ = ("sums", "inj", "pose", "dt")

    def __init__(self, pose=(0.0, 0.0, 0.0), kinds: int = 1, dt: float = DT) -> None:
        self.sums = [[0.0] * N_SUMS for _ in range(kinds)]
        self.inj = [0.0] * _N_INJ
        self.pose = (float(pose[0]), float(pose[1]), float(pose[2]))
        self.dt = float(dt)

    def step(self, delta, kind: int = 0) -> tuple[float, float, float]:
        """Adds one step δ = (dx, dy, dθ) (frame of the current pose); returns the new pose."""
        t0 = self.pose[2]
        dx, dy, dth = float(delta[0]), float(delta[1]), float(delta[2])
        c, s = math.cos(t0), math.sin(t0)
        self.pose = compose_scalar(self.pose, (dx, dy, dth))
        x1, y1 = self.pose[0], self.pose[1]
        S = self.sums[kind]
        cc, cs, ss = c * c, c * s, s * s
        xx, yy, xy = x1 * x1, y1 * y1, x1 * y1
        for i, f in enumerate((self.dt, math.hypot(dx, dy), abs(dth))):
            k = _WXY + 3 * i
            S[k] += f * cc
            S[k + 1] += f * cs
            S[k + 2] += f * ss
            k = _WT + 6 * i
            S[k] += f
            S[k + 1] += f * x1
            S[k + 2] += f * y1
            S[k + 3] += f * xx
            S[k + 4] += f * yy
            S[k + 5] += f * xy
        for i, g in enumerate((self.dt, dx, dth)):
            k = _BT + 3 * i
            S[k] += g
            S[k + 1] += g * x1
            S[k + 2] += g * y1
        S[_BXY] += dx * c
        S[_BXY + 1] += dx * s
        return self.pose

    def inject(self, P) -> None:
        """Adds covariance P (3×3, odom frame) at the current pose. Later its heading part moves the
        position with the lever arm: Φ P Φᵀ with Φ = I + u e_θᵀ, u = (−(Y − y), X − x, 0)."""
        P = np.asarray(P, dtype=float)
        x, y = self.pose[0], self.pose[1]
        q = P[:, 2]
        J = self.inj
        for k, v in enumerate(P[_IU]):
            J[k] += float(v)
        for k in range(3):
            J[6 + k] += float(q[k]) * x
            J[9 + k] += float(q[k]) * y
        w = float(P[2, 2])
        J[12] += w * x
        J[13] += w * y
        J[14] += w * x * x
        J[15] += w * y * y
        J[16] += w * x * y

    def mark(self) -> tuple:
        return [list(s) for s in self.sums], list(self.inj), self.pose

    def basis_since(self, mark=None, kind: int = 0) -> np.ndarray:
        """(N_PARAMS, 6) unique covariance entries (xx yy θθ xy xθ yθ) of each parameter's basis
        matrix for the steps of `kind` from mark (None: from the start) to now, this trajectory's frame."""
        d = self.sums[kind] if mark is None else [a - b for a, b in zip(self.sums[kind], mark[0][kind])]
        return basis(d, self.pose[0], self.pose[1])

    def _injected(self, mark=None) -> list[float]:
        """Unique entries of the injected covariances since mark, propagated to the current pose."""
        J = self.inj if mark is None else [a - b for a, b in zip(self.inj, mark[1])]
        X, Y = self.pose[0], self.pose[1]
        xx, yy, tt, xy, xt, yt = J[:6]
        q = (xt, yt, tt)  # P[:, θ]
        # Σ (u qᵀ + q uᵀ), u = (−(Y − y), X − x, 0): rows 0, 1 of Σ u qᵀ are Σ y q − Y Σ q and X Σ q − Σ x q
        r0 = [J[9 + k] - Y * q[k] for k in range(3)]
        r1 = [X * q[k] - J[6 + k] for k in range(3)]
        W, Wx, Wy, Wxx, Wyy, Wxy = J[2], J[12], J[13], J[14], J[15], J[16]
        return [
            xx + 2 * r0[0] + (Y * Y * W - 2 * Y * Wy + Wyy),
            yy + 2 * r1[1] + (X * X * W - 2 * X * Wx + Wxx),
            tt,
            xy + r0[1] + r1[0] - (X * Y * W - Y * Wx - X * Wy + Wxy),
            xt + r0[2],
            yt + r1[2],
        ]

    def injected_since(self, mark=None) -> np.ndarray:
        """3×3: the injected covariances since mark, propagated to the current pose."""
        return to_matrix(np.array(self._injected(mark)))

    def covariance(self, thetas, mark=None, intercept=None) -> np.ndarray:
        """Σ over kinds of θ_kind · B_kind (label constants excluded) + injections + diag(intercept)."""
        P = self._injected(mark)
        X, Y = self.pose[0], self.pose[1]
        for kind, theta in enumerate(thetas):
            if theta is None:
                continue
            S = self.sums[kind]
            if S[_WT] == (0.0 if mark is None else mark[0][kind][_WT]):
                continue  # no step of this kind in the stretch
            d = S if mark is None else [a - b for a, b in zip(S, mark[0][kind])]
            for k, v in enumerate(entries(theta, d, X, Y)):
                P[k] += v
        if intercept is not None:
            P[0] += float(intercept[0])
            P[1] += float(intercept[1])
            P[2] += float(intercept[2])
        return to_matrix(np.array(P))

    def state(self) -> dict:
        return {"sums": [list(s) for s in self.sums], "inj": list(self.inj), "pose": list(self.pose), "dt": self.dt}

    @classmethod
    def from_state(cls, d: dict) -> Propagation:
        sums = [[float(v) for v in s] for s in d["sums"]]
        inj = [float(v) for v in d["inj"]]
        if not sums or any(len(s) != N_SUMS for s in sums) or len(inj) != _N_INJ:
            raise ValueError("propagation state: wrong number of sums")
        if not all(math.isfinite(v) for v in (*inj, *(v for s in sums for v in s), *d["pose"])):
            raise ValueError("propagation state: non-finite values")
        p = cls(d["pose"], len(sums), float(d["dt"]))
        p.sums, p.inj = sums, inj
        return p


class RateWalk:
    """The heading-rate error of a *frozen* gyro-bias estimate through one dead-reckoning, which the
    fitted model cannot see (while VIO is healthy the estimator tracks the bias, so its windows show
    no persistent rate error): a constant part β₀ (variance p: the estimate's own when it froze) and a
    random walk (spectral density q [rad²/s³]: the estimator's bias walk), on the steps whose heading
    comes from the compensated gyro. With β_n = β₀ + Σ_{m≤n} η_m, η_m ~ N(0, q·w_m) (w_m the time of
    step m), the pose error at the end (X, Y) is Σ_n g_n β_n v_n, v_n = (−(Y − y_n), X − x_n, 1), g_n
    the duration of step n if its heading is the gyro's (else 0), so

        P = p·S Sᵀ + q·Σ_m w_m S_m S_mᵀ,   S_m = Σ_{n≥m} g_n v_n,  S = S_1,

    in O(1) from 13 prefix sums (positions relative to the start, against cancellation). The constant
    part alone grows as t², the walk as t³ (σ_θ = √(q t³ / 3) for a pure-gyro heading)."""

    __slots__ = ("origin", "s")

    def __init__(self, origin=(0.0, 0.0, 0.0), sums: list[float] | None = None) -> None:
        self.origin = (float(origin[0]), float(origin[1]))
        self.s = [0.0] * 13 if sums is None else [float(v) for v in sums]
        if len(self.s) != 13 or not all(math.isfinite(v) for v in self.s):
            raise ValueError("rate walk: 13 finite sums expected")

    def step(self, pose_after, w: float, g: float) -> None:
        """One step: pose after it (odom frame), w its duration [s], g its duration if its heading is
        the gyro's (else 0)."""
        s = self.s
        A, Ax, Ay = s[0], s[1], s[2]  # Σ g, Σ g x, Σ g y before this step (η_m acts from step m on)
        s[3] += w
        s[4] += w * A
        s[5] += w * Ax
        s[6] += w * Ay
        s[7] += w * A * A
        s[8] += w * A * Ax
        s[9] += w * A * Ay
        s[10] += w * Ax * Ax
        s[11] += w * Ay * Ay
        s[12] += w * Ax * Ay
        x, y = float(pose_after[0]) - self.origin[0], float(pose_after[1]) - self.origin[1]
        s[0] += g
        s[1] += g * x
        s[2] += g * y

    def covariance(self, pose, p: float, q: float) -> np.ndarray:
        """3×3 at the current pose (odom frame) for the constant part's variance p [(rad/s)²] and the
        walk's density q [rad²/s³]."""
        X, Y = float(pose[0]) - self.origin[0], float(pose[1]) - self.origin[1]
        A, Ax, Ay, W, WA, WAx, WAy, WAA, WAAx, WAAy, WAxAx, WAyAy, WAxAy = self.s
        # Σ w a², Σ w a ax, … with a_m = A − A'_m etc. (A'_m: the sums before step m)
        aa = A * A * W - 2 * A * WA + WAA
        a_ax = A * Ax * W - A * WAx - Ax * WA + WAAx
        a_ay = A * Ay * W - A * WAy - Ay * WA + WAAy
        axax = Ax * Ax * W - 2 * Ax * WAx + WAxAx
        ayay = Ay * Ay * W - 2 * Ay * WAy + WAyAy
        axay = Ax * Ay * W - Ax * WAy - Ay * WAx + WAxAy
        # S_m = (−u_m, r_m, a_m), u = Y a − ay, r = X a − ax
        uu = Y * Y * aa - 2 * Y * a_ay + ayay
        rr = X * X * aa - 2 * X * a_ax + axax
        ur = X * Y * aa - Y * a_ax - X * a_ay + axay
        ua = Y * aa - a_ay
        ra = X * aa - a_ax
        walk = np.array([[uu, -ur, -ua], [-ur, rr, ra], [-ua, ra, aa]])
        S = np.array([-(Y * A - Ay), X * A - Ax, A])
        return p * np.outer(S, S) + q * walk

    def state(self) -> dict:
        return {"origin": list(self.origin), "sums": list(self.s)}

    @classmethod
    def from_state(cls, d: dict) -> RateWalk:
        o = d["origin"]
        if len(o) != 2 or not all(math.isfinite(float(v)) for v in o):
            raise ValueError("rate walk: bad origin")
        return cls((float(o[0]), float(o[1]), 0.0), d["sums"])


class EndedWalks:
    """The RateWalk terms of dead-reckonings that have ended, kept by an open-loop odometry (the
    corrected one keeps the heading error of every outage it crossed with a frozen bias estimate).
    Each is quadratic in the end position, p and q fixed when it ended, so their sum is six 3×3
    coefficients about one origin: O(1) however many outages a session has."""

    def __init__(self, origin=(0.0, 0.0, 0.0), coef=None) -> None:
        self.origin = (float(origin[0]), float(origin[1]))
        self.c = np.zeros((6, 3, 3)) if coef is None else np.asarray(coef, dtype=float).reshape(6, 3, 3)
        if not np.all(np.isfinite(self.c)):
            raise ValueError("ended walks: non-finite coefficients")

    def add(self, walk: RateWalk, p: float, q: float) -> None:
        ox, oy = self.origin
        f = lambda dx, dy: walk.covariance((ox + dx, oy + dy), p, q)  # noqa: E731
        f00, fp0, fm0, f0p, f0m, fpp = f(0, 0), f(1, 0), f(-1, 0), f(0, 1), f(0, -1), f(1, 1)
        cx, cxx = 0.5 * (fp0 - fm0), 0.5 * (fp0 + fm0) - f00
        cy, cyy = 0.5 * (f0p - f0m), 0.5 * (f0p + f0m) - f00
        self.c += np.stack([f00, cx, cy, cxx, cyy, fpp - f00 - cx - cy - cxx - cyy])

    def covariance(self, pose) -> np.ndarray:
        X, Y = float(pose[0]) - self.origin[0], float(pose[1]) - self.origin[1]
        c = self.c
        return c[0] + X * c[1] + Y * c[2] + X * X * c[3] + Y * Y * c[4] + X * Y * c[5]

    def state(self) -> dict:
        return {"origin": list(self.origin), "coef": self.c.ravel().tolist()}

    @classmethod
    def from_state(cls, d: dict) -> EndedWalks:
        o = d["origin"]
        if len(o) != 2 or not all(math.isfinite(float(v)) for v in o):
            raise ValueError("ended walks: bad origin")
        return cls((float(o[0]), float(o[1])), d["coef"])


class OutageWalks:
    """The frozen-bias heading terms of one open-loop odometry: the RateWalk of the outage under way
    (begun with the estimate's variance p when the bias estimate froze) and the EndedWalks of those
    it has crossed. The walk's density q is passed at use (it is fitted online)."""

    def __init__(self, origin=(0.0, 0.0, 0.0)) -> None:
        self.walk: RateWalk | None = None
        self.p = 0.0
        self.ended = EndedWalks(origin)

    def update(self, frozen: bool, pose, p: float, q: float) -> None:
        """Before the step of a sample: begin a walk when the estimate freezes, end it when it thaws."""
        if frozen and self.walk is None:
            self.walk, self.p = RateWalk(pose), float(p)
        elif not frozen and self.walk is not None:
            self.ended.add(self.walk, self.p, q)
            self.walk = None

    def step(self, pose_after, w: float, g: float) -> None:
        if self.walk is not None:
            self.walk.step(pose_after, w, g)

    def covariance(self, pose, q: float) -> np.ndarray:
        P = self.ended.covariance(pose)
        return P if self.walk is None else P + self.walk.covariance(pose, self.p, q)

    def state(self) -> dict:
        return {"walk": None if self.walk is None else self.walk.state(), "p": self.p, "ended": self.ended.state()}

    @classmethod
    def from_state(cls, d: dict) -> OutageWalks:
        w = cls()
        w.walk = None if d["walk"] is None else RateWalk.from_state(d["walk"])
        w.p = float(d["p"])
        if not (math.isfinite(w.p) and w.p >= 0.0):
            raise ValueError("outage walks: bad p")
        w.ended = EndedWalks.from_state(d["ended"])
        return w


def basis(d, X: float, Y: float) -> np.ndarray:
    """Basis matrices (unique entries, (N_PARAMS, 6)) from summed features d and the end position."""
    B = np.zeros((N_PARAMS, 6))
    for i in range(3):
        a, b, c = d[_WXY + 3 * i], d[_WXY + 3 * i + 1], d[_WXY + 3 * i + 2]
        B[i] = (a, c, 0.0, b, 0.0, 0.0)  # white x: g = (cos, sin, 0)
        B[3 + i] = (c, a, 0.0, -b, 0.0, 0.0)  # white y: g = (−sin, cos, 0)
        F, Fx, Fy, Fxx, Fyy, Fxy = d[_WT + 6 * i : _WT + 6 * i + 6]
        # white θ: v_n = (−(Y − y_n), X − x_n, 1), Σ f v vᵀ
        B[6 + i] = (
            Y * Y * F - 2 * Y * Fy + Fyy,
            X * X * F - 2 * X * Fx + Fxx,
            F,
            -(X * Y * F - Y * Fx - X * Fy + Fxy),
            -(Y * F - Fy),
            X * F - Fx,
        )
    for i in range(3):  # persistent heading errors: S = Σ g v_n, B = S Sᵀ
        G, Gx, Gy = d[_BT + 3 * i : _BT + 3 * i + 3]
        sx, sy, st = -(Y * G - Gy), X * G - Gx, G
        B[9 + i] = (sx * sx, sy * sy, st * st, sx * sy, sx * st, sy * st)
    cx, cy = d[_BXY], d[_BXY + 1]  # Σ dx (cos, sin)
    B[12] = (cx * cx, cy * cy, 0.0, cx * cy, 0.0, 0.0)  # distance scale: S = (Σ dx c, Σ dx s, 0)
    B[13] = (cy * cy, cx * cx, 0.0, -cx * cy, 0.0, 0.0)  # lateral: S = (−Σ dx s, Σ dx c, 0)
    B[14, 0] = B[15, 1] = B[16, 2] = 1.0
    return B


def entries(theta, d, X: float, Y: float) -> list[float]:
    """θ · basis(d, X, Y) in plain floats (the per-sample path; basis() serves the fit): the unique
    entries (xx yy θθ xy xθ yθ) of Σ_j θ_j B_j, label constants excluded."""
    th = [float(v) for v in theta]
    xx = yy = tt = xy = xt = yt = 0.0
    for i in range(3):
        a, b, c = d[_WXY + 3 * i], d[_WXY + 3 * i + 1], d[_WXY + 3 * i + 2]
        qx, qy, qt = th[i], th[3 + i], th[6 + i]
        xx += qx * a + qy * c
        yy += qx * c + qy * a
        xy += (qx - qy) * b
        F, Fx, Fy, Fxx, Fyy, Fxy = d[_WT + 6 * i : _WT + 6 * i + 6]
        xx += qt * (Y * Y * F - 2 * Y * Fy + Fyy)
        yy += qt * (X * X * F - 2 * X * Fx + Fxx)
        tt += qt * F
        xy -= qt * (X * Y * F - Y * Fx - X * Fy + Fxy)
        xt -= qt * (Y * F - Fy)
        yt += qt * (X * F - Fx)
        G, Gx, Gy = d[_BT + 3 * i : _BT + 3 * i + 3]
        sx, sy, st = -(Y * G - Gy), X * G - Gx, G
        bt = th[9 + i]
        xx += bt * sx * sx
        yy += bt * sy * sy
        tt += bt * st * st
        xy += bt * sx * sy
        xt += bt * sx * st
        yt += bt * sy * st
    cx, cy = d[_BXY], d[_BXY + 1]
    bx, by = th[12], th[13]
    xx += bx * cx * cx + by * cy * cy
    yy += bx * cy * cy + by * cx * cx
    xy += (bx - by) * cx * cy
    return [xx, yy, tt, xy, xt, yt]


def to_matrix(u6: np.ndarray) -> np.ndarray:
    P = np.empty((3, 3))
    P[_IU] = u6
    P[_IU[1], _IU[0]] = u6
    return P


def covariance(theta: np.ndarray, B: np.ndarray) -> np.ndarray:
    """3×3 covariance Σ_j θ_j B_j from basis entries B (N_PARAMS, 6)."""
    return to_matrix(np.asarray(theta) @ B)


def rotate_xy(P: np.ndarray, angle: float) -> np.ndarray:
    """P expressed in a frame rotated by −angle (x, y block and its θ cross terms)."""
    c, s = math.cos(angle), math.sin(angle)
    R = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return R @ P @ R.T


def rotate_entries(B: np.ndarray, angle: float) -> np.ndarray:
    """rotate_xy() of every row of unique entries B (..., 6) (xx yy θθ xy xθ yθ) at once."""
    c, s = math.cos(angle), math.sin(angle)
    xx, yy, tt, xy, xt, yt = (B[..., k] for k in range(6))
    out = np.empty_like(B)
    out[..., 0] = c * c * xx + 2 * c * s * xy + s * s * yy
    out[..., 1] = s * s * xx - 2 * c * s * xy + c * c * yy
    out[..., 2] = tt
    out[..., 3] = (c * c - s * s) * xy + c * s * (yy - xx)
    out[..., 4] = c * xt + s * yt
    out[..., 5] = -s * xt + c * yt
    return out


def cap_heading(P: np.ndarray) -> np.ndarray:
    """A covariance whose heading variance is at most π² (beyond that the heading is unknown); the θ
    row and column are scaled together, so the matrix stays positive semi-definite."""
    if P[2, 2] <= HEADING_VAR_MAX:
        return P
    k = math.sqrt(HEADING_VAR_MAX / P[2, 2])
    Q = P.copy()
    Q[2, :] *= k
    Q[:, 2] *= k
    return Q


def publishable(P) -> np.ndarray:
    """P made exactly symmetric and positive semi-definite (rounding in long prefix sums can leave
    eigenvalues of −1e−15), its heading variance capped at π²: what goes into a message."""
    P = np.asarray(P, dtype=float)
    xx, yy, tt = float(P[0, 0]), float(P[1, 1]), float(P[2, 2])
    xy, xt, yt = 0.5 * float(P[0, 1] + P[1, 0]), 0.5 * float(P[0, 2] + P[2, 0]), 0.5 * float(P[1, 2] + P[2, 1])
    m2 = xx * yy - xy * xy
    det = xx * (yy * tt - yt * yt) - xy * (xy * tt - yt * xt) + xt * (xy * yt - yy * xt)
    Q = np.array([[xx, xy, xt], [xy, yy, yt], [xt, yt, tt]])
    if not (xx > 0.0 and m2 > 0.0 and det > 0.0):  # not clearly positive definite: project
        w, V = np.linalg.eigh(Q)
        if w[0] < 0.0:
            Q = (V * np.maximum(w, 0.0)) @ V.T
            Q = 0.5 * (Q + Q.T)
    return cap_heading(Q)


@dataclass
class _Window:
    horizon: float
    t0: float
    mark: tuple  # Propagation.mark() at the start
    label0: tuple[float, float, float]


@dataclass
class _Fit:
    """Weighted normal equations in normalised parameters φ = θ / θ_prior."""

    A: np.ndarray = field(default_factory=lambda: np.zeros((N_PARAMS, N_PARAMS)))
    b: np.ndarray = field(default_factory=lambda: np.zeros(N_PARAMS))
    t: float | None = None  # sensor time of the last update


class ErrorModel:
    """Online fit of one source's error model (module docstring). Feed it every sample with the
    source's Propagation (after its step) and the sample's label (None if invalid)."""

    def __init__(self, prior: dict[str, float], cfg: ErrorModelConfig | None = None) -> None:
        self.cfg = cfg or ErrorModelConfig()
        missing = set(PARAMS) - set(prior)
        if missing:
            raise ValueError(f"prior lacks {sorted(missing)}")
        self.prior = np.array([float(prior[k]) for k in PARAMS])
        if np.any(self.prior <= 0):
            raise ValueError("prior parameters must be positive")
        self.theta = self.prior.copy()
        self.fit = _Fit()
        self.windows: list[_Window] = []
        self.next_start = {h: -math.inf for h in self.cfg.horizons}
        self.n_windows = {h: 0 for h in self.cfg.horizons}  # closed and fitted, per horizon
        self.n_closed = 0
        self.fitted = False

    # -- feeding ---------------------------------------------------------------------------
    def reset_windows(self) -> None:
        """Lost samples: the source did not integrate them, so no open window can be scored."""
        self.windows.clear()
        self.next_start = {h: -math.inf for h in self.cfg.horizons}

    def observe(self, t: float, prop: Propagation, label, kind: int = 0) -> None:
        """Sample at sensor time t [s], after the source's step (prop: the source's trajectory, whose
        steps of `kind` this model describes); label = VIO (x, y, θ) or None. A window in which the
        trajectory took steps of another kind (e.g. the kinematic fallback) or had covariance injected
        is not scored."""
        if label is None:
            return
        label = (float(label[0]), float(label[1]), float(label[2]))
        still_open = []
        for w in self.windows:
            if t - w.t0 >= w.horizon - 1e-9:
                if _pure(prop, w.mark, kind):
                    self._close(w, t, prop, label, kind)
            else:
                still_open.append(w)
        self.windows = still_open
        for h in self.cfg.horizons:
            if t >= self.next_start[h]:
                self.windows.append(_Window(h, t, prop.mark(), label))
                self.next_start[h] = t + self._spacing(h)

    def _spacing(self, h: float) -> float:
        """Seconds between the starts of two windows of horizon h."""
        return max(h / self.cfg.starts_per_horizon, self.cfg.min_spacing)

    def _close(self, w: _Window, t: float, prop: Propagation, label, kind: int) -> None:
        pose0 = w.mark[2]
        rel_src = relative_scalar(pose0, prop.pose)
        rel_vio = relative_scalar(w.label0, label)
        e = np.array([rel_vio[0] - rel_src[0], rel_vio[1] - rel_src[1], wrap_scalar(rel_vio[2] - rel_src[2])])
        # The basis in the window's start frame (the source's frame rotated by its start heading).
        Bs = rotate_entries(prop.basis_since(w.mark, kind), pose0[2])  # (N_PARAMS, 6)
        y = np.outer(e, e)[_IU]
        P = to_matrix(self.theta @ Bs)
        d = np.sqrt(np.maximum(np.diag(P), 1e-18))
        Pii, Pjj = d[_IU[0]] ** 2, d[_IU[1]] ** 2
        # Each horizon counts as much per unit of time as any other: windows of horizon H start every
        # spacing(H) seconds, so their equations weigh spacing(H) / min_spacing (else the many short
        # windows decide alone how the error grows over an outage).
        wgt = self._spacing(w.horizon) / self.cfg.min_spacing / (Pii * Pjj + P[_IU] ** 2)
        X = Bs.T * self.prior  # (6, N_PARAMS) in normalised parameters
        f = self.fit
        lam = 1.0 if f.t is None else math.exp(-max(t - f.t, 0.0) / self.cfg.forget_s)
        f.A = lam * f.A + (X.T * wgt) @ X
        f.b = lam * f.b + (X.T * wgt) @ y
        f.t = t
        self.n_windows[w.horizon] += 1
        self.n_closed += 1
        if self.n_closed >= self.cfg.min_windows and self.n_closed % self.cfg.refit_every == 0:
            self.solve()

    def solve(self) -> None:
        """NNLS on the accumulated normal equations plus the prior ridge: θ ← θ_prior · φ."""
        phi = ridge_nnls(self.fit.A, self.fit.b, np.full(N_PARAMS, self.cfg.prior_weight))
        if phi is not None:
            self.theta = self.prior * phi
            self.fitted = True

    # -- using -----------------------------------------------------------------------------
    @property
    def label_noise(self) -> np.ndarray:
        """(3,) the fitted constants c_x, c_y, c_θ: the noise of a window's two VIO poses."""
        return self.theta[_C:].copy()

    def params(self) -> dict[str, float]:
        return dict(zip(PARAMS, (float(v) for v in self.theta)))

    def status(self) -> dict:
        return {
            "fitted": self.fitted,
            "windows": {f"{h:g}s": n for h, n in self.n_windows.items()},
            "params": self.params(),
        }

    # -- persistence -----------------------------------------------------------------------
    def state(self) -> dict:
        """The fit (parameters, normal equations) and the open windows: a restart continues exactly."""
        return {
            "windows": [
                {
                    "horizon": w.horizon,
                    "t0": w.t0,
                    "sums": w.mark[0],
                    "inj": w.mark[1],
                    "pose": list(w.mark[2]),
                    "label0": list(w.label0),
                }
                for w in self.windows
            ],
            "next_start": [None if math.isinf(v) else v for v in (self.next_start[h] for h in self.cfg.horizons)],
            "cfg": self.cfg.to_dict(),
            "prior": self.prior.tolist(),
            "theta": self.theta.tolist(),
            "A": self.fit.A.ravel().tolist(),
            "b": self.fit.b.tolist(),
            "t": self.fit.t,
            "n_windows": [self.n_windows.get(h, 0) for h in self.cfg.horizons],
            "n_closed": self.n_closed,
            "fitted": self.fitted,
        }

    @classmethod
    def from_state(cls, d: dict) -> ErrorModel:
        cfg = ErrorModelConfig.from_dict(d["cfg"])
        m = cls(dict(zip(PARAMS, d["prior"])), cfg)
        theta = np.asarray(d["theta"], dtype=float)
        A = np.asarray(d["A"], dtype=float).reshape(N_PARAMS, N_PARAMS)
        b = np.asarray(d["b"], dtype=float)
        if theta.shape != (N_PARAMS,) or b.shape != (N_PARAMS,) or np.any(theta < 0):
            raise ValueError("error model state: wrong shapes or negative parameters")
        if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(A)) and np.all(np.isfinite(b))):
            raise ValueError("error model state: non-finite values")
        m.theta, m.fit = theta, _Fit(A, b, None if d["t"] is None else float(d["t"]))
        m.n_windows = dict(zip(cfg.horizons, (int(v) for v in d["n_windows"])))
        m.n_closed, m.fitted = int(d["n_closed"]), bool(d["fitted"])
        for w in d.get("windows", []):
            sums = [[float(v) for v in k] for k in w["sums"]]
            inj = [float(v) for v in w["inj"]]
            if any(len(k) != N_SUMS for k in sums) or len(inj) != _N_INJ or float(w["horizon"]) not in cfg.horizons:
                raise ValueError("error model state: malformed window")
            pose, label0 = as_tuple(w["pose"]), as_tuple(w["label0"])
            m.windows.append(_Window(float(w["horizon"]), float(w["t0"]), (sums, inj, pose), label0))
        starts = d.get("next_start")
        if starts is not None:
            # JSON has no infinity: a horizon not started yet is saved as null
            m.next_start = {h: -math.inf if v is None else float(v) for h, v in zip(cfg.horizons, starts)}
        return m


def ridge_nnls(A: np.ndarray, b: np.ndarray, alpha: np.ndarray) -> np.ndarray | None:
    """The non-negative φ of the normal equations A φ = b with a ridge α_j pulling each φ_j toward 1
    (parameters in units of their prior): (A + diag α) φ = b + α. None if A + diag α is not positive
    definite or the solution is not finite (the caller keeps its previous fit)."""
    try:
        L = np.linalg.cholesky(A + np.diag(alpha))
    except np.linalg.LinAlgError:
        return None
    phi, _ = nnls(L.T, np.linalg.solve(L, b + alpha))
    return phi if np.all(np.isfinite(phi)) else None


def _pure(prop: Propagation, mark, kind: int) -> bool:
    """True if, since mark, the trajectory took steps of `kind` only and had nothing injected."""
    for k, (now, then) in enumerate(zip(prop.sums, mark[0])):
        if k != kind and now[_WT] != then[_WT]:  # the dt feature's Σ f moved: steps of kind k were taken
            return False
    return prop.inj == mark[1]

"""Physical consistency of a fused stream: what the sensors say about each other, and about the robot.

Three sensors see the same motion: the wheels (speeds and, through the track, yaw rate), the IMU
(specific force with gravity, angular rate) and the labels (poses). On any real drive they must
agree in ways no calibration can change: the gyro's yaw rate has the sign of the wheels' and the
labels'; gravity reads +9.81 m/s² on base_link z at rest (REP-103/145); the labels move about as
far as the wheels do. `analyze()` measures all of it on the 25 Hz fused stream (so it runs the same
on a bag, a fused MCAP file and a live ROS 2 source), and estimates what `odomlearn calibrate`
writes: the IMU mount correction, the accelerometer's sign convention, the effective track, the
wheel-speed and label scales, and the time offsets of the IMU and the labels against the wheels.

Each result is a Finding: ``refuse`` when it cannot be physical (an inverted yaw axis, swapped
wheels, gravity upside down or in the wrong unit, a label scale off by orders of magnitude): the
data would train garbage, so import and the bridge stop with that one line and its fix; ``warn``
when it is large but plausible (a scale or track the model can learn, a tilt, a time offset):
reported loudly with the estimate; ``info`` otherwise.

Yaw sense is decided by a vote: the pairwise correlations of the gyro's, the wheels' and the labels'
yaw rates say which one of the three is inverted (with two sources, gravity breaks the tie as far as
it can). The wheels' yaw rate uses the robot description's effective track; its scale does not
matter for the correlations.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from odomlearn.common.odometry import se2
from odomlearn.common.odometry.kinematics import wheel_twist
from odomlearn.common.odometry.robot import RobotDescription
from odomlearn.common.odometry.rotations import matrix_rpy
from odomlearn.common.wire.channels import DT

log = logging.getLogger(__name__)
G = 9.80665

# Thresholds (dimensionless ratios, correlations, degrees, seconds).
R_CLEAR = 0.5  # |r| above this: two signals clearly agree (r > 0) or are inverted (r < 0)
SCALE_OK, SCALE_PLAUSIBLE = (0.9, 1.11), (0.5, 2.0)  # label/wheel distance ratio
TRACK_OK, TRACK_PLAUSIBLE = (0.8, 1.25), (0.5, 2.0)  # estimated / described effective track
TILT_WARN, TILT_REFUSE = 5.0, 25.0  # gravity off base_link z [deg]
YAW_WARN, YAW_REFUSE = 5.0, 30.0  # IMU forward axis off base_link x [deg]
OFFSET_WARN = 0.02  # s
MIN_TURN_S, MIN_MOVE_S, MIN_STRETCHES = 3.0, 5.0, 10  # excitation needed for each estimate


@dataclass(frozen=True)
class Finding:
    level: str  # refuse | warn | info
    what: str  # imu.yaw_axis, wheels.sides, labels.scale, ...
    message: str  # one line, with the estimate and the fix

    def __str__(self) -> str:
        return self.message


class ConsistencyError(Exception):
    """Physically impossible data: one line naming what is wrong and how to fix it."""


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


@dataclass
class MountEstimate:
    """What the data says about the IMU in the stream's current base frame."""

    correction: np.ndarray  # C: v_base = C · v_current (identity when the mount is right)
    accel_sign: float  # +1 specific force; −1 the accelerometer reports acceleration (or a left-handed frame)
    tilt_deg: float  # angle between the true up axis and the current z
    yaw_deg: float  # rotation of the forward axis about up
    gravity: float  # |mean specific force| at rest [m/s²]
    r_yaw: float  # correlation of the gyro about up with the reference yaw rate
    r_forward: float  # correlation of the forward accelerometer with the wheel acceleration
    reference: str  # which yaw rate the up axis was signed with: wheels or labels


@dataclass
class Analysis:
    n: int
    estimates: dict[str, float] = field(default_factory=dict)
    findings: list[Finding] = field(default_factory=list)
    mount: MountEstimate | None = None

    @property
    def refusals(self) -> list[Finding]:
        return [f for f in self.findings if f.level == "refuse"]

    def lines(self) -> list[str]:
        return [f"{f.level}: {f.message}" for f in self.findings]


# ----------------------------------------------------------------------------------------------
# Signal helpers
# ----------------------------------------------------------------------------------------------


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) < 10 or np.std(a) < 1e-9 or np.std(b) < 1e-9:
        return 0.0
    return float(np.corrcoef(a, b)[0, 1])


def _smooth(x: np.ndarray, n: int = 5) -> np.ndarray:
    k = np.ones(n) / n
    if x.ndim == 1:
        return np.convolve(x, k, "same")
    return np.stack([np.convolve(x[:, j], k, "same") for j in range(x.shape[1])], axis=1)


def _contiguous(seq: np.ndarray) -> np.ndarray:
    """(N,) bool: sample i follows sample i − 1 on the grid (no skipped sample in between)."""
    out = np.zeros(len(seq), dtype=bool)
    out[1:] = np.diff(seq) == 1
    return out


def _rest(sig: Signals) -> np.ndarray:
    v, dv = 0.5 * (sig.v_l + sig.v_r), sig.v_r - sig.v_l
    return (np.abs(_smooth(v, 9)) < 0.01) & (np.abs(_smooth(dv, 9)) < 0.01)


def _label_rates(sig: Signals) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mask, forward speed, yaw rate) of the labels between consecutive valid samples."""
    ok = np.zeros(len(sig), dtype=bool)
    fwd, yaw = np.zeros(len(sig)), np.zeros(len(sig))
    if len(sig) < 2:
        return ok, fwd, yaw
    ok[1:] = sig.valid[1:] & sig.valid[:-1] & _contiguous(sig.seq)[1:]
    d = se2.relative(sig.label[:-1], sig.label[1:])
    fwd[1:], yaw[1:] = d[:, 0] / DT, d[:, 2] / DT
    fwd[~ok], yaw[~ok] = 0.0, 0.0  # across a gap (or from a held pose) there is no rate
    return ok, fwd, yaw


def _lag(a: np.ndarray, b: np.ndarray, max_lag_s: float = 0.5, upsample: int = 16) -> tuple[float, float]:
    """Lag [s] by which a follows b (a(t) ≈ b(t − lag)) and the correlation of their changes at it:
    the peak of the cross-correlation, band-limited-interpolated to DT/upsample (zero-padded cross
    spectrum), so that offsets of a fraction of a sample are not pulled toward whole samples."""
    # Differenced first (pre-whitening): yaw rates are mostly plateaus, whose broad correlation peak
    # the edges of the record can shift; their changes correlate sharply.
    a, b = np.diff(a), np.diff(b)
    a, b = a - a.mean(), b - b.mean()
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


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else v


def _fmt_rot(R: np.ndarray) -> str:
    roll, pitch, yaw = (180.0 if d == -180.0 else d for d in (round(math.degrees(a), 1) + 0.0 for a in matrix_rpy(R)))
    return f"{{rpy_deg: [{roll:g}, {pitch:g}, {yaw:g}]}}"


# ----------------------------------------------------------------------------------------------
# Estimates
# ----------------------------------------------------------------------------------------------


def yaw_vote(r_gw: float, r_gl: float | None, r_wl: float | None) -> str | None:
    """Which yaw rate is the odd one out (gyro, wheels, labels), or None when they agree or it is
    not clear; 'gyro|wheels' when only two sources disagree."""
    if r_gl is None or r_wl is None:
        return "gyro|wheels" if r_gw < -R_CLEAR else None
    neg = {k for k, r in (("gw", r_gw), ("gl", r_gl), ("wl", r_wl)) if r < -R_CLEAR}
    for odd, pair in (("gyro", {"gw", "gl"}), ("wheels", {"gw", "wl"}), ("labels", {"gl", "wl"})):
        if pair <= neg and len(neg) == 2:
            return odd
    return None


def estimate_mount(sig: Signals, robot: RobotDescription) -> MountEstimate | None:
    """The IMU's true axes in the current base frame: up from gravity (signed by the gyro's rotation
    sense against the wheels, or the labels when the wheels are the inverted ones), forward from the
    horizontal acceleration that follows the wheels' acceleration. None without enough motion."""
    if len(sig) < 50:
        return None
    v, w_wheel = wheel_twist(sig.v_l, sig.v_r, robot.track_eff)
    rest = _rest(sig)
    bias = np.median(sig.gyro[rest], axis=0) if rest.sum() >= 25 else np.zeros(3)
    gyro = sig.gyro - bias
    ok_l, _, w_label = _label_rates(sig)
    reference, w_ref, sel = "wheels", w_wheel, np.abs(w_wheel) > 0.05
    r_gw = _corr(gyro[:, 2], w_wheel)
    r_gl = _corr(gyro[ok_l, 2], w_label[ok_l]) if ok_l.sum() > 100 else None
    r_wl = _corr(w_wheel[ok_l], w_label[ok_l]) if ok_l.sum() > 100 else None
    if yaw_vote(r_gw, r_gl, r_wl) == "wheels":
        reference, w_ref, sel = "labels", w_label, ok_l & (np.abs(w_label) > 0.05)
    if sel.sum() * DT < MIN_TURN_S:
        return None
    z_gyro = _unit((gyro[sel] * w_ref[sel, None]).sum(axis=0))
    g_samples = sig.acc[rest] if rest.sum() >= 25 else sig.acc
    g_vec = g_samples.mean(axis=0)
    g_dir = _unit(g_vec)
    cos = float(np.dot(g_dir, z_gyro))
    accel_sign = 1.0 if cos >= 0 else -1.0
    # Up: gravity's direction (precise) when it agrees with the gyro's axis, else the gyro's.
    up = accel_sign * g_dir if abs(cos) > math.cos(math.radians(30)) else z_gyro
    acc = accel_sign * sig.acc
    P = np.eye(3) - np.outer(up, up)
    a_h = _smooth(acc @ P.T)
    # Horizontal specific force = forward · (dv/dt) + left · (v·ω): both regressors at once, so
    # centripetal acceleration in turns does not leak into the forward axis.
    a_fwd = _smooth(np.gradient(_smooth(v), DT))
    a_lat = _smooth(v * (gyro @ up))
    moving = (np.abs(a_fwd) > 0.05) | (np.abs(a_lat) > 0.05)
    x_dir = None
    if moving.sum() > 25:
        X = np.stack([a_fwd[moving], a_lat[moving]], axis=1)
        coef, *_ = np.linalg.lstsq(X, a_h[moving], rcond=None)
        w_f, w_l = float(np.dot(X[:, 0], X[:, 0])), float(np.dot(X[:, 1], X[:, 1]))
        x_dir = _unit(P @ (w_f * coef[0] + w_l * np.cross(coef[1], up)))
    if x_dir is None or np.linalg.norm(x_dir) < 0.5:
        # No acceleration to tell forward by: keep the current forward axis, levelled.
        x_dir = _unit(P @ np.array([1.0, 0.0, 0.0]))
    C = np.stack([x_dir, np.cross(up, x_dir), up])
    r_yaw = _corr((gyro[sel] @ up), w_ref[sel])
    r_fwd = _corr(a_h[moving] @ x_dir, a_fwd[moving]) if moving.sum() > 25 else 0.0
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(up[2])))))
    return MountEstimate(
        correction=C,
        accel_sign=accel_sign,
        tilt_deg=tilt,
        yaw_deg=math.degrees(math.atan2(x_dir[1], x_dir[0])),
        gravity=float(np.linalg.norm(g_vec)),
        r_yaw=r_yaw,
        r_forward=r_fwd,
        reference=reference,
    )


def corrected(sig: Signals, mount: MountEstimate | None) -> Signals:
    """The signals with the mount correction applied (v = C · accel_sign · a, C · ω)."""
    if mount is None:
        return sig
    C = mount.correction
    return Signals(sig.seq, sig.v_l, sig.v_r, (mount.accel_sign * sig.acc) @ C.T, sig.gyro @ C.T, sig.label, sig.valid)


def estimate_track(sig: Signals) -> tuple[float | None, float]:
    """Effective track [m]: (v_r − v_l) against the gyro's yaw rate (least squares through 0), and the
    turning time [s] it rests on."""
    rest = _rest(sig)
    bias = float(np.median(sig.gyro[rest, 2])) if rest.sum() >= 25 else 0.0
    w = sig.gyro[:, 2] - bias
    dv = sig.v_r - sig.v_l
    sel = np.abs(w) > 0.1
    if sel.sum() * DT < MIN_TURN_S:
        return None, float(sel.sum() * DT)
    return float(np.dot(dv[sel], w[sel]) / np.dot(w[sel], w[sel])), float(sel.sum() * DT)


def stretch_scale(sig: Signals, seconds: float = 1.0) -> tuple[float | None, np.ndarray]:
    """Label distance / wheel distance over every 1 s stretch of valid labels in which the robot
    drove at least 0.1 m: the labels' forward displacement (each step in the previous label pose's
    frame, so a skid-steer's sideways slide in turns does not count) against the wheels' forward
    speed. (ratio of the sums, the per-stretch ratios)."""
    k = int(round(seconds / DT))
    ok_l, fwd_l, _ = _label_rates(sig)
    v = 0.5 * (sig.v_l + sig.v_r)
    lab_d, wheel_d = [], []
    i = 1
    while i + k <= len(sig):
        if ok_l[i : i + k].all():
            dw = float(v[i : i + k].sum() * DT)
            if abs(dw) > 0.1:
                lab_d.append(float(fwd_l[i : i + k].sum() * DT) * np.sign(dw))
                wheel_d.append(abs(dw))
            i += k
        else:
            i += 1
    if len(lab_d) < MIN_STRETCHES:
        return None, np.array(lab_d) / np.maximum(np.array(wheel_d), 1e-9) if lab_d else np.zeros(0)
    lab_a, wheel_a = np.array(lab_d), np.array(wheel_d)
    return float(lab_a.sum() / wheel_a.sum()), lab_a / wheel_a


def accel_wheel_scale(sig: Signals, seconds: float = 0.5) -> tuple[float | None, int]:
    """True speed / wheel speed from the accelerometer alone (metric, unlike labels and encoders):
    the forward specific force integrated over 0.5 s windows against the wheels' change of speed.
    The chassis pitches on its tyres when it accelerates, which tilts gravity into the forward
    axis (f_x = a − g·sin θ): θ is the gyro's pitch rate integrated and high-passed over 2 s (the
    robot is level on average). Tyre slip leaves it about a per cent rough: good enough to tell a
    wrong label scale from a wrong wheel scale."""
    k = int(round(seconds / DT))
    v = 0.5 * (sig.v_l + sig.v_r)
    rest = _rest(sig)
    few = rest.sum() < 25
    a = sig.acc[:, 0] - (0.0 if few else float(np.median(sig.acc[rest, 0])))
    wy = sig.gyro[:, 1] - (0.0 if few else float(np.median(sig.gyro[rest, 1])))
    pitch = np.cumsum(wy) * DT
    n_hp = int(round(2.0 / DT))
    pitch = pitch - np.convolve(pitch, np.ones(n_hp) / n_hp, "same")
    a = a + G * pitch
    cont = _contiguous(sig.seq)
    dv_true, dv_wheel = [], []
    for i in range(0, len(sig) - k, k):
        if cont[i + 1 : i + k + 1].all():
            dv_true.append(float(a[i + 1 : i + k + 1].sum() * DT))
            dv_wheel.append(float(v[i + k] - v[i]))
    dt_, dw = np.array(dv_true), np.array(dv_wheel)
    sel = np.abs(dw) > 0.05
    if sel.sum() < MIN_STRETCHES:
        return None, int(sel.sum())
    return float(np.dot(dt_[sel], dw[sel]) / np.dot(dw[sel], dw[sel])), int(sel.sum())


# ----------------------------------------------------------------------------------------------
# The analysis and its findings
# ----------------------------------------------------------------------------------------------


def analyze(
    seq, u, label, valid, robot: RobotDescription, rotation: np.ndarray | None = None, has_labels: bool = True
) -> Analysis:
    """Every check and estimate on a fused stream. rotation: the IMU rotation that made it (the
    topic map's), so that a fix can be given as the full rotation to write; None for a stream whose
    mount is unknown (a fused file), then fixes are given relative to its base frame."""
    sig = Signals.from_fused(seq, u, label, valid)
    a = Analysis(n=len(sig))
    if len(sig) < 50:
        a.findings.append(Finding("info", "data", f"only {len(sig)} samples: too short to check consistency"))
        return a
    _check_yaw(a, sig, robot, has_labels)
    mount = estimate_mount(sig, robot)
    a.mount = mount
    _check_mount(a, mount, rotation)
    sig_c = corrected(sig, mount if mount is not None and not a.refusals else None)
    _check_track(a, sig_c, robot)
    if has_labels and sig.valid.any():
        _check_scale(a, sig_c)
    _check_offsets(a, sig_c, robot, bool(has_labels and sig.valid.any()))
    return a


def _yaw_correlations(sig: Signals, robot: RobotDescription, has_labels: bool):
    _, w_wheel = wheel_twist(sig.v_l, sig.v_r, robot.track_eff)
    ok_l, fwd_l, w_label = _label_rates(sig)
    turning = np.abs(w_wheel) > 0.1
    r_gw = _corr(sig.gyro[:, 2], w_wheel) if turning.sum() * DT >= MIN_TURN_S else None
    r_gl = r_wl = r_v = None
    if has_labels and ok_l.sum() * DT >= MIN_MOVE_S:
        r_gl = _corr(sig.gyro[ok_l, 2], w_label[ok_l])
        r_wl = _corr(w_wheel[ok_l], w_label[ok_l])
        v = 0.5 * (sig.v_l + sig.v_r)
        r_v = _corr(_smooth(v)[ok_l], _smooth(fwd_l)[ok_l])
    return r_gw, r_gl, r_wl, r_v


def _check_yaw(a: Analysis, sig: Signals, robot: RobotDescription, has_labels: bool) -> None:
    r_gw, r_gl, r_wl, r_v = _yaw_correlations(sig, robot, has_labels)
    for k, r in (("r_gyro_wheels", r_gw), ("r_gyro_labels", r_gl), ("r_wheels_labels", r_wl), ("r_speed", r_v)):
        if r is not None:
            a.estimates[k] = r
    if r_gw is None:
        a.findings.append(Finding("info", "yaw", "not enough turning to check the yaw axes (need 3 s above 0.1 rad/s)"))
        return
    odd = yaw_vote(r_gw, r_gl, r_wl)
    pairs = f"gyro–wheels r = {r_gw:+.2f}" + (
        f", gyro–labels r = {r_gl:+.2f}, wheels–labels r = {r_wl:+.2f}" if r_gl is not None else ""
    )
    if odd == "gyro":
        a.findings.append(
            Finding("refuse", "imu.yaw_axis", f"imu: the gyro's yaw axis is inverted ({pairs}): {{fix_imu}}")
        )
    elif odd == "wheels":
        a.findings.append(
            Finding(
                "refuse",
                "wheels.sides",
                f"wheels: the wheels turn against the gyro and the labels ({pairs}): left and right are swapped; "
                "fix: swap side left/right of every joint in wheels.joints "
                "(wheel odometry: its twist's angular.z is inverted)",
            )
        )
    elif odd == "labels":
        a.findings.append(
            Finding(
                "refuse",
                "labels.yaw",
                f"labels: the label yaw turns against the gyro and the wheels ({pairs}): the label frame is mirrored "
                "(z down, NED?); fix: give the labels in a REP-103 frame (x forward, y left, z up)",
            )
        )
    elif odd == "gyro|wheels":
        a.findings.append(
            Finding(
                "refuse",
                "imu.yaw_axis",
                f"imu/wheels: the gyro's yaw rate runs against the wheels' ({pairs}) and there are no labels to tell "
                "which is wrong; fix: {fix_imu}, or swap side left/right in wheels.joints if the wheels are swapped",
            )
        )
    elif r_gw < R_CLEAR or (r_gl is not None and r_gl < R_CLEAR):
        a.findings.append(
            Finding("warn", "yaw", f"yaw rates agree only weakly ({pairs}): check the IMU mount and wheel joints")
        )
    if r_v is not None and r_v < -R_CLEAR and odd is None:
        a.findings.append(
            Finding(
                "refuse",
                "wheels.signs",
                f"wheels: the wheels say backwards when the labels move forwards (speed r = {r_v:+.2f}); "
                "fix: flip the sign of every joint in wheels.joints (or the label extrinsic yaw is 180° off)",
            )
        )


def _mount_fix(mount: MountEstimate, rotation: np.ndarray | None) -> str:
    R = mount.correction @ (rotation if rotation is not None else np.eye(3))
    fix = f"imu.rotation: {_fmt_rot(R)}"
    if mount.accel_sign < 0:
        fix += (
            ", imu.accel_scale: -1 (the accelerometer reports acceleration, not specific force, "
            "or its frame is left-handed)"
        )
    if rotation is None:
        fix += " (relative to this stream's base frame)"
    return fix


def _check_mount(a: Analysis, mount: MountEstimate | None, rotation: np.ndarray | None) -> None:
    if mount is None:
        a.findings.append(Finding("info", "imu.mount", "not enough motion to check the IMU mount"))
        for f in list(a.findings):
            if "{fix_imu}" in f.message:
                a.findings[a.findings.index(f)] = Finding(
                    f.level, f.what, f.message.replace("{fix_imu}", "check imu.rotation and imu.accel_scale")
                )
        return
    a.estimates.update(
        gravity=mount.gravity, tilt_deg=mount.tilt_deg, imu_yaw_deg=mount.yaw_deg, accel_sign=mount.accel_sign
    )
    fix = _mount_fix(mount, rotation)
    for f in list(a.findings):
        if "{fix_imu}" in f.message:
            a.findings[a.findings.index(f)] = Finding(f.level, f.what, f.message.replace("{fix_imu}", "fix: " + fix))
    if a.refusals:
        return
    g = mount.gravity
    if not 8.0 < g < 11.5:
        unit = " (it reports g: imu.accel_scale: 9.80665)" if 0.8 < g < 1.2 else ""
        a.findings.append(
            Finding(
                "refuse",
                "imu.gravity",
                f"imu: the specific force at rest is {g:.2f} m/s², not 9.81{unit}: check the IMU's units",
            )
        )
        return
    if mount.accel_sign < 0:
        a.findings.append(
            Finding(
                "refuse",
                "imu.gravity",
                f"imu: gravity reads −{g:.2f} m/s² on the gyro's up axis: the accelerometer reports acceleration, not "
                f"specific force (REP-145), or the IMU frame is left-handed; fix: {fix}",
            )
        )
        return
    for value, warn, refuse, what, text in (
        (mount.tilt_deg, TILT_WARN, TILT_REFUSE, "imu.tilt", f"gravity is {mount.tilt_deg:.1f}° off base_link z"),
        (
            abs(mount.yaw_deg),
            YAW_WARN,
            YAW_REFUSE,
            "imu.yaw",
            f"the IMU's forward axis is {mount.yaw_deg:+.1f}° off base_link x",
        ),
    ):
        if what == "imu.yaw" and abs(mount.r_forward) < 0.3:
            continue  # too little acceleration to tell forward
        if value > refuse:
            a.findings.append(Finding("refuse", what, f"imu: {text}: the mount in the topic map is wrong; fix: {fix}"))
        elif value > warn:
            a.findings.append(Finding("warn", what, f"imu: {text} (a tilted or turned mount); fix: {fix}"))


def _check_track(a: Analysis, sig: Signals, robot: RobotDescription) -> None:
    track, turning_s = estimate_track(sig)
    if track is None:
        a.findings.append(Finding("info", "track", f"only {turning_s:.1f} s of turning: effective track not estimated"))
        return
    a.estimates["track_eff"] = track
    ratio = track / robot.track_eff
    text = (
        f"effective track {track:.3f} m (wheel yaw rate against the gyro over {turning_s:.0f} s of turning) against "
        f"{robot.track_eff:.3f} m in the robot description {robot.name} ({ratio:.2f}×)"
    )
    if track <= 0:
        return  # the yaw checks above already refused
    if TRACK_OK[0] <= ratio <= TRACK_OK[1]:
        a.findings.append(Finding("info", "track", text))
    elif TRACK_PLAUSIBLE[0] <= ratio <= TRACK_PLAUSIBLE[1]:
        a.findings.append(
            Finding(
                "warn", "track", f"wheels: {text}: skid-steer slip the model can learn; odomlearn calibrate writes it"
            )
        )
    else:
        a.findings.append(
            Finding(
                "refuse",
                "track",
                f"wheels: {text}: not this robot's geometry (wrong wheel radius or robot description?); "
                "fix: --robot-description for this robot, or wheels.radius",
            )
        )


def _check_scale(a: Analysis, sig: Signals) -> None:
    scale, ratios = stretch_scale(sig)
    if scale is None:
        a.findings.append(
            Finding("info", "scale", f"only {len(ratios)} 1 s stretches of moving with labels: scale not checked")
        )
        return
    k_acc, n_acc = accel_wheel_scale(sig)
    a.estimates["label_wheel_ratio"] = scale
    if k_acc is not None:
        a.estimates["accel_wheel_scale"] = k_acc
    q1, q3 = np.percentile(ratios, [25, 75])
    text = f"labels move {scale:.3f}× the wheel distance over 1 s stretches (n = {len(ratios)}, IQR {q1:.2f}–{q3:.2f})"
    # Who is off: the accelerometer (metric) says how fast the robot really went.
    label_scale = scale / k_acc if k_acc is not None else None
    if k_acc is not None and label_scale is not None and abs(label_scale - 1) > 0.1:
        a.estimates["label_scale"] = label_scale
        a.estimates["wheel_scale"] = k_acc
        who = (
            f"the accelerometer puts the wheels at {k_acc:.2f}× and the labels at {label_scale:.2f}× true distance; "
            f"fix: labels.scale: {label_scale:.3g}"
        )
    else:
        a.estimates["label_scale"] = 1.0
        a.estimates["wheel_scale"] = scale
        check = "accelerometer check" if k_acc is not None else "no accelerometer check possible"
        who = f"the labels are metric ({check}): a wheel scale of {scale:.3f}"
    if SCALE_OK[0] <= scale <= SCALE_OK[1] and (label_scale is None or abs(label_scale - 1) <= 0.1):
        a.findings.append(Finding("info", "scale", f"{text}: {who}"))
    elif SCALE_PLAUSIBLE[0] <= scale <= SCALE_PLAUSIBLE[1]:
        a.findings.append(Finding("warn", "scale", f"labels: {text}: {who}"))
    else:
        a.findings.append(
            Finding(
                "refuse",
                "scale",
                f"labels: {text}: not a physical scale error (units? mm instead of m?); fix: labels.scale: {scale:.4g}",
            )
        )


def _check_offsets(a: Analysis, sig: Signals, robot: RobotDescription, has_labels: bool) -> None:
    _, w_wheel = wheel_twist(sig.v_l, sig.v_r, robot.track_eff)
    if (np.abs(w_wheel) > 0.1).sum() * DT < MIN_TURN_S:
        return
    lag, r = _lag(sig.gyro[:, 2], w_wheel)
    if r > R_CLEAR:
        a.estimates["imu_lag_s"] = lag
        _offset_finding(a, "imu", lag)
    if has_labels:
        ok_l, _, w_label = _label_rates(sig)
        if ok_l.mean() > 0.8:
            w_l = np.where(ok_l, w_label, 0.0)
            lag_l, r_l = _lag(_smooth(w_l, 3), _smooth(w_wheel, 3))
            if r_l > R_CLEAR:
                a.estimates["label_lag_s"] = lag_l
                _offset_finding(a, "labels", lag_l)


def _offset_finding(a: Analysis, role: str, lag: float) -> None:
    who = "the IMU's stamps" if role == "imu" else "the label stamps"
    text = (
        f"{who} {'lag' if lag > 0 else 'lead'} the wheels by {abs(lag) * 1e3:.0f} ms (cross-correlation of yaw rates)"
    )
    if abs(lag) > OFFSET_WARN:
        a.findings.append(
            Finding("warn", f"{role}.time_offset", f"{role}: {text}; fix: {role}.time_offset_s: {-lag:+.3f}")
        )
    else:
        a.findings.append(Finding("info", f"{role}.time_offset", text))


def enforce(a: Analysis, where: str, logger: logging.Logger = log) -> None:
    """Logs every warning loudly and raises ConsistencyError on the first refusal."""
    for f in a.findings:
        if f.level == "warn":
            logger.warning("%s: CHECK %s", where, f.message)
        elif f.level == "info":
            logger.info("%s: %s", where, f.message)
    if a.refusals:
        raise ConsistencyError(
            f"{where}: {a.refusals[0].message} (physically inconsistent: refused; --no-check to import anyway)"
        )

"""Scales: the gyro's unit, the wheels' geometry and the labels' unit, told apart.

Three yaw rates (gyro, wheels through the effective track, labels) and three speeds (wheels,
labels, the accelerometer's integral) see one motion. A wrong number shows up in more than one
comparison, and which comparisons it spoils names it:

| cause | gyro / labels yaw | wheels / gyro yaw (ρ) | wheels / true speed |
|---|---|---|---|
| gyro in deg/s | 57.3 | 1/57.3 | 1 |
| wrong track | 1 | off | 1 |
| wrong wheel radius (or a JointState velocity that is not rad/s) | 1 | off | = ρ |
| labels not in metres | 1 | 1 | 1 (labels/wheels: the unit, consistently) |

"true speed" is the accelerometer's (metric by construction, with the IMU's measured lag undone),
or the labels' when they are metric. The accelerometer estimate is bounded and used only with a
tight 95 % interval (block jackknife over the drive): on real robots vibration, bias and an IMU
lag leave it undetermined more often than not, and then nothing is decided from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from odomlearn.common.io.evidence import Evidence
from odomlearn.common.io.signals import (
    MIN_STRETCHES,
    MIN_TURN_S,
    Analysis,
    G,
    Signals,
    contiguous,
    label_rates,
    near,
    rest,
    smooth,
)
from odomlearn.common.odometry.robot import RobotDescription
from odomlearn.common.wire.channels import DT

if TYPE_CHECKING:
    from odomlearn.common.io.topic_map import TopicMap

DEG = 180.0 / math.pi  # a gyro in deg/s reads this many times the rad/s
SCALE_OK, SCALE_PLAUSIBLE = (0.9, 1.11), (0.5, 2.0)  # label/wheel distance ratio
TRACK_OK, TRACK_PLAUSIBLE = (0.8, 1.25), (0.5, 2.0)  # estimated / described effective track
GYRO_WARN, GYRO_REFUSE = 1.1, 2.0  # gyro / label yaw-rate factor
# Below this |correlation| the labels' yaw rate is not the gyro's motion seen twice (a GNSS track's
# heading, a noisy or rotated label frame): their ratio of magnitudes is then noise, not a scale.
GYRO_LABEL_MIN_R = 0.5
SPREAD_MAX = 0.3  # IQR / median of the per-stretch label/wheel ratios below this: one consistent scale
ACC_BOUNDS = (0.5, 2.0)  # true / wheel speed the accelerometer may report at all
ACC_CI = 0.15  # ... and, to tell a wheel radius from a track, a 95 % half-interval within ±15 %
JACKKNIFE_BLOCKS = 10
T_975_9 = 2.262  # Student's t, 97.5 %, 9 degrees of freedom (10 blocks)
UNITS = {"mm": 1000.0, "cm": 100.0, "inches": 1 / 0.0254, "feet": 1 / 0.3048}  # labels in X: scale X/m


@dataclass(frozen=True)
class AccelScale:
    """True / wheel speed from the accelerometer, with its 95 % interval."""

    k: float
    lo: float
    hi: float
    n: int  # 0.5 s windows with a clear change of wheel speed

    @property
    def bounded(self) -> bool:
        return ACC_BOUNDS[0] < self.k < ACC_BOUNDS[1]

    @property
    def determined(self) -> bool:
        """Tight enough to tell gross factors apart (a wheel radius from a track, wheels from labels)."""
        return self.k > 0 and 0.5 * (self.hi - self.lo) <= ACC_CI * self.k

    def admits(self, k: float) -> bool:
        """k is inside the 95 % interval."""
        return self.lo <= k <= self.hi

    def text(self) -> str:
        return f"{self.k:.3f} (95 % {self.lo:.2f}–{self.hi:.2f}, {self.n} accelerations)"


def accel_wheel_scale(sig: Signals, pitch: bool = True, seconds: float = 0.5) -> AccelScale | None:
    """True speed / wheel speed from the accelerometer alone (metric, unlike labels and encoders):
    the forward specific force integrated over 0.5 s windows against the wheels' change of speed.
    The IMU's lag against the wheels must be undone first (the caller does: a 150 ms lag alone
    pulls the ratio to 0.6). pitch: the chassis pitches on its tyres when it accelerates, which tilts gravity into
    the forward axis (f_x = a − g·sin θ): θ is the gyro's pitch rate integrated and high-passed
    over 2 s (the robot is level on average); off when the gyro's scale is in doubt. The interval
    is a block jackknife over 10 stretches of the drive (bias drift and vibration are not white)."""
    k = int(round(seconds / DT))
    v = 0.5 * (sig.v_l + sig.v_r)
    at_rest = rest(sig)
    few = at_rest.sum() < 25
    a = sig.acc[:, 0] - (0.0 if few else float(np.median(sig.acc[at_rest, 0])))
    if pitch:
        wy = sig.gyro[:, 1] - (0.0 if few else float(np.median(sig.gyro[at_rest, 1])))
        theta = np.cumsum(wy) * DT
        n_hp = int(round(2.0 / DT))
        a = a + G * (theta - np.convolve(theta, np.ones(n_hp) / n_hp, "same"))
    cont = contiguous(sig.seq)
    dv_true, dv_wheel = [], []
    for i in range(0, len(sig) - k, k):
        if cont[i + 1 : i + k + 1].all():
            dv_true.append(float(a[i + 1 : i + k + 1].sum() * DT))
            dv_wheel.append(float(v[i + k] - v[i]))
    y, x = np.array(dv_true), np.array(dv_wheel)
    sel = np.abs(x) > 0.05
    y, x = y[sel], x[sel]
    if len(x) < max(MIN_STRETCHES, 2 * JACKKNIFE_BLOCKS):
        return None
    est = float(np.dot(x, y) / np.dot(x, x))
    blocks = np.array_split(np.arange(len(x)), JACKKNIFE_BLOCKS)
    sxy, sxx = float(np.dot(x, y)), float(np.dot(x, x))
    loo = np.array([(sxy - np.dot(x[b], y[b])) / (sxx - np.dot(x[b], x[b])) for b in blocks])
    se = math.sqrt((JACKKNIFE_BLOCKS - 1) / JACKKNIFE_BLOCKS * float(np.sum((loo - loo.mean()) ** 2)))
    return AccelScale(est, est - T_975_9 * se, est + T_975_9 * se, len(x))


def estimate_track(sig: Signals) -> tuple[float | None, float]:
    """Effective track [m]: (v_r − v_l) against the gyro's yaw rate (least squares through 0), and the
    turning time [s] it rests on."""
    at_rest = rest(sig)
    bias = float(np.median(sig.gyro[at_rest, 2])) if at_rest.sum() >= 25 else 0.0
    w = sig.gyro[:, 2] - bias
    dv = sig.v_r - sig.v_l
    sel = np.abs(w) > 0.1
    if sel.sum() * DT < MIN_TURN_S:
        return None, float(sel.sum() * DT)
    return float(np.dot(dv[sel], w[sel]) / np.dot(w[sel], w[sel])), float(sel.sum() * DT)


def gyro_label_ratio(sig: Signals) -> tuple[float, float] | None:
    """(gyro / label yaw rate, their correlation) over the turning samples with labels (0.5 s means:
    a time offset between them does not matter); None without enough turning."""
    ok, _, w_lab = label_rates(sig)
    at_rest = rest(sig)
    bias = float(np.median(sig.gyro[at_rest, 2])) if at_rest.sum() >= 25 else 0.0
    g = smooth(np.where(ok, sig.gyro[:, 2] - bias, 0.0), 13)
    lab = smooth(np.where(ok, w_lab, 0.0), 13)
    sel = ok & (np.abs(lab) > 0.1)
    if sel.sum() * DT < MIN_TURN_S:
        return None
    gg, ll, gl = float(np.dot(g[sel], g[sel])), float(np.dot(lab[sel], lab[sel])), float(np.dot(g[sel], lab[sel]))
    if ll <= 0 or gg <= 0:
        return None
    return float(np.sign(gl) * math.sqrt(gg / ll)), gl / math.sqrt(gg * ll)


def stretch_scale(sig: Signals, seconds: float = 1.0) -> tuple[float | None, np.ndarray]:
    """Label distance / wheel distance over every 1 s stretch of valid labels in which the robot
    or the labels moved at least 0.1 m: the labels' forward displacement (each step in the previous label pose's
    frame, so a skid-steer's sideways slide in turns does not count) against the wheels' forward
    speed. (ratio of the sums, the per-stretch ratios)."""
    k = int(round(seconds / DT))
    ok_l, fwd_l, _ = label_rates(sig)
    v = 0.5 * (sig.v_l + sig.v_r)
    lab_d, wheel_d = [], []
    i = 1
    while i + k <= len(sig):
        if ok_l[i : i + k].all():
            dw, dl = float(v[i : i + k].sum() * DT), float(fwd_l[i : i + k].sum() * DT)
            if max(abs(dw), abs(dl)) > 0.1 and abs(dw) > 1e-3:  # either moved: wheels 3× slow still count
                lab_d.append(dl * np.sign(dw))
                wheel_d.append(abs(dw))
            i += k
        else:
            i += 1
    if len(lab_d) < MIN_STRETCHES:
        return None, np.array(lab_d) / np.maximum(np.array(wheel_d), 1e-9) if lab_d else np.zeros(0)
    lab_a, wheel_a = np.array(lab_d), np.array(wheel_d)
    return float(lab_a.sum() / wheel_a.sum()), lab_a / wheel_a


def _wheel_type(tm: TopicMap | None, ev: Evidence) -> str | None:
    if ev.wheel_type is not None:
        return ev.wheel_type
    if tm is None:
        return None
    return tm.wheels.type or ("joint_state" if tm.wheels.joints else "odometry")


def _speed_scale(acc: AccelScale | None, labels: tuple[float, float] | None) -> tuple[float | None, str]:
    """Wheel / true speed, and what says so: the accelerometer when determined, else metric-looking
    labels (their ratio near 1 is what metric labels give: it cannot be units)."""
    if acc is not None and acc.determined:
        return 1.0 / acc.k, f"the accelerometer puts true speed at {acc.text()}× the wheels'"
    if labels is not None:
        ratio, spread = labels
        if spread < SPREAD_MAX and ratio > 0:
            return 1.0 / ratio, f"the labels move {ratio:.3g}× the wheel distance"
    return None, ""


def check(a: Analysis, sig: Signals, robot: RobotDescription, tm: TopicMap | None, ev: Evidence, labels: bool) -> None:
    """Gyro unit, wheel geometry and label unit (each with the fix the data supports). sig: the IMU
    in base_link with its measured lag undone."""
    acc = accel_wheel_scale(sig)
    if acc is not None:
        a.estimates["accel_wheel_scale"] = acc.k
    scale, ratios = stretch_scale(sig) if labels else (None, np.zeros(0))
    lab = None
    if scale is not None:
        q1, q3 = np.percentile(ratios, [25, 75])
        med = float(np.median(ratios))
        lab = (scale, (q3 - q1) / abs(med) if med else math.inf)
    if not _check_rates(a, sig, robot, tm, ev, labels, acc, lab):
        return
    if labels:
        _check_label_scale(a, scale, ratios, acc, tm)


def _check_rates(
    a: Analysis,
    sig: Signals,
    robot: RobotDescription,
    tm: TopicMap | None,
    ev: Evidence,
    labels: bool,
    acc: AccelScale | None,
    lab: tuple[float, float] | None,
) -> bool:
    """Gyro unit and wheel geometry; False when the wheel speeds are refused (the label scale is
    then not checked against them)."""
    track, turning_s = estimate_track(sig)
    if track is None:
        a.add("info", "track", f"only {turning_s:.1f} s of turning: effective track and gyro scale not checked")
        return True
    a.estimates["track_eff"] = track
    if track <= 0:
        return False  # the yaw checks have refused
    rho = track / robot.track_eff  # the wheels' yaw rate / the gyro's
    # A GNSS track's heading is differentiated positions: its rate is no measure of the gyro's scale.
    gl = gyro_label_ratio(sig) if labels and ev.label_heading == "sensor" else None
    gyro_scale = tm.imu.gyro_scale if tm is not None else 1.0
    if gl is not None and abs(gl[1]) < GYRO_LABEL_MIN_R:
        a.add(
            "info",
            "imu.gyro_scale",
            f"imu: the labels' yaw rate does not follow the gyro's (r = {gl[1]:+.2f}): they cannot tell the "
            "gyro's scale, so it is checked against the wheels' only",
        )
        gl = None
    if gl is not None:
        a.estimates["gyro_label_ratio"] = gl[0]
        g, against = gl[0], f"the labels' (r = {gl[1]:+.2f})"
    else:
        acc0 = accel_wheel_scale(sig, pitch=False)  # no pitch term: the gyro is the suspect
        s_w = 1.0 / acc0.k if acc0 is not None and acc0.determined else 1.0
        g = s_w / rho
        against = f"the wheels' through the effective track ({track:.4f} m against {robot.track_eff:.4f} m" + (
            f"; the accelerometer puts true speed at {acc0.text()}× the wheels')" if acc0 and s_w != 1.0 else ")"
        )
    for target, unit, factor in ((DEG, "deg/s, not rad/s (REP-103)", 1 / DEG), (1 / DEG, "rad/s ÷ 57.3", DEG)):
        if near(g, target):
            a.add(
                "refuse",
                "imu.gyro_units",
                f"imu: the gyro's yaw rate is {g:.4g}× {against}: it reports {unit}",
                {"imu.gyro_scale": gyro_scale * factor},
            )
            return False
    if gl is not None and abs(math.log(max(g, 1e-9))) > math.log(GYRO_WARN):
        level = "refuse" if abs(math.log(max(g, 1e-9))) > math.log(GYRO_REFUSE) or g <= 0 else "warn"
        fix = {"imu.gyro_scale": gyro_scale / g}
        a.add(level, "imu.gyro_scale", f"imu: the gyro's yaw rate is {g:.3g}× {against}", fix)
        if level == "refuse":
            return False
    if not _check_urdf(a, robot, tm, ev):
        return False
    return _check_track(a, robot, tm, ev, track, turning_s, rho, acc, lab)


def _check_urdf(a: Analysis, robot: RobotDescription, tm: TopicMap | None, ev: Evidence) -> bool:
    """The wheel radius and track in use against the recording's URDF (the robot's own geometry);
    False when they are off by more than 2× (another robot's description)."""
    model = ev.robot_model
    if model is None or _wheel_type(tm, ev) != "joint_state":
        return True
    in_map = tm is not None and tm.wheels.radius is not None
    radius = (
        tm.wheels.radius if tm is not None and tm.wheels.radius else robot.wheel_radius * robot.wheel_radius_multiplier
    )
    fix: dict = {}
    off = []
    if model.wheel_radius and not near(model.wheel_radius, radius, 0.05):
        fix["wheels.radius" if in_map else "robot.wheel_radius"] = model.wheel_radius
        off.append(f"wheel radius {radius:.4g} m against its {model.wheel_radius:.4g} m")
    if model.track and not near(model.track, robot.track, 0.05):
        fix["robot.track"] = model.track
        off.append(f"track {robot.track:.4g} m against its {model.track:.4g} m")
    if not fix:
        a.add("info", "robot.urdf", f"the wheel radius and track agree with {model.source}")
        return True
    ratios = [
        radius / model.wheel_radius if model.wheel_radius else 1.0,
        robot.track / model.track if model.track else 1.0,
    ]
    gross = any(not near(r, 1.0, 1.0) for r in ratios)
    a.add(
        "refuse" if gross else "warn",
        "robot.urdf",
        f"robot: the robot description {robot.name} is not this robot's {model.source}: {', '.join(off)}",
        fix,
        "robot.* keys in the robot description: --robot-description FILE"
        if any(k.startswith("robot.") for k in fix)
        else "",
    )
    return not gross


def _check_track(
    a: Analysis,
    robot: RobotDescription,
    tm: TopicMap | None,
    ev: Evidence,
    track: float,
    turning_s: float,
    rho: float,
    acc: AccelScale | None,
    lab: tuple[float, float] | None,
) -> bool:
    text = (
        f"effective track {track:.3f} m (wheel yaw rate against the gyro over {turning_s:.0f} s of turning) against "
        f"{robot.track_eff:.3f} m in the robot description {robot.name} ({rho:.2f}×)"
    )
    if TRACK_OK[0] <= rho <= TRACK_OK[1]:
        a.add("info", "track", text)
        return True
    if TRACK_PLAUSIBLE[0] <= rho <= TRACK_PLAUSIBLE[1]:
        a.add("warn", "track", f"wheels: {text}: skid-steer slip the model can learn; odomlearn calibrate writes it")
        return True
    kind = _wheel_type(tm, ev)
    s_w, how = _speed_scale(acc, lab)
    model = ev.robot_model
    if s_w is not None and near(s_w, rho, 0.2):  # speed and yaw rate off alike: the wheel radius
        text = f"wheels: the wheels' speeds are {s_w:.3g}× true ({how}) and their yaw rate {rho:.3g}× the gyro's"
        if kind == "joint_state" and tm is not None:
            radius = tm.wheels.radius or robot.wheel_radius * robot.wheel_radius_multiplier
            new, src = radius / rho, ""
            if model is not None and model.wheel_radius and near(model.wheel_radius, new, 0.1):
                new, src = model.wheel_radius, f"the wheel radius of {model.source}"
            fix = {"wheels.radius": new}
            a.add("refuse", "wheels.radius", f"{text}: the wheel radius {radius:.4g} m is wrong", fix, src)
        else:
            a.add(
                "refuse",
                "wheels.radius",
                f"{text}: the odometry twist's publisher uses a wrong wheel radius (no topic-map key scales an "
                "odometry twist); fix: the wheel radius of its controller",
            )
        return False
    if s_w is not None and near(s_w, 1.0, 0.2):  # speeds right, yaw rate off: the track
        text = f"wheels: {text}, while the wheels' speeds are right ({how}): not this robot's track"
        if kind == "odometry" and tm is not None:
            t0 = tm.wheels.track or robot.track_eff
            a.add(
                "refuse",
                "track",
                f"{text} (the odometry twist's yaw rate is {rho:.3g}× the gyro's)",
                {"wheels.track": t0 / rho},
                "the effective track that turns its twist back into the wheel speeds",
            )
        else:
            fix = _track_fix(robot, track, model)
            a.add("refuse", "track", text, fix, "in the robot description: --robot-description FILE")
        return False
    or_radius = " or its wheel radius" if kind != "odometry" else ""
    a.add(
        "refuse",
        "track",
        f"wheels: {text}: not this robot's geometry: a wrong track{or_radius}; neither labels nor the accelerometer "
        f"({acc.text() if acc else 'too few accelerations'}) tell which; fix: --robot-description for this robot"
        + (f" (its URDF: {model.line()})" if model is not None else ""),
    )
    return False


def _track_fix(robot: RobotDescription, track: float, model) -> dict:
    """The robot-description keys that give the measured effective track: the URDF's track when it
    has one that is not the description's, else the multiplier (skid-steer) or the track itself."""
    if model is not None and model.track and not near(model.track, robot.track, 0.02):
        rho = track / (model.track * robot.wheel_separation_multiplier)
        if TRACK_PLAUSIBLE[0] <= rho <= TRACK_PLAUSIBLE[1]:
            return {"robot.track": model.track}
    if robot.wheelbase is not None:  # skid-steer: the effective track is the multiplier's business
        return {"robot.wheel_separation_multiplier": track / robot.track}
    return {"robot.track": track / robot.wheel_separation_multiplier}


def _unit(ls: float) -> tuple[str, float] | None:
    """The length unit whose ratio to metres the label scale is (labels in mm: 1000), within 5 %."""
    for name, f in UNITS.items():
        if near(ls, f, 0.05):
            return name, f
    return None


def _check_label_scale(
    a: Analysis, scale: float | None, ratios: np.ndarray, acc: AccelScale | None, tm: TopicMap | None
) -> None:
    if scale is None:
        a.add("info", "scale", f"only {len(ratios)} 1 s stretches of moving with labels: scale not checked")
        return
    a.estimates["label_wheel_ratio"] = scale
    q1, q3 = np.percentile(ratios, [25, 75])
    med = float(np.median(ratios))
    consistent = med > 0 and (q3 - q1) / med < SPREAD_MAX
    current = tm.labels.scale if tm is not None and tm.labels is not None else 1.0
    text = f"labels move {scale:.3f}× the wheel distance over 1 s stretches (n = {len(ratios)}, IQR {q1:.2f}–{q3:.2f})"
    a.estimates["label_scale"], a.estimates["wheel_scale"] = 1.0, scale
    if not SCALE_PLAUSIBLE[0] <= scale <= SCALE_PLAUSIBLE[1]:
        if consistent and acc is not None and acc.determined and near(acc.k, scale, 0.2):
            a.add(
                "refuse",
                "wheels.scale",
                f"labels: {text}, and the accelerometer puts true speed at {acc.text()}× the wheels': the labels are "
                "metric and the wheel speeds wrong, though their yaw rate agrees with the gyro's (a wrong wheel radius "
                "and track alike: another robot's description?); fix: --robot-description for this robot",
            )
        elif consistent:
            ls = scale / acc.k if acc is not None and acc.determined else scale
            unit = _unit(ls)
            name = f"units? {unit[0]} instead of metres" if unit else "units? not metres"
            ls = unit[1] if unit else ls
            a.estimates["label_scale"], a.estimates["wheel_scale"] = ls, scale / ls
            a.add(
                "refuse",
                "labels.units",
                f"labels: {text}: one consistent scale, not a physical scale error ({name})",
                {"labels.scale": current * ls},
            )
        else:
            a.add(
                "refuse",
                "labels.motion",
                f"labels: {text}: the labels do not move with the wheels (no consistent scale, so not a unit): "
                "not this robot's labels, or a label frame turned against base_link; fix: check labels.topic, "
                "labels.extrinsic and labels.rotation",
            )
        return
    # The accelerometer tells which is off only when its interval admits one explanation and not the
    # other: wheels right (true/wheel speed 1) with labels off by the ratio, or labels metric (true/wheel
    # speed = the ratio). Metric labels with right wheels ask no question (ratio ≈ 1): nothing proposed.
    if acc is None or not acc.bounded:
        why = f"{acc.text()}, outside {ACC_BOUNDS[0]}–{ACC_BOUNDS[1]}" if acc is not None else "too few accelerations"
        who = f"the accelerometer cannot tell whether the labels or the wheels are off ({why}): labels taken as metric"
    elif abs(scale - 1) <= SCALE_OK[1] - 1 or acc.admits(1.0) == acc.admits(scale):
        if abs(scale - 1) <= SCALE_OK[1] - 1:
            who = f"the labels are metric (the accelerometer puts true speed at {acc.text()}× the wheels')"
        else:
            who = (
                f"the accelerometer ({acc.text()}× the wheels') cannot tell whether the labels or the wheels are off: "
                "labels taken as metric"
            )
    elif acc.admits(1.0):
        ls = scale / acc.k
        a.estimates["label_scale"], a.estimates["wheel_scale"] = ls, acc.k
        a.add(
            "warn",
            "labels.scale",
            f"labels: {text}: the accelerometer puts true speed at {acc.text()}× the wheels', so the wheels are "
            f"right and the labels {ls:.3f}× (95 % {scale / acc.hi:.2f}–{scale / acc.lo:.2f}) true distance",
            {"labels.scale": current * ls},
        )
        return
    else:
        who = f"the labels are metric (the accelerometer puts true speed at {acc.text()}× the wheels')"
    level = "info" if SCALE_OK[0] <= scale <= SCALE_OK[1] else "warn"
    prefix = "" if level == "info" else "labels: "
    a.add(level, "scale", f"{prefix}{text}: {who}: a wheel scale of {scale:.3f}")

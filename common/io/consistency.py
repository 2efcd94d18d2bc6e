"""Physical consistency of a fused stream: what the sensors say about each other, and about the robot.

Three sensors see the same motion: the wheels (speeds and, through the track, yaw rate), the IMU
(specific force with gravity, angular rate) and the labels (poses). On any real drive they must
agree in ways no calibration can change: the gyro's yaw rate has the sign and the size of the
wheels' and the labels'; gravity reads +9.81 m/s² on base_link z at rest (REP-103/145); the labels
move along the robot's forward axis, about as far as the wheels do. `analyze()` measures all of it
on the 25 Hz fused stream (so it runs the same on a bag, a fused MCAP file and a live ROS 2
source), with what a bag says beyond it when there is one (common/io/evidence.py: the JointState's
other field, the label sensor's 3D motion, the URDF), and estimates what `odomlearn calibrate`
writes: the IMU mount correction, the accelerometer's sign convention, the gyro's unit, the
effective track, the wheel-speed and label scales, the label frame, and the time offsets.

Each result is a Finding: ``refuse`` when it cannot be physical (an inverted yaw axis, swapped
wheels, gravity upside down or in the wrong unit, a gyro in deg/s, a JointState velocity that is
not the rate of its positions, a label frame that is not the robot's, labels in mm): the data would
train garbage, so import and the bridge stop with that one line and its fix; ``warn`` when it is
large but plausible (a scale or track the model can learn, a tilt, a time offset): reported loudly
with the estimate; ``info`` otherwise, and whenever a check cannot decide (too little motion, an
accelerometer too noisy to tell a label scale from a wheel scale): it says so and refuses nothing.
Every fix is printed as topic-map or robot-description keys (common/io/fixes.py) that, applied,
make the same checks pass (tests/test_diagnoses.py applies each one and imports again).

The order matters, because one wrong number spoils several comparisons: the JointState field
first (wrong wheel speeds spoil everything wheel-based), then the label frame (a rotated frame
spoils every label-based check, which then leave the labels out), the yaw vote, the IMU mount,
the time offsets, then the scales (common/io/scales.py: gyro unit before wheel geometry before
label unit).

Yaw sense is decided by a vote: the pairwise correlations of the gyro's, the wheels' and the labels'
yaw rates say which one of the three is inverted (with two sources, gravity breaks the tie as far as
it can). The wheels' yaw rate uses the robot description's effective track; its scale does not
matter for the correlations.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from odomlearn.common.io import label_frame, scales, signals
from odomlearn.common.io.evidence import Evidence
from odomlearn.common.io.signals import (  # noqa: F401 (the names checks and callers use from here)
    MIN_MOVE_S,
    MIN_TURN_S,
    R_CLEAR,
    Analysis,
    Finding,
    G,
    Signals,
    corr,
    label_rates,
    lag,
    lag_spread,
    rest,
    rpy_deg,
    smooth,
    unit,
)
from odomlearn.common.io.wheel_fields import AGREE
from odomlearn.common.odometry.kinematics import wheel_twist
from odomlearn.common.odometry.robot import RobotDescription
from odomlearn.common.wire.channels import DT

if TYPE_CHECKING:
    from odomlearn.common.io.topic_map import TopicMap

log = logging.getLogger(__name__)

# Thresholds (dimensionless ratios, correlations, degrees, seconds).
TILT_WARN, TILT_REFUSE = 5.0, 25.0  # gravity off base_link z [deg]
YAW_WARN, YAW_REFUSE = 5.0, 30.0  # IMU forward axis off base_link x [deg]
OFFSET_WARN = 0.02  # s
TWIST_LAG_WARN = 0.05  # s: an odometry twist this far behind its own pose is filtered (a rolling window) …
TWIST_LAG_REFUSE = 0.15  # s: … and this far, a network window (10 samples) sees the wheels 4+ samples late


class ConsistencyError(Exception):
    """Physically impossible data: one line naming what is wrong and how to fix it."""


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


def estimate_mount(sig: Signals, robot: RobotDescription, use_labels: bool = True) -> MountEstimate | None:
    """The IMU's true axes in the current base frame: up from gravity (signed by the gyro's rotation
    sense against the wheels, or the labels when the wheels are the inverted ones), forward from the
    horizontal acceleration that follows the wheels' acceleration. None without enough motion.
    use_labels False: the labels are not the robot's (a rotated label frame) and have no vote."""
    if len(sig) < 50:
        return None
    v, w_wheel = wheel_twist(sig.v_l, sig.v_r, robot.track_eff)
    at_rest = rest(sig)
    bias = np.median(sig.gyro[at_rest], axis=0) if at_rest.sum() >= 25 else np.zeros(3)
    gyro = sig.gyro - bias
    ok_l, _, w_label = label_rates(sig)
    reference, w_ref, sel = "wheels", w_wheel, np.abs(w_wheel) > 0.05
    r_gw = corr(gyro[:, 2], w_wheel)
    with_labels = use_labels and ok_l.sum() > 100
    r_gl = corr(gyro[ok_l, 2], w_label[ok_l]) if with_labels else None
    r_wl = corr(w_wheel[ok_l], w_label[ok_l]) if with_labels else None
    if yaw_vote(r_gw, r_gl, r_wl) == "wheels":
        reference, w_ref, sel = "labels", w_label, ok_l & (np.abs(w_label) > 0.05)
    if sel.sum() * DT < MIN_TURN_S:
        return None
    z_gyro = unit((gyro[sel] * w_ref[sel, None]).sum(axis=0))
    g_samples = sig.acc[at_rest] if at_rest.sum() >= 25 else sig.acc
    g_vec = g_samples.mean(axis=0)
    g_dir = unit(g_vec)
    cos = float(np.dot(g_dir, z_gyro))
    accel_sign = 1.0 if cos >= 0 else -1.0
    # Up: gravity's direction (precise) when it agrees with the gyro's axis, else the gyro's.
    up = accel_sign * g_dir if abs(cos) > math.cos(math.radians(30)) else z_gyro
    acc = accel_sign * sig.acc
    P = np.eye(3) - np.outer(up, up)
    a_h = smooth(acc @ P.T)
    # Horizontal specific force = forward · (dv/dt) + left · (v·ω): both regressors at once, so
    # centripetal acceleration in turns does not leak into the forward axis.
    a_fwd = smooth(np.gradient(smooth(v), DT))
    a_lat = smooth(v * (gyro @ up))
    moving = (np.abs(a_fwd) > 0.05) | (np.abs(a_lat) > 0.05)
    x_dir = None
    if moving.sum() > 25:
        X = np.stack([a_fwd[moving], a_lat[moving]], axis=1)
        coef, *_ = np.linalg.lstsq(X, a_h[moving], rcond=None)
        w_f, w_l = float(np.dot(X[:, 0], X[:, 0])), float(np.dot(X[:, 1], X[:, 1]))
        x_dir = unit(P @ (w_f * coef[0] + w_l * np.cross(coef[1], up)))
    if x_dir is None or np.linalg.norm(x_dir) < 0.5:
        # No acceleration to tell forward by: keep the current forward axis, levelled.
        x_dir = unit(P @ np.array([1.0, 0.0, 0.0]))
    C = np.stack([x_dir, np.cross(up, x_dir), up])
    r_yaw = corr((gyro[sel] @ up), w_ref[sel])
    r_fwd = corr(a_h[moving] @ x_dir, a_fwd[moving]) if moving.sum() > 25 else 0.0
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
    return sig.with_imu((mount.accel_sign * sig.acc) @ C.T, sig.gyro @ C.T)


# ----------------------------------------------------------------------------------------------
# The analysis and its findings
# ----------------------------------------------------------------------------------------------


def analyze(
    seq,
    u,
    label,
    valid,
    robot: RobotDescription,
    rotation: np.ndarray | None = None,
    has_labels: bool = True,
    tm: TopicMap | None = None,
    evidence: Evidence | None = None,
) -> Analysis:
    """Every check and estimate on a fused stream. rotation: the IMU rotation that made it (the
    topic map's), so that a fix can be given as the full rotation to write; None for a stream whose
    mount is unknown (a fused file), then fixes are given relative to its base frame. tm: the topic
    map that made it (fixes are the values to write into it); evidence: what the recording says
    beyond the fused stream (None: nothing, a fused file or a live stream)."""
    sig = Signals.from_fused(seq, u, label, valid)
    a = Analysis(n=len(sig))
    if len(sig) < 50:
        a.add("info", "data", f"only {len(sig)} samples: too short to check consistency")
        return a
    ev = evidence or Evidence()
    if not _check_wheel_field(a, ev):
        a.add("info", "data", "the other checks need the wheel speeds: not run until wheels.field is fixed")
        return a
    labels = bool(has_labels and sig.valid.any())
    mount = estimate_mount(sig, robot, use_labels=False)
    # An IMU lag (150 ms on one real robot) blurs every IMU-against-wheels estimate: it is measured
    # first and undone for them (the offset finding still reports it as measured).
    sig_m = sig
    imu_lag = _imu_lag(corrected(sig, mount), robot)
    if imu_lag is not None and abs(imu_lag) > OFFSET_WARN:
        sig_m = sig.with_imu(signals.shifted(sig.acc, imu_lag), signals.shifted(sig.gyro, imu_lag))
        mount = estimate_mount(sig_m, robot, use_labels=False)
    r_gw = _yaw_correlations(sig_m, robot, False)[0]
    # The label frame is measured against the robot's yaw rate: only when the gyro and the wheels
    # agree on it (else the yaw vote below, with the labels as they are, says which one is inverted).
    if labels and (r_gw is None or r_gw > -R_CLEAR):
        labels = label_frame.check(a, corrected(sig_m, mount), _yaw_rate(sig_m, mount, robot), ev, tm)
    if labels:
        mount = estimate_mount(sig_m, robot)
    _check_yaw(a, sig_m, robot, labels, tm, ev.label_heading)
    a.mount = mount
    _check_mount(a, mount, rotation, tm)
    use = mount if mount is not None and not a.refusals else None
    offsets = _measure_offsets(a, corrected(sig, use), robot, labels)
    scales.check(a, corrected(sig_m, use), robot, tm, ev, labels)
    for role, lag_s, se in offsets:
        twist = a.estimates.get("twist_lag_s")
        if twist is not None and abs(lag_s + twist) <= max(3 * se, TWIST_LAG_WARN):
            # The wheels are late, not the IMU early: the twist's own lag (its fix is wheels.field).
            a.add(
                "info",
                f"{role}.time_offset",
                f"the {'IMU' if role == 'imu' else 'label'} stamps lead the wheels by {-lag_s * 1e3:.0f} ms: the "
                "odometry twist's lag behind its pose, not a clock offset",
            )
            continue
        _offset_finding(a, role, lag_s, se, tm)
    return a


def _imu_lag(sig: Signals, robot: RobotDescription) -> float | None:
    _, w_wheel = wheel_twist(sig.v_l, sig.v_r, robot.track_eff)
    if (np.abs(w_wheel) > 0.1).sum() * DT < MIN_TURN_S:
        return None
    lag_s, r = lag(sig.gyro[:, 2], w_wheel)
    return lag_s if r > R_CLEAR else None


def _yaw_rate(sig: Signals, mount: MountEstimate | None, robot: RobotDescription) -> np.ndarray:
    """The robot's yaw rate to compare the labels with: the gyro about its measured up axis (it has
    the wheels' sense), else the wheels'."""
    if mount is None:
        return wheel_twist(sig.v_l, sig.v_r, robot.track_eff)[1]
    w = sig.gyro @ mount.correction[2]
    at_rest = rest(sig)
    return w - (float(np.median(w[at_rest])) if at_rest.sum() >= 25 else 0.0)


def _check_wheel_field(a: Analysis, ev: Evidence) -> bool:
    """The wheel message's rate field against its positions (JointState velocity against position,
    odometry twist against pose); False when the wheel speeds are from a rate field that is not the
    positions' rate (every wheel-based check would be wrong)."""
    c = ev.fields
    if ev.wheel_field is None or c is None:
        return True
    a.estimates["velocity_position_ratio"] = c.ratio
    odom = ev.wheel_type == "odometry"
    rate, pos = ("twist", "pose") if odom else ("velocity", "position")
    kind = "odometry" if odom else "JointState"
    if ev.wheel_field == "position":
        a.add("info", "wheels.field", f"wheels: speeds from the {kind} {pos}; its {rate} reads {c.line()}")
        return True
    text = f"wheels: the {kind} {rate} reads {c.line()}"
    w = ev.twist_world
    if odom and c.other_unit and w is not None and w.same_signal:
        why = (
            f"its twist is in the odometry's parent frame ({w.line()}), not in the child frame (base_link) as "
            "REP-105 has it"
        )
    elif odom:
        why = "the twist is not its pose's rate (smoothed, delayed, or in another frame)"
    else:
        why = "the velocity is not the joints' rate in rad/s (the positions are the encoder counts)"
    if c.other_unit:
        a.add(
            "refuse",
            "wheels.field",
            f"{text}: {why}",
            {"wheels.field": "position"},
            f"the speeds are then the {pos}s differentiated on the message stamps",
        )
        return False
    if abs(c.ratio - 1) > AGREE:
        a.add("warn", "wheels.field", f"{text}: the {rate} is filtered or scaled", {"wheels.field": "position"})
    elif odom and ev.twist_lag is not None and ev.twist_lag[0] > TWIST_LAG_WARN:
        lag_s, r = ev.twist_lag
        a.estimates["twist_lag_s"] = lag_s
        level = "refuse" if lag_s > TWIST_LAG_REFUSE else "warn"
        a.add(
            level,
            "wheels.field",
            f"wheels: the odometry twist lags its own pose by {lag_s * 1e3:.0f} ms (yaw rates, r = {r:+.2f}): "
            "a controller's rolling-window average",
            {"wheels.field": "position"},
            "the speeds are then the poses differentiated on the message stamps, on time",
        )
        return level != "refuse"
    else:
        a.add("info", "wheels.field", f"wheels: speeds from the {kind} {rate} ({c.line()})")
    return True


def _yaw_correlations(sig: Signals, robot: RobotDescription, has_labels: bool):
    _, w_wheel = wheel_twist(sig.v_l, sig.v_r, robot.track_eff)
    ok_l, fwd_l, w_label = label_rates(sig)
    turning = np.abs(w_wheel) > 0.1
    r_gw = corr(sig.gyro[:, 2], w_wheel) if turning.sum() * DT >= MIN_TURN_S else None
    r_gl = r_wl = r_v = None
    if has_labels and ok_l.sum() * DT >= MIN_MOVE_S:
        r_gl = corr(sig.gyro[ok_l, 2], w_label[ok_l])
        r_wl = corr(w_wheel[ok_l], w_label[ok_l])
        v = 0.5 * (sig.v_l + sig.v_r)
        r_v = corr(smooth(v)[ok_l], smooth(fwd_l)[ok_l])
    return r_gw, r_gl, r_wl, r_v


def _joints(tm: TopicMap | None, flip: str) -> dict | None:
    """wheels.joints with the sides swapped (flip 'side') or the signs flipped ('sign')."""
    if tm is None or not tm.wheels.joints:
        return None
    if flip == "side":
        js = [dict(name=j.name, side="right" if j.side == "left" else "left", sign=j.sign) for j in tm.wheels.joints]
    else:
        js = [dict(name=j.name, side=j.side, sign=-j.sign) for j in tm.wheels.joints]
    return {"wheels.joints": js}


def _odometry_mirror(tm: TopicMap | None) -> dict | None:
    """wheel odometry: wheels.mirror flipped (y, yaw and ω negated: the fix of its inverted yaw rate)."""
    if tm is None or tm.wheels.joints or tm.wheels.type == "joint_state":
        return None
    return {"wheels.mirror": not tm.wheels.mirror}


def _check_yaw(
    a: Analysis, sig: Signals, robot: RobotDescription, has_labels: bool, tm: TopicMap | None, heading: str = "sensor"
) -> None:
    r_gw, r_gl, r_wl, r_v = _yaw_correlations(sig, robot, has_labels)
    for k, r in (("r_gyro_wheels", r_gw), ("r_gyro_labels", r_gl), ("r_wheels_labels", r_wl), ("r_speed", r_v)):
        if r is not None:
            a.estimates[k] = r
    if r_gw is None:
        a.add("info", "yaw", "not enough turning to check the yaw axes (need 3 s above 0.1 rad/s)")
        return
    odd = yaw_vote(r_gw, r_gl, r_wl)
    pairs = f"gyro–wheels r = {r_gw:+.2f}" + (
        f", gyro–labels r = {r_gl:+.2f}, wheels–labels r = {r_wl:+.2f}" if r_gl is not None else ""
    )
    if odd == "gyro":
        a.add("refuse", "imu.yaw_axis", f"imu: the gyro's yaw axis is inverted ({pairs})")
    elif odd == "wheels":
        joints, mirror = _joints(tm, "side"), _odometry_mirror(tm)
        cause = "left and right are swapped"
        if mirror:
            cause = "the wheel odometry's yaw is inverted (a mirrored, left-handed odometry frame)"
        elif not joints:
            cause += "; fix: swap side left/right of every joint in wheels.joints (wheel odometry: wheels.mirror)"
        a.add(
            "refuse",
            "wheels.sides",
            f"wheels: the wheels turn against the gyro and the labels ({pairs}): {cause}",
            joints or mirror,
        )
    elif odd == "labels":
        a.add(
            "refuse",
            "labels.yaw",
            f"labels: the label yaw turns against the gyro and the wheels ({pairs}): the label frame is mirrored "
            "(z down, NED?)",
            {"labels.rotation": {"rpy_deg": [180.0, 0.0, 0.0]}},
            "the labels are then its 3D motion turned into base_link",
        )
    elif odd == "gyro|wheels":
        a.add(
            "refuse",
            "imu.yaw_axis",
            f"imu/wheels: the gyro's yaw rate runs against the wheels' ({pairs}) and there are no labels to tell "
            "which is wrong",
        )
    elif heading == "track" and r_gw >= R_CLEAR:
        a.add(
            "info",
            "yaw",
            f"yaw rates: {pairs}; the labels' heading is a GNSS track's (differentiated positions): "
            "it follows the gyro loosely, and is not used for the gyro's scale",
        )
    elif r_gw >= R_CLEAR and r_gl is not None and r_wl is not None and max(r_gl, r_wl) < R_CLEAR:
        # The gyro and the wheels agree: the labels' yaw is the weak one, not the mount or the joints.
        a.add(
            "warn",
            "yaw",
            f"labels: their yaw rate follows neither the gyro nor the wheels ({pairs}), which agree: noisy label "
            "headings (a GNSS track's, a jittery VIO) or a rotated label frame (labels.rotation)",
        )
    elif r_gw < R_CLEAR or (r_gl is not None and r_gl < R_CLEAR):
        a.add("warn", "yaw", f"yaw rates agree only weakly ({pairs}): check the IMU mount and wheel joints")
    if r_v is not None and r_v < -R_CLEAR and odd is None:
        fix = _joints(tm, "sign")
        a.add(
            "refuse",
            "wheels.signs",
            f"wheels: the wheels say backwards when the labels move forwards (speed r = {r_v:+.2f})"
            + ("" if fix else "; fix: flip the sign of every joint in wheels.joints"),
            fix,
            "or the label extrinsic yaw is 180° off" if fix else "",
        )


def _mount_fix(mount: MountEstimate, rotation: np.ndarray | None, tm: TopicMap | None) -> tuple[dict, str]:
    """The imu keys that give the measured mount, and the note that goes with them."""
    R = mount.correction @ (rotation if rotation is not None else np.eye(3))
    fix: dict = {"imu.rotation": {"rpy_deg": rpy_deg(R)}}
    notes = []
    if mount.accel_sign < 0:
        fix["imu.accel_scale"] = -(tm.imu.accel_scale if tm is not None else 1.0)
        notes.append("the accelerometer reports acceleration, not specific force, or its frame is left-handed")
    if rotation is None:
        notes.append("relative to this stream's base frame")
    return fix, "; ".join(notes)


def _check_mount(a: Analysis, mount: MountEstimate | None, rotation: np.ndarray | None, tm: TopicMap | None) -> None:
    yaw_axis = [f for f in a.findings if f.what == "imu.yaw_axis"]
    if mount is None:
        a.add("info", "imu.mount", "not enough motion to check the IMU mount")
        for f in yaw_axis:
            text = f.message + "; fix: check imu.rotation and imu.accel_scale"
            a.findings[a.findings.index(f)] = Finding(f.level, f.what, text)
        return
    a.estimates.update(
        gravity=mount.gravity, tilt_deg=mount.tilt_deg, imu_yaw_deg=mount.yaw_deg, accel_sign=mount.accel_sign
    )
    fix, note = _mount_fix(mount, rotation, tm)
    for f in yaw_axis:
        both = "imu/wheels" in f.message
        alt = "or, if it is the wheels that are swapped, swap side left/right in wheels.joints" if both else ""
        if not both and mount.accel_sign < 0:
            # The IMU a mirror image of the wheels and the labels: the data cannot tell which side is.
            alt = (
                "or, if it is the wheels and the labels that are mirrored (left-handed frames), wheels.mirror: true "
                "(a JointState: its sides swapped) and labels.mirror: true instead"
            )
        a.findings[a.findings.index(f)] = signals.finding(
            f.level, f.what, f.message, fix, "; ".join(x for x in (note, alt) if x)
        )
    if a.refusals:
        return
    g = mount.gravity
    if not 8.0 < g < 11.5:
        if 0.8 < g < 1.2:
            a.add(
                "refuse",
                "imu.gravity",
                f"imu: the specific force at rest is {g:.2f} m/s², not 9.81: the accelerometer reports g",
                {"imu.accel_scale": (tm.imu.accel_scale if tm is not None else 1.0) * G},
            )
        else:
            a.add(
                "refuse",
                "imu.gravity",
                f"imu: the specific force at rest is {g:.2f} m/s², not 9.81: check the IMU's units "
                "(imu.accel_scale multiplies its linear_acceleration)",
            )
        return
    if mount.accel_sign < 0:
        a.add(
            "refuse",
            "imu.gravity",
            f"imu: gravity reads −{g:.2f} m/s² on the gyro's up axis: the accelerometer reports acceleration, not "
            "specific force (REP-145), or the IMU frame is left-handed",
            fix,
            note,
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
            a.add("refuse", what, f"imu: {text}: the mount in the topic map is wrong", fix, note)
        elif value > warn:
            a.add("warn", what, f"imu: {text} (a tilted or turned mount)", fix, note)


def _measure_offsets(
    a: Analysis, sig: Signals, robot: RobotDescription, has_labels: bool
) -> list[tuple[str, float, float]]:
    """(role, lag [s], its standard error [s]) of the IMU and the labels behind the wheels
    (cross-correlation of yaw-rate changes), where the correlation is clear."""
    _, w_wheel = wheel_twist(sig.v_l, sig.v_r, robot.track_eff)
    out: list[tuple[str, float, float]] = []
    if (np.abs(w_wheel) > 0.1).sum() * DT < MIN_TURN_S:
        return out
    lag_s, r = lag(sig.gyro[:, 2], w_wheel)
    if r > R_CLEAR:
        a.estimates["imu_lag_s"] = lag_s
        out.append(("imu", lag_s, lag_spread(sig.gyro[:, 2], w_wheel)))
    if has_labels:
        ok_l, _, w_label = label_rates(sig)
        if ok_l.mean() > 0.8:
            # Held over dropouts (no edges of its own) and masked there: only measured changes count.
            held = w_label[np.maximum.accumulate(np.where(ok_l, np.arange(len(ok_l)), 0))]
            x, y = smooth(held, 3), smooth(w_wheel, 3)
            lag_l, r_l = lag(x, y, mask=ok_l)
            if r_l > R_CLEAR:
                a.estimates["label_lag_s"] = lag_l
                out.append(("labels", lag_l, lag_spread(x, y, ok_l)))
    return out


def _offset_finding(a: Analysis, role: str, lag_s: float, se: float, tm: TopicMap | None) -> None:
    """An offset over 20 ms is reported with the value to write, when it is measured to better than
    half its size; one the drive cannot pin down (a few turns, a noisy VIO) is said to be so."""
    who = "the IMU's stamps" if role == "imu" else "the label stamps"
    text = (
        f"{who} {'lag' if lag_s > 0 else 'lead'} the wheels by {abs(lag_s) * 1e3:.0f} ms "
        f"(± {se * 1e3:.0f} ms, cross-correlation of yaw rates)"
    )
    current = 0.0
    if tm is not None:
        current = tm.imu.time_offset_s if role == "imu" else (tm.labels.time_offset_s if tm.labels else 0.0)
    a.estimates[f"{'imu' if role == 'imu' else 'label'}_lag_se_s"] = se
    if abs(lag_s) > OFFSET_WARN and abs(lag_s) > 2 * se:
        a.add("warn", f"{role}.time_offset", f"{role}: {text}", {f"{role}.time_offset_s": round(current - lag_s, 3)})
    elif abs(lag_s) > OFFSET_WARN:
        a.add("info", f"{role}.time_offset", f"{text}: not measured well enough on this drive to correct")
    else:
        a.add("info", f"{role}.time_offset", text)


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

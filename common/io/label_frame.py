"""Is the label frame the robot's? The rotation of the label sensor's frame, from how it moves.

Whatever convention a label sensor uses, in its own frame its velocity points along the robot's
forward axis when the robot drives, and its angular velocity along the robot's up axis when it
turns. So the sensor-frame velocity against the wheels' forward speed gives the forward axis (the
yaw rate as a second regressor takes the lever arm of a sensor ahead of base_link out), the
sensor-frame angular velocity against the gyro's yaw rate gives the up axis, and together the
orientation of the label sensor in base_link (R_BC, v_base = R_BC · v_sensor): a camera optical
frame (z forward, x right, y down) comes out as rpy (−90°, 0, −90°), a y-up mocap body as (90°, 0,
0), a label sensor turned on the robot as a yaw.

The planar import (no labels.rotation) also needs the label world frame to be gravity-aligned (its
x–y plane the floor): the world z axis must be the sensor's up axis. When either fails, the labels'
planar motion is not the robot's, every label-based check is meaningless, and the fix is the
measured rotation in the topic map (labels.rotation, or labels.extrinsic for a pure yaw).

Without the 3D poses (a fused file, a live stream) only the planar labels are there: their motion
must be along their own heading (the robot drives forward, not sideways), coherently.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from odomlearn.common.io.evidence import Evidence, LabelMotion
from odomlearn.common.io.signals import (
    MIN_MOVE_S,
    MIN_TURN_S,
    Analysis,
    Signals,
    angle_deg,
    axis_aligned,
    corr,
    label_steps,
    rest,
    rpy_deg,
    unit,
)
from odomlearn.common.odometry.rotations import rpy_matrix
from odomlearn.common.wire.channels import DT

if TYPE_CHECKING:
    from odomlearn.common.io.topic_map import TopicMap

FRAME_OK, FRAME_REFUSE = 10.0, 30.0  # deg between the measured and the mapped label frame
SNAP_DEG = 10.0  # a measured rotation this close to an axis-aligned one is taken as that one
PURE_YAW_DEG = 3.0  # roll and pitch below this: the rotation is a yaw (labels.extrinsic)
COHERENCE_MIN = 0.7  # planar labels: |mean step direction| / mean |step| while moving
OPTICAL = rpy_matrix(-math.pi / 2, 0.0, -math.pi / 2)


def estimate(sig: Signals, lm: LabelMotion, yaw_rate: np.ndarray) -> tuple[np.ndarray, float, float, float] | None:
    """(R_BC, r of the up axis with the yaw rate, r of the forward axis with the wheel speed, angle
    [deg] between the label world's z and the sensor's up axis), or None without enough motion."""
    v = 0.5 * (sig.v_l + sig.v_r)
    w_abs, v_abs = np.linalg.norm(lm.w, axis=1), np.linalg.norm(lm.v, axis=1)
    # A VIO glitch (a relocalisation, a jump) is one huge step: no sensor on the robot turns much
    # faster than the robot does, or moves much faster than its wheels (in the labels' own unit).
    ok = lm.ok & (w_abs < 2 * np.abs(yaw_rate) + 1.0)
    moving0 = ok & (np.abs(v) > 0.05)
    if moving0.sum() > 10:
        unit_ratio = float(np.median(v_abs[moving0]) / np.median(np.abs(v[moving0])))
        ok &= v_abs < unit_ratio * (2 * np.abs(v) + 0.2)
    turning = ok & (np.abs(yaw_rate) > 0.1)
    moving = ok & (np.abs(v) > 0.05)
    if turning.sum() * DT < MIN_TURN_S or moving.sum() * DT < MIN_MOVE_S:
        return None
    z = unit((lm.w[turning] * yaw_rate[turning, None]).sum(axis=0))
    # The sensor's velocity = forward speed · x + yaw rate · (z × lever arm): both regressors at once,
    # so that a camera ahead of base_link (and a skid-steer's sideways slip in turns, also ∝ the yaw
    # rate) does not turn the forward axis toward the side the robot mostly turned to.
    sel = moving | turning
    coef, *_ = np.linalg.lstsq(np.stack([v[sel], yaw_rate[sel]], axis=1), lm.v[sel], rcond=None)
    x = unit(coef[0] - np.dot(coef[0], z) * z)
    R_cb = np.stack([x, np.cross(z, x), z], axis=1)  # columns: base_link's axes in sensor coordinates
    r_up = corr(lm.w[turning] @ z, yaw_rate[turning])
    r_fwd = corr(lm.v[moving] @ x, v[moving])
    cos = np.clip(lm.world_z[ok] @ z, -1.0, 1.0)
    tilt = float(np.degrees(np.arccos(np.median(cos))))
    return R_cb.T, r_up, r_fwd, tilt


def check(a: Analysis, sig: Signals, yaw_rate: np.ndarray, ev: Evidence, tm: TopicMap | None) -> bool:
    """The label frame's finding; False when the labels' planar motion is not the robot's (the
    checks that use labels must then leave them out)."""
    if ev.label_motion is not None:
        return _check_3d(a, sig, ev.label_motion, yaw_rate, tm)
    return _check_planar(a, sig, tm)


def _mapped(tm: TopicMap | None) -> tuple[np.ndarray, bool]:
    """The label frame the map gives (R_BC) and whether the import is planar (no labels.rotation)."""
    if tm is None or tm.labels is None:
        return np.eye(3), True
    if tm.labels.rotation is not None:
        return tm.labels.rotation.matrix(), False
    return rpy_matrix(0.0, 0.0, math.radians(tm.labels.extrinsic[2])), True


def _check_3d(a: Analysis, sig: Signals, lm: LabelMotion, yaw_rate: np.ndarray, tm: TopicMap | None) -> bool:
    est = estimate(sig, lm, yaw_rate)
    if est is None:
        a.add("info", "labels.frame", "not enough driving and turning with labels to check the label frame")
        return True
    R, r_up, r_fwd, tilt = est
    R_map, planar = _mapped(tm)
    delta = angle_deg(R, R_map)
    a.estimates.update(label_frame_deg=delta, label_world_tilt_deg=tilt)
    world_ok = tilt < FRAME_OK
    measured = (
        f"its motion puts it at rpy {_fmt(rpy_deg(R))} deg in base_link (forward r = {r_fwd:+.2f}, up r = {r_up:+.2f})"
    )
    if delta < FRAME_OK and (world_ok or not planar):
        a.add("info", "labels.frame", f"label frame: {measured}, {delta:.1f}° from the topic map's")
        return True
    A, snap = axis_aligned(R)
    R_fix = A if snap <= SNAP_DEG else R
    roll, pitch, yaw = rpy_deg(R_fix, 0 if snap <= SNAP_DEG else 1)
    x, y = (tm.labels.extrinsic[0], tm.labels.extrinsic[1]) if tm is not None and tm.labels is not None else (0.0, 0.0)
    pure_yaw = abs(roll) < PURE_YAW_DEG and abs(pitch) < PURE_YAW_DEG
    if planar and world_ok and pure_yaw:
        fix: dict = {"labels.extrinsic": [x, y, yaw]}
    else:
        fix = {"labels.rotation": {"rpy_deg": [roll, pitch, yaw]}}
        if tm is not None and tm.labels is not None and tm.labels.extrinsic[2] != 0:
            fix["labels.extrinsic"] = [x, y, 0.0]
    what = []
    if angle_deg(R_fix, OPTICAL) < SNAP_DEG:
        what.append("a camera optical frame (z forward, x right, y down)")
    elif abs(abs(roll) - 180) < SNAP_DEG and abs(pitch) < SNAP_DEG:
        what.append("mirrored: z down (NED?)")
    if planar and not world_ok:
        what.append(f"and its world frame's z is {tilt:.0f}° off up, so its planar poses are not the floor's")
    why = f" ({', '.join(what)})" if what else ""
    level = "refuse" if delta > FRAME_REFUSE or (planar and tilt > FRAME_REFUSE) else "warn"
    a.add(
        level,
        "labels.frame",
        f"labels: the label sensor's frame is not the topic map's: {measured}, {delta:.0f}° off{why}",
        fix,
        "the labels are then its 3D motion turned into base_link" if "labels.rotation" in fix else "",
    )
    return level != "refuse"


def _check_planar(a: Analysis, sig: Signals, tm: TopicMap | None) -> bool:
    """Without 3D poses: the planar label steps must run along the label heading while driving."""
    ok, d = label_steps(sig)
    v = 0.5 * (sig.v_l + sig.v_r)
    moving = ok & (np.abs(v) > 0.05) & ~rest(sig)
    if moving.sum() * DT < MIN_MOVE_S:
        return True
    s = np.sign(v[moving])[:, None] * d[moving, :2]
    total = float(np.linalg.norm(s, axis=1).sum())
    if total < 0.5:  # labels that barely move while the wheels drive: the scale check says so
        return True
    mean = s.sum(axis=0)
    coherence = float(np.linalg.norm(mean)) / total
    psi = math.degrees(math.atan2(mean[1], mean[0]))
    a.estimates.update(label_coherence=coherence, label_heading_deg=psi)
    text = (
        f"the labels' steps run {psi:+.0f}° off their own heading while the wheels drive "
        f"(direction coherence {coherence:.2f})"
    )
    if coherence < COHERENCE_MIN:
        a.add(
            "refuse",
            "labels.frame",
            f"labels: their planar motion is not along the wheels': {text}: the label frame is rotated out of the "
            "floor's plane (a camera optical frame? a y-up mocap?); fix: labels.rotation, the label sensor frame "
            "in base_link (optical: {rpy_deg: [-90, 0, -90]}), measured from a bag's 3D poses by odomlearn import",
        )
        return False
    if abs(psi) > FRAME_OK:
        fix = None
        if tm is not None and tm.labels is not None and tm.labels.rotation is None:
            ex = tm.labels.extrinsic
            fix = {"labels.extrinsic": [ex[0], ex[1], round(ex[2] - psi, 1)]}
        a.add(
            "refuse" if abs(psi) > FRAME_REFUSE else "warn",
            "labels.frame",
            f"labels: {text}: the label sensor is turned against base_link",
            fix,
        )
        return abs(psi) <= FRAME_REFUSE
    return True


def _fmt(v: list[float]) -> str:
    return "(" + ", ".join(f"{x:g}" for x in v) + ")"

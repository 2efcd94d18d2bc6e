"""`odomlearn calibrate`: a robot description and a topic map estimated from the robot's own data.

The estimates are the consistency analysis's (common/io/consistency.py) on the fused stream:

- IMU mount: up from gravity, signed by the gyro's rotation sense against the wheels (so an
  accelerometer that reports acceleration instead of specific force, or a left-handed IMU frame,
  is found and written as ``accel_scale: -1``), forward from the acceleration against the wheels';
- effective track: (v_r − v_l) against the gyro's yaw rate;
- wheel-speed scale: label distance against wheel distance over 1 s stretches, when the
  accelerometer (integrated over 0.5 s, metric by construction) says the labels are metric;
  otherwise the label's own scale (labels.scale) against the accelerometer's;
- time offsets of the IMU and the labels against the wheels: cross-correlation of yaw rates.

The robot description gets the wheel scale (wheel_radius_multiplier), the effective track
(wheel_separation_multiplier = track_eff / track) and the mount (imu_mount); the topic map gets the
mount, accel_scale, the time offsets and the label scale, without ``wheels.radius`` so that the
description's calibrated radius applies. The data is re-fused with both and checked again: what
remains is reported (``after``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from odomlearn.common.io import consistency, fixes
from odomlearn.common.io.fused import FusedArrays
from odomlearn.common.io.fusion import Fused
from odomlearn.common.io.topic_map import ExtractStats, TopicMap, evidence, parse_topic_map
from odomlearn.common.io.urdf import RobotModel
from odomlearn.common.odometry.robot import RobotDescription
from odomlearn.common.odometry.rotations import matrix_rpy

log = logging.getLogger(__name__)


@dataclass
class Calibration:
    robot: RobotDescription
    topic_map: TopicMap | None
    before: consistency.Analysis
    after: consistency.Analysis | None = None
    source: str = ""
    rows: list[tuple[str, str, str]] = field(default_factory=list)  # quantity, before, estimate
    notes: list[str] = field(default_factory=list)  # the robot geometry taken from the recording's URDF

    def table(self) -> str:
        w = max(len(r[0]) for r in self.rows) if self.rows else 10
        out = [f"{'quantity':<{w}}  {'before':>18}  {'estimated':>18}"]
        out += [f"{q:<{w}}  {b:>18}  {e:>18}" for q, b, e in self.rows]
        return "\n".join(out)


def _rpy(R: np.ndarray) -> list[float]:
    return [_deg(a, 2) for a in matrix_rpy(R)]


def _angle_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1) / 2))))


def _deg(a: float, digits: int) -> float:
    """Degrees, rounded, with −180 written as 180 (and −0 as 0)."""
    d = round(math.degrees(a), digits) + 0.0
    return 180.0 if d == -180.0 else d


def analyze_fused(
    fused: Fused | FusedArrays, robot: RobotDescription, tm: TopicMap | None, stats: ExtractStats | None = None
) -> consistency.Analysis:
    """The consistency analysis of a fused stream made with topic map tm (None: a fused file whose
    IMU rotation is unknown; fixes are then relative to its base frame), with what the recording
    says beyond it when its extraction counts (stats) are given."""
    rotation = None
    if tm is not None:
        rotation = (tm.imu.rotation if tm.imu.rotation is not None else robot.imu_mount).matrix()
    has_labels = tm.labels is not None if tm is not None else bool(np.any(fused.valid))
    ev = None
    if stats is not None and tm is not None and hasattr(fused, "stamp_ns"):
        ev = evidence(stats, fused.stamp_ns, tm)
    return consistency.analyze(fused.seq, fused.u, fused.label, fused.valid, robot, rotation, has_labels, tm, ev)


def corrected_map(tm: TopicMap, robot: RobotDescription, a: consistency.Analysis) -> TopicMap:
    """The topic map with the measured mount, accelerometer sign, time offsets and label scale."""
    data = tm.dump()
    e = a.estimates
    imu = dict(data["imu"])
    if a.mount is not None:
        R0 = (tm.imu.rotation if tm.imu.rotation is not None else robot.imu_mount).matrix()
        imu["rotation"] = {"rpy_deg": _rpy(a.mount.correction @ R0)}
        if a.mount.accel_sign < 0:
            imu["accel_scale"] = -tm.imu.accel_scale
    if "imu_lag_s" in e:
        imu["time_offset_s"] = round(tm.imu.time_offset_s - e["imu_lag_s"], 4)
    data["imu"] = imu
    if tm.labels is not None:
        labels = dict(data["labels"])
        if "label_lag_s" in e and tm.labels is not None:
            labels["time_offset_s"] = round(tm.labels.time_offset_s - e["label_lag_s"], 4)
        if abs(e.get("label_scale", 1.0) - 1.0) > 1e-9:
            labels["scale"] = round(tm.labels.scale * e["label_scale"], 4)
        data["labels"] = labels
    wheels = dict(data["wheels"])
    wheels.pop("radius", None)  # the calibrated robot description's radius applies
    data["wheels"] = wheels
    if a.mount is not None and 0.8 < a.mount.gravity < 1.2:  # an IMU that reports g
        imu["accel_scale"] = imu.get("accel_scale", 1.0) * consistency.G
    for f in a.refusals:  # the categorical fixes: a unit, a field, a frame, the joints
        if f.what in MAP_FIXES and f.fix:
            data, _ = fixes.apply(data, None, f.fix)
    return parse_topic_map(data, "calibrated topic map")


# Refusals whose printed fix calibrate writes into the map as it is; the mount, the accelerometer's
# sign and unit, the time offsets and the label scale come from the estimates instead.
MAP_FIXES = (
    "imu.gyro_units",
    "imu.gyro_scale",
    "labels.frame",
    "labels.yaw",
    "wheels.field",
    "wheels.sides",
    "wheels.signs",
)


def fixable(f: consistency.Finding) -> bool:
    """Refusals that a calibrated topic map corrects (the others need a fix at the source or another
    robot description)."""
    return f.what in ("imu.yaw_axis", "imu.gravity", "imu.tilt", "imu.yaw", "labels.units", *MAP_FIXES)


def corrected_robot(
    robot: RobotDescription, a: consistency.Analysis, name: str | None, tm: TopicMap | None
) -> RobotDescription:
    """The description with the measured wheel scale, effective track and IMU mount."""
    e = a.estimates
    update: dict = {"name": name or f"{robot.name}_calibrated", "path": None}
    k = e.get("wheel_scale")
    odometry_wheels = tm is not None and (tm.wheels.type == "odometry" or not tm.wheels.joints)
    mult = robot.wheel_radius_multiplier * (k if (k is not None and not odometry_wheels) else 1.0)
    update["wheel_radius_multiplier"] = round(mult, 5)
    if "track_eff" in e:
        # The track was measured with the old radius: in the new wheel speeds it is k× larger.
        scale_k = k if (k is not None and not odometry_wheels) else 1.0
        update["wheel_separation_multiplier"] = round(e["track_eff"] * scale_k / robot.track, 5)
    # A fused file's IMU is already in some base frame (its topic map's, unknown here): only a clear
    # correction (over 2°) is folded into the description's mount; a bag's measured mount always is.
    if a.mount is not None and (tm is not None or _angle_deg(a.mount.correction) > 2.0):
        R0 = robot.imu_mount.matrix()
        if tm is not None and tm.imu.rotation is not None:
            R0 = tm.imu.rotation.matrix()
        update["imu_mount"] = {"rpy_deg": _rpy(a.mount.correction @ R0)}
    data = {**robot.model_dump(mode="json", exclude_none=True), **update}
    data = {k_: v for k_, v in data.items() if v is not None}
    return RobotDescription.model_validate(data)


def with_urdf_geometry(robot: RobotDescription, model: RobotModel | None) -> tuple[RobotDescription, list[str]]:
    """The description with the wheel radius and track of the recording's URDF where they differ from
    its own by more than 5 % (the robot's own geometry; the multipliers are then measured against
    it), and a line for each change."""
    if model is None:
        return robot, []
    update: dict = {}
    lines = []
    for key, urdf, mine in (
        ("wheel_radius", model.wheel_radius, robot.wheel_radius),
        ("track", model.track, robot.track),
    ):
        if urdf and abs(urdf / mine - 1) > 0.05:
            update[key] = round(urdf, 6)
            lines.append(
                f"{key} {urdf:.4g} m from {model.source} (the robot description {robot.name} says {mine:.4g} m)"
            )
    if not update:
        return robot, []
    return robot.model_copy(update=update), lines


# What calibrate writes, and what would be implausible to write: (key, warn outside, refuse outside, reason).
DIFF_DRIVE_SEP = ((0.9, 1.15), (0.75, 1.5))
SKID_STEER_SEP = ((1.0, 2.5), (0.8, 4.0))
RADIUS_MULT = ((0.9, 1.1), (0.7, 1.4))
MAX_OFFSET_WARN_S = 0.3


def implausible(robot: RobotDescription, tm: TopicMap | None) -> list[tuple[str, str]]:
    """(warn | refuse, one line with the reason) for each value calibrate would write that no robot
    in working order has."""
    out: list[tuple[str, str]] = []

    def check(value: float, bounds, what: str, why: str) -> None:
        (w0, w1), (r0, r1) = bounds
        if not r0 <= value <= r1:
            out.append(("refuse", f"{what} {value:.3g}: {why}"))
        elif not w0 <= value <= w1:
            out.append(("warn", f"{what} {value:.3g} is unusual: {why}"))

    skid = robot.wheelbase is not None
    check(
        robot.wheel_separation_multiplier,
        SKID_STEER_SEP if skid else DIFF_DRIVE_SEP,
        "wheel_separation_multiplier",
        f"an effective track {robot.track_eff:.3f} m for wheels {robot.track:.3f} m apart "
        + (
            "(skid-steer floors give 1–2.5×; more is another robot's track, or a gyro in the wrong unit)"
            if skid
            else "(a differential drive turns on its wheel distance; another robot's track, or a gyro's unit?)"
        ),
    )
    check(
        robot.wheel_radius_multiplier,
        RADIUS_MULT,
        "wheel_radius_multiplier",
        f"a rolling radius {robot.wheel_radius * robot.wheel_radius_multiplier:.4f} m for a {robot.wheel_radius:.4f} m "
        "wheel (tyres are within ±10 %; more is another robot's wheel radius, or labels not in metres)",
    )
    if tm is not None:
        for role, off in (("imu", tm.imu.time_offset_s), ("labels", tm.labels.time_offset_s if tm.labels else 0.0)):
            if abs(off) > MAX_OFFSET_WARN_S:
                out.append(
                    (
                        "warn",
                        f"{role}.time_offset_s {off:+.3f} is unusual: beyond a sensor's latency (unsynced clocks?)",
                    )
                )
        if tm.labels is not None and not 0.9 <= tm.labels.scale <= 1.11:
            out.append(
                (
                    "warn",
                    f"labels.scale {tm.labels.scale:.4g} is unusual: a VIO map this far off scale (check the labels)",
                )
            )
    return out


def ekf_reference(robot: RobotDescription, output: str | None) -> tuple[str | None, Path | None]:
    """The ekf entry the calibrated description gets, and the file to copy there: the source
    description's EKF noise file resolved from where that description lives (its path is relative
    to it), copied beside the new file (robot.yaml → robot.ekf.json) so the pair moves together, or
    its absolute path when the description is printed. (None, None) without an existing file."""
    src = robot.ekf_path()
    if src is None or not Path(src).is_file():
        return None, None
    if output is None:
        return str(Path(src).resolve()), None
    dest = Path(output).with_suffix(".ekf.json")
    return dest.name, dest


def rows(
    robot: RobotDescription, new: RobotDescription, tm: TopicMap | None, new_tm: TopicMap | None, a
) -> list[tuple[str, str, str]]:
    e = a.estimates
    out = [
        ("effective track [m]", f"{robot.track_eff:.4f}", f"{new.track_eff:.4f}"),
        ("wheel_radius_multiplier", f"{robot.wheel_radius_multiplier:.4f}", f"{new.wheel_radius_multiplier:.4f}"),
    ]
    if "label_wheel_ratio" in e:
        out.append(("label/wheel distance", "", f"{e['label_wheel_ratio']:.4f}"))
    if "accel_wheel_scale" in e:
        out.append(("true/wheel speed (accel)", "", f"{e['accel_wheel_scale']:.4f}"))
    if tm is not None and new_tm is not None:
        R0 = tm.imu.rotation.matrix() if tm.imu.rotation is not None else robot.imu_mount.matrix()
        R1 = new_tm.imu.rotation.matrix() if new_tm.imu.rotation is not None else R0
        out.append(("imu.rotation rpy [deg]", _fmt3(_rpy(R0)), _fmt3(_rpy(R1))))
        out.append(("imu.accel_scale", f"{tm.imu.accel_scale:g}", f"{new_tm.imu.accel_scale:g}"))
        out.append(("imu.time_offset_s", f"{tm.imu.time_offset_s:+.4f}", f"{new_tm.imu.time_offset_s:+.4f}"))
        if tm.labels is not None and new_tm.labels is not None:
            out.append(
                ("labels.time_offset_s", f"{tm.labels.time_offset_s:+.4f}", f"{new_tm.labels.time_offset_s:+.4f}")
            )
            out.append(("labels.scale", f"{tm.labels.scale:.4f}", f"{new_tm.labels.scale:.4f}"))
    elif a.mount is not None:
        out.append(("imu correction rpy [deg]", "", _fmt3(_rpy(a.mount.correction))))
    if a.mount is not None:
        out.append(("gravity [m/s²]", "", f"{a.mount.gravity:.3f}"))
    return out


def _fmt3(v: list[float]) -> str:
    return "(" + ", ".join(f"{x:.1f}" for x in v) + ")"


def robot_yaml(robot: RobotDescription, source: str, ekf: str | None = None) -> str:
    data = robot.model_dump(mode="json", exclude_none=True)
    data.pop("path", None)
    data.pop("ekf", None)
    if ekf is not None:
        data["ekf"] = ekf
    head = (
        f"# Robot description calibrated by `odomlearn calibrate` from {source}\n"
        "# (common/odometry/robot.py). wheel_radius_multiplier: the measured wheel-speed scale;\n"
        "# wheel_separation_multiplier × track: the measured effective track; imu_mount: the measured mount.\n"
    )
    return head + yaml.safe_dump(data, sort_keys=False, default_flow_style=None)


def topic_map_yaml(tm: TopicMap, source: str) -> str:
    head = (
        f"# Topic map calibrated by `odomlearn calibrate` from {source} (docs/bags.md).\n"
        "# wheels.radius is left out: the calibrated robot description's radius applies.\n"
    )
    return head + yaml.safe_dump(tm.dump(), sort_keys=False, default_flow_style=None)

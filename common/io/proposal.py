"""A proposed topic map, from the message types and the first minute of data.

Works on anything with `topics` ({name: TopicInfo(msgtype, count)}), `messages(topics)` and
`describe()`: a bag (common/io/bags.py) or a capture of live ROS 2 topics found in the ROS graph
(common/ros2/source.py). Topic names and types pick the candidates; the data decides the rest:
which JointState field carries the wheel speeds (the velocity, unless it is not the rate of the
positions: common/io/wheel_fields.py), the wheel joints' signs from the label's forward speed (when the
labels move along their own heading; else the URDF's joint axes, else mostly-forward driving), the
wheel radius and IMU mount from the recording's URDF (/robot_description, /tf_static) when it has
one, the IMU mount from the same estimate `odomlearn calibrate` uses (common/io/consistency.py: up
from gravity signed by the gyro's rotation sense against the wheels, forward from the
acceleration), snapped to the nearest axis-aligned mount when it is within 10° of one. Last, the
consistency checks run on the window with the proposed map, and the fixes of what they refuse
(a gyro in deg/s, a rotated label frame, labels in mm, inverted joints) are written into it, each
with a note that says so.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
import yaml

from odomlearn.common.io import consistency, fixes
from odomlearn.common.io.fusion import FusionError, Streams, fuse
from odomlearn.common.io.gnss import NAVSATFIX_TYPE
from odomlearn.common.io.signals import axis_aligned, corr, unit
from odomlearn.common.io.topic_map import (
    IMU_TYPE,
    JOINT_STATE_TYPE,
    ODOMETRY_TYPE,
    POSE_TYPES,
    BagError,
    ExtractStats,
    MessageDecoder,
    TopicMap,
    evidence,
    header_stamp,
    parse_topic_map,
    planar_pose,
    streams_from_rows,
)
from odomlearn.common.io.urdf import RobotModel, read_robot_model
from odomlearn.common.io.wheel_fields import AGREE, FieldComparison, JointDerivative
from odomlearn.common.odometry.robot import RobotDescription
from odomlearn.common.odometry.rotations import matrix_rpy

log = logging.getLogger(__name__)

_LABEL_WORDS = (
    "vio",
    "visual",
    "vision",
    "camera",
    "t265",
    "tracking",
    "mocap",
    "vrpn",
    "vicon",
    "optitrack",
    "qualisys",
    "slam",
    "ground_truth",
    "groundtruth",
    "gt",
    "zed",
    "realsense",
    "orb",
    "okvis",
    "rovio",
    "svo",
    "mavros",
)
_FUSED_WORDS = ("filtered", "ekf", "ukf", "combined", "fused")  # a filter's output, not the wheels'
_NOT_LABEL_WORDS = (
    "filtered",
    "ekf",
    "ukf",
    "combined",
    "fused",
    "wheel",
    "velocity_controller",
    "diff_drive",
    "cmd",
    "odomlearn",
)
_WHEEL_WORDS = ("wheel", "velocity_controller", "diff_drive", "drive", "base", "encoder", "odom")
SNAP_DEG = 10.0  # a mount estimate this close to an axis-aligned one is taken as that one


def _words(topic: str) -> set[str]:
    return set(re.split(r"[/_\-.]+", topic.lower())) | {topic.lower()}


def _has(topic: str, words) -> bool:
    low = topic.lower()
    return any(w in _words(topic) or (len(w) > 3 and w in low) for w in words)


@dataclass
class Proposal:
    source: str
    found: list[str]
    data: dict  # the proposed topic map as plain data (possibly incomplete)
    notes: dict[str, list[str]]  # section → comment lines
    missing: list[str]

    @property
    def complete(self) -> bool:
        return "imu" in self.data and "wheels" in self.data

    @property
    def blocking(self) -> list[str]:
        """Missing items without which nothing can be fused (labels are optional)."""
        return [m for m in self.missing if not m.startswith("labels")]

    def topic_map(self) -> TopicMap:
        return parse_topic_map(self.data, "proposed topic map")

    def yaml(self) -> str:
        out = [f"# odomlearn topic map proposed for {self.source}", "# Topics found:"]
        out += [f"#   {line}" for line in self.found]
        for m in self.missing:
            out.append(f"# MISSING: {m}")
        out.append("# Check every value marked 'check', save this file and pass it with --topic-map.")
        for note in self.notes.get("robot", []):
            out.append(f"# {note}")
        for section in ("imu", "wheels", "labels", "fusion", "stamps"):
            for note in self.notes.get(section, []):
                out.append(f"# {note}")
            if section not in self.data:
                if section == "labels":
                    out.append("# labels:  (none found: inference runs, but training and metrics need labels)")
                continue
            value = self.data[section]
            if isinstance(value, dict):
                out.append(f"{section}:")
                for k, v in value.items():
                    if k == "joints":
                        out.append("  joints:")
                        out += [f"    - {_flow(j)}" for j in v]
                    else:
                        out.append(f"  {k}: {_flow(v)}")
            else:
                out.append(f"{section}: {_flow(value)}")
        return "\n".join(out) + "\n"


def _flow(v: Any) -> str:
    return yaml.safe_dump(v, default_flow_style=True, sort_keys=False, width=1000).strip().removesuffix("...").strip()


def _read_window(bag, topics: list[str], seconds: float) -> dict[str, list[tuple[int, int, Any]]]:
    """(header stamp, receive time, message) per topic over the first `seconds` of the recording."""
    out: dict[str, list[tuple[int, int, Any]]] = {t: [] for t in topics}
    t0 = None
    for topic, recv, msg in bag.messages(topics):
        t0 = recv if t0 is None else t0
        if recv - t0 > seconds * 1e9:
            break
        stamp, _ = header_stamp(msg, recv, True)
        out[topic].append((stamp, recv, msg))
    return out


def _rate(stamps: list[int]) -> float | None:
    if len(stamps) < 3:
        return None
    d = np.diff(np.sort(np.array(stamps, dtype=np.int64))) * 1e-9
    d = d[d > 0]
    return 1.0 / float(np.median(d)) if len(d) else None


def _side(name: str) -> str | None:
    low = name.lower()
    if "left" in low or re.search(r"(^|_)l(_|$)", low):
        return "left"
    if "right" in low or re.search(r"(^|_)r(_|$)", low):
        return "right"
    return None


def _wheel_order(t: str) -> tuple:
    """A controller's wheel odometry, then a bare .../odom (REP-105 wheel odometry), then the rest."""
    return (not _has(t, ("wheel", "velocity_controller")), not t.rstrip("/").endswith("/odom"), t)


@dataclass
class _Candidates:
    imus: list[str]
    wheel_topic: str | None
    wheel_kind: str | None  # joint_state | odometry
    label_topic: str | None
    label_cands: list[str]


def _candidates(topics: dict) -> _Candidates:
    """Which topic is which role, from message types and names alone."""
    by_type: dict[str, list[str]] = {}
    for t, i in topics.items():
        if i.count > 0:
            by_type.setdefault(i.msgtype, []).append(t)
    imus = sorted(by_type.get(IMU_TYPE, []), key=lambda t: (-topics[t].count, "raw" in t, len(t), t))
    joint_topics = sorted(
        by_type.get(JOINT_STATE_TYPE, []), key=lambda t: ("joint_states" not in t, -topics[t].count, t)
    )
    odoms = by_type.get(ODOMETRY_TYPE, [])
    poses = [t for typ in POSE_TYPES for t in by_type.get(typ, [])]
    wheel_topic, wheel_kind = None, None
    if joint_topics:
        wheel_topic, wheel_kind = joint_topics[0], "joint_state"
    else:
        cands = [t for t in odoms if _has(t, _WHEEL_WORDS) and not _has(t, _LABEL_WORDS) and not _has(t, _FUSED_WORDS)]
        if cands:
            # A controller's or a bare .../odom (REP-105 wheel odometry) before other names.
            wheel_topic = sorted(cands, key=_wheel_order)[0]
            wheel_kind = "odometry"
    # A bare .../odom without a VIO/mocap word is, by REP-105 convention, wheel odometry.
    label_cands = [
        t
        for t in odoms + poses
        if t != wheel_topic
        and not _has(t, _NOT_LABEL_WORDS)
        and not (t.rstrip("/").endswith("/odom") and not _has(t, _LABEL_WORDS))
    ]
    label_cands.sort(key=lambda t: (not _has(t, _LABEL_WORDS), topics[t].msgtype != ODOMETRY_TYPE, t))
    # A GNSS receiver labels a recording when nothing better does (its heading is the track's).
    label_cands += sorted(by_type.get(NAVSATFIX_TYPE, []), key=lambda t: (-topics[t].count, t))
    return _Candidates(imus, wheel_topic, wheel_kind, label_cands[0] if label_cands else None, label_cands)


def propose(bag, robot: RobotDescription, window_s: float = 60.0) -> Proposal:
    """A topic map from the message types (and the first minute of data for signs and the mount)."""
    topics = bag.topics
    c = _candidates(topics)
    prop = Proposal(
        source=bag.describe(),
        found=[f"{t}  {i.msgtype}  ({i.count} messages)" for t, i in sorted(topics.items())],
        data={},
        notes={},
        missing=[],
    )
    model = read_robot_model(bag) if hasattr(bag, "path") else None
    if model is not None:
        prop.notes["robot"] = _robot_notes(model, robot)
    win = _read_window(bag, [t for t in (c.imus[:1] + [c.wheel_topic, c.label_topic]) if t], window_s)
    label_fwd = _propose_labels(prop, c, win, topics)
    _propose_wheels(prop, c, win, robot, label_fwd, window_s, model)
    _propose_imu(prop, c, win, robot, topics, model)
    _propose_fusion(prop, c, win)
    prop.data["stamps"] = "header"
    prop.notes["stamps"] = [
        "stamps: header (sensor time) or receive (bag time, when drivers leave header stamps empty)"
    ]
    if prop.complete and not prop.blocking:
        _diagnose(prop, win, robot, topics, model, window_s, lambda: _propose_imu(prop, c, win, robot, topics, model))
    return prop


def _robot_notes(model: RobotModel, robot: RobotDescription) -> list[str]:
    notes = [f"robot: {model.line()}"]
    for what, urdf, desc in (
        ("wheel radius", model.wheel_radius, robot.wheel_radius * robot.wheel_radius_multiplier),
        ("track", model.track, robot.track),
    ):
        if urdf and abs(urdf / desc - 1) > 0.05:
            notes.append(
                f"check: its {what} {urdf:.4g} m is not the robot description {robot.name}'s {desc:.4g} m: "
                "is --robot-description this robot's? (odomlearn calibrate takes the URDF's)"
            )
    return notes


# Refusals whose fix the proposal writes into the map (the rest need a person or the robot description).
PROPOSAL_FIXES = (
    "imu.gyro_units",
    "imu.gyro_scale",
    "imu.gravity",
    "labels.frame",
    "labels.yaw",
    "labels.units",
    "wheels.field",
    "wheels.sides",
    "wheels.signs",
)


def _diagnose(
    prop: Proposal, win: dict, robot: RobotDescription, topics: dict, model, window_s: float, remount
) -> None:
    """The import's consistency checks on the window with the proposed map; the fixes of what they
    refuse are applied (up to three rounds: a label frame fixed first can then vouch for the joint
    signs; wheel speeds fixed make the IMU mount, estimated against them, worth estimating again)."""
    for _ in range(3):
        try:
            tm = prop.topic_map()
            streams, stats = _window_streams(tm, robot, win, topics)
            stats.robot_model = model
            fused = fuse(streams, tm.fusion_config())
        except (BagError, FusionError, KeyError, ValueError):
            return
        if len(fused) < 250:
            return
        rotation = (tm.imu.rotation if tm.imu.rotation is not None else robot.imu_mount).matrix()
        a = consistency.analyze(
            fused.seq,
            fused.u,
            fused.label,
            fused.valid,
            robot,
            rotation,
            tm.labels is not None,
            tm,
            evidence(stats, fused.stamp_ns, tm),
        )
        todo = [f for f in a.refusals if f.what in PROPOSAL_FIXES and f.fix]
        todo = [f for f in todo if all(k.split(".")[0] in fixes.MAP_SECTIONS for k in f.fix)]
        if not todo:
            return
        for f in todo:
            prop.data, _ = fixes.apply(prop.data, None, f.fix)
            section = next(iter(f.fix)).split(".")[0]
            prop.notes.setdefault(section, []).append(
                f"fixed by the consistency checks on the first {window_s:.0f} s: {f.message}"
            )
        if any(k.startswith("wheels.") for f in todo for k in f.fix):
            kept = {k: v for k, v in prop.data["imu"].items() if k in ("gyro_scale",)}
            remount()  # the mount was estimated against the wheel speeds just fixed
            prop.data["imu"].update(kept)


def _propose_labels(prop: Proposal, c: _Candidates, win: dict, topics: dict):
    """The label topic; returns (stamps, forward speed) of the label motion, for the wheel signs."""
    if not c.label_topic:
        prop.missing.append(
            "labels: no nav_msgs/Odometry, PoseStamped/PoseWithCovarianceStamped topic that looks like VIO, "
            "a tracking camera or mocap, and no NavSatFix (inference works without; training and metrics need labels)"
        )
        return None
    lt = c.label_topic
    prop.data["labels"] = {"topic": lt, "extrinsic": [0.0, 0.0, 0.0]}
    n = [f"labels: {lt} ({topics[lt].msgtype})"]
    if not _has(lt, _LABEL_WORDS):
        n.append(f"check: {lt} was guessed as the label source (its name does not say VIO/mocap)")
    if len(c.label_cands) > 1:
        n.append("other candidates: " + ", ".join(c.label_cands[1:]))
    if topics[lt].msgtype == NAVSATFIX_TYPE:
        n.append(
            "a GNSS receiver: labels are east-north metres, their heading the track's chord over ±1 s "
            "(labels.gnss; none at a standstill); extrinsic: the antenna's x [m], y [m] in base_link, yaw 0 (check)"
        )
        prop.notes["labels"] = n
        return None
    n.append("extrinsic: pose of the label sensor in base_link, x [m], y [m], yaw [deg] (check)")
    prop.notes["labels"] = n
    msgs = win.get(lt, [])
    if len(msgs) <= 3:
        return None
    st = np.array([s for s, _, _ in msgs], dtype=np.int64)
    order = np.argsort(st, kind="stable")
    P = np.array([planar_pose(msgs[i][2], topics[lt].msgtype) for i in order])
    st = st[order]
    dt = np.diff(st) * 1e-9
    ok = dt > 1e-4
    dx, dy = np.diff(P[:, 0]), np.diff(P[:, 1])
    fwd = dx * np.cos(P[:-1, 2]) + dy * np.sin(P[:-1, 2])
    lat = -dx * np.sin(P[:-1, 2]) + dy * np.cos(P[:-1, 2])
    mid = (st[:-1] + st[1:])[ok] // 2
    # Planar labels of a REP-103 frame step along their own heading and turn with the gyro (about
    # gravity, whatever the mount); a rotated label frame does neither: its forward speed is no sign.
    along = float(np.abs(fwd[ok]).sum() / max(np.hypot(fwd[ok], lat[ok]).sum(), 1e-9))
    turn = abs(_yaw_corr(win.get(c.imus[0], []) if c.imus else [], mid, np.diff(np.unwrap(P[:, 2]))[ok] / dt[ok]))
    if along < 0.8 or turn < 0.5:
        n.append(
            f"check: the labels' planar motion is not the robot's (steps {along:.2f} along their heading, yaw rate "
            f"r = {turn:.2f} with the gyro's): not used for the joint signs (a rotated label frame?)"
        )
        return None
    return mid, fwd[ok] / dt[ok]


def _yaw_corr(imu_msgs: list, t: np.ndarray, yaw_rate: np.ndarray) -> float:
    """Correlation of a yaw rate with the gyro's rate about gravity (the mount is not known yet)."""
    if len(imu_msgs) < 20 or len(t) < 20:
        return 0.0
    st = np.array([s for s, _, _ in imu_msgs], dtype=np.int64)
    acc = np.array(
        [(m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z) for _, _, m in imu_msgs]
    )
    gyro = np.array([(m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z) for _, _, m in imu_msgs])
    order = np.argsort(st, kind="stable")
    w = gyro[order] @ unit(acc.mean(axis=0))
    return corr(np.interp(t, st[order], w), yaw_rate)


def _propose_wheels(
    prop: Proposal, c: _Candidates, win: dict, robot: RobotDescription, label_fwd, window_s: float, model
):
    if c.wheel_topic is None:
        prop.missing.append(
            "wheels: no sensor_msgs/JointState, and no nav_msgs/Odometry whose name says wheel odometry"
        )
    elif c.wheel_kind == "joint_state":
        _propose_joints(prop, c.wheel_topic, win.get(c.wheel_topic, []), robot, label_fwd, window_s, model)
    else:
        notes = [
            f"wheels: {c.wheel_topic} (wheel odometry twist; v_l,r = v ∓ ω·track/2)",
            "track: the effective track of the controller that published it "
            f"(robot description {robot.name}: {robot.track_eff:g} m): check",
        ]
        if model is not None and model.track:
            notes.append(f"(the URDF's geometric track is {model.track:.4g} m; a skid-steer controller multiplies it)")
        prop.notes["wheels"] = notes
        prop.data["wheels"] = {"topic": c.wheel_topic, "type": "odometry", "track": round(robot.track_eff, 6)}


def _joint_sign(arr: np.ndarray, label_fwd, urdf_sign: int) -> tuple[int, str]:
    if label_fwd is not None and len(arr) > 10:
        r = corr(np.interp(label_fwd[0], arr[:, 0], arr[:, 1]), label_fwd[1])
        if abs(r) > 0.3:
            return (1 if r > 0 else -1), f"from the label forward speed, r={r:+.2f}"
    if urdf_sign:
        return urdf_sign, "from the URDF joint axis"
    if len(arr) > 10 and abs(arr[:, 1].sum()) > 0:
        return (1 if arr[:, 1].sum() > 0 else -1), "assuming mostly forward driving (check)"
    return 1, "assumed"


def _joint_rates(msgs: list, names: list[str]) -> tuple[dict, dict, FieldComparison | None]:
    """Per joint, (stamp, rate) from the velocity field and from the differentiated positions, and
    the comparison of the two (common/io/wheel_fields.py)."""
    deriv = JointDerivative(len(names), 0.5)
    vel: dict[str, list] = {n: [] for n in names}
    pos: dict[str, list] = {n: [] for n in names}
    for stamp, _, m in sorted(msgs, key=lambda r: r[0]):
        where = {name: i for i, name in enumerate(m.name)}
        idx = [where.get(n, -1) for n in names]
        have_v, have_p = len(m.velocity) == len(m.name) > 0, len(m.position) == len(m.name) > 0
        v = [float(m.velocity[i]) if i >= 0 else math.nan for i in idx] if have_v else None
        for n, x in zip(names, v or []):
            if math.isfinite(x):
                vel[n].append((stamp, x))
        if have_p:
            d = deriv.add(stamp, [float(m.position[i]) if i >= 0 else math.nan for i in idx], v)
            if d is not None:
                for n, x in zip(names, d[1]):
                    if math.isfinite(x):
                        pos[n].append((d[0], x))
    return vel, pos, deriv.comparison()


def _propose_joints(prop: Proposal, topic: str, msgs: list, robot: RobotDescription, label_fwd, window_s: float, model):
    seen = list(dict.fromkeys(n for _, _, m in msgs for n in m.name))
    names = [n for n in seen if "wheel" in n.lower()] or seen
    urdf = {w.name: w for w in model.wheels} if model is not None else {}
    if urdf and set(urdf) & set(names):
        names = [n for n in names if n in urdf]
    vel, pos, comp = _joint_rates(msgs, names)
    has_v, has_p = any(vel.values()), any(pos.values())
    field = "velocity"
    if not has_v and has_p:
        field, how = "position", "the messages carry no velocities: the positions differentiated on their stamps"
    elif comp is None:
        how = "the velocity field (no positions, or too little motion, to compare it with)"
    elif comp.other_unit or abs(comp.ratio - 1) > AGREE:
        field, how = "position", f"its velocity reads {comp.line()}: the positions differentiated on their stamps"
    else:
        how = f"the velocity field ({comp.line()})"
    series = pos if field == "position" else vel
    n = [f"wheels: {topic} (JointState, {len(names)} wheel joints)", f"field: {field}: {how}"]
    joints = []
    for name in names:
        w = urdf.get(name)
        side = _side(name) or (w.side if w is not None else None)
        sign, sign_how = _joint_sign(np.array(series[name]).reshape(-1, 2), label_fwd, w.sign if w else 0)
        if w is not None and w.sign and w.sign != sign:
            sign_how += f"; the URDF's axis says {w.sign:+d}"
        if side is None:
            prop.missing.append(f"wheels: cannot tell the side of joint {name} (set side: left or right)")
            side = "left"
        joints.append({"name": name, "side": side, "sign": sign})
        n.append(f"  {name}: side {side}, sign {sign:+d} ({sign_how})")
    if not names or not (has_v or has_p):
        prop.missing.append(f"wheels: {topic} carries no joint velocities or positions in the first {window_s:.0f} s")
    elif {j["side"] for j in joints} != {"left", "right"}:
        prop.missing.append("wheels: need at least one left and one right wheel joint")
    radius = robot.wheel_radius * robot.wheel_radius_multiplier
    if model is not None and model.wheel_radius:
        radius = model.wheel_radius
        n.append(f"radius: the wheel radius of {model.source}: {radius:g} m")
    else:
        n.append(f"radius: the nominal wheel radius (robot description {robot.name}: {radius:g} m): check")
    prop.notes["wheels"] = n
    prop.data["wheels"] = {"topic": topic, "type": "joint_state", "field": field, "radius": radius, "joints": joints}


def _rpy_deg(R: np.ndarray, digits: int = 0) -> list[float]:
    out = [round(math.degrees(a), digits) + 0.0 for a in matrix_rpy(R)]
    return [180.0 if d == -180.0 else d for d in out]


def _window_streams(tm: TopicMap, robot: RobotDescription, win: dict, topics: dict) -> tuple[Streams, ExtractStats]:
    """The window's messages through the same conversion as an import."""
    dec = MessageDecoder(
        tm,
        robot,
        topics[tm.wheels.topic].msgtype,
        topics[tm.labels.topic].msgtype if tm.labels else None,
        keep_label_poses=True,
    )
    rows: dict[str, tuple[list[int], list]] = {k: ([], []) for k in ("imu", "wheels", "labels")}
    # In receive order across the roles, as a bag is read (a GNSS label takes the wheels' direction).
    msgs = [(recv, role, msg) for role, topic in tm.topics().items() for _, recv, msg in win.get(topic, [])]
    for recv, role, msg in sorted(msgs, key=lambda r: r[0]):
        r = dec.decode(role, msg, recv)
        if r is not None:
            rows[role][0].append(r[0])
            rows[role][1].append(r[1])
    return streams_from_rows(rows, tm.labels is not None), dec.stats


def _estimate_window_mount(prop: Proposal, it: str, win: dict, robot: RobotDescription, topics: dict):
    """consistency.estimate_mount on the window fused with the IMU unrotated: the mount in IMU axes."""
    data = {k: v for k, v in prop.data.items() if k in ("wheels", "labels")}
    data["imu"] = {"topic": it, "rotation": {"rpy_deg": [0, 0, 0]}}
    try:
        tm = parse_topic_map(data, "provisional map")
        streams, _ = _window_streams(tm, robot, win, topics)
        fused = fuse(streams, tm.fusion_config())
    except (BagError, FusionError, KeyError, ValueError):
        return None
    if len(fused) < 50:
        return None
    return consistency.estimate_mount(
        consistency.Signals.from_fused(fused.seq, fused.u, fused.label, fused.valid), robot
    )


def _propose_imu(prop: Proposal, c: _Candidates, win: dict, robot: RobotDescription, topics: dict, model=None):
    if not c.imus:
        prop.missing.append("imu: no sensor_msgs/Imu topic")
        return
    it = c.imus[0]
    prop.data["imu"] = {"topic": it}
    notes = [f"imu: {it}"] + (["other IMU topics: " + ", ".join(c.imus[1:])] if c.imus[1:] else [])
    msgs = win.get(it, [])
    if len(msgs) < 20:
        prop.data["imu"]["rotation"] = {"rpy_deg": [0, 0, 0]}
        prop.notes["imu"] = notes + ["rotation: too few IMU messages to check the mount: check"]
        return
    acc = np.array([(m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z) for _, _, m in msgs])
    mean = acc.mean(axis=0)
    notes.append(
        f"rotation: IMU frame -> base_link (v_base = R v_imu); mean specific force in the IMU frame "
        f"({mean[0]:+.2f}, {mean[1]:+.2f}, {mean[2]:+.2f}) m/s²"
    )
    mount = _estimate_window_mount(prop, it, win, robot, topics)
    frame = str(getattr(getattr(msgs[0][2], "header", None), "frame_id", "") or "")
    urdf = model.mount(frame) if model is not None else None
    if mount is None:
        if urdf is not None:
            prop.data["imu"]["rotation"] = {"rpy_deg": _rpy_deg(urdf[0], 2)}
            prop.notes["imu"] = notes + [f"rotation: {urdf[1]} in {model.source} (not enough motion to check it)"]
            return
        rot, more = _gravity_only_rotation(mean)
        prop.data["imu"]["rotation"] = rot
        prop.notes["imu"] = notes + more
        return
    A, angle = axis_aligned(mount.correction)
    R = A if angle <= SNAP_DEG else mount.correction
    prop.data["imu"]["rotation"] = {"rpy_deg": _rpy_deg(R, 0 if angle <= SNAP_DEG else 1)}
    notes.append(
        f"up = the gyro's rotation axis against the {mount.reference} (r={mount.r_yaw:+.2f}); forward from the "
        f"acceleration against the wheels' (r={mount.r_forward:+.2f})"
        + (f"; {angle:.0f}° from an axis-aligned mount: check" if angle > SNAP_DEG else "")
    )
    if urdf is not None:
        off = math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(urdf[0].T @ mount.correction)) - 1) / 2))))
        if off <= SNAP_DEG:
            prop.data["imu"]["rotation"] = {"rpy_deg": _rpy_deg(urdf[0], 2)}
            notes.append(f"rotation: {urdf[1]} in {model.source}; the data agrees within {off:.1f}°")
        else:
            notes.append(
                f"check: {urdf[1]} in {model.source} is rpy {_rpy_deg(urdf[0], 1)} deg, {off:.0f}° from what the "
                "data says (the data's is used: the driver's frame is not the URDF's?)"
            )
    if mount.accel_sign < 0:
        prop.data["imu"]["accel_scale"] = -1.0
        notes.append(
            "accel_scale: gravity reads negative on the axis the gyro says is up: the accelerometer reports "
            "acceleration, not specific force (REP-145), or its frame is left-handed: check"
        )
    if not 8.0 < mount.gravity < 11.5:
        notes.append(
            f"check: |mean specific force| is {mount.gravity:.2f} m/s², not gravity (does the IMU report m/s²?)"
        )
    prop.notes["imu"] = notes


def _gravity_only_rotation(mean: np.ndarray) -> tuple[dict, list[str]]:
    """Without motion: 'up' from the mean specific force alone, forward assumed (to be checked)."""
    g = float(np.linalg.norm(mean))
    up = int(np.argmax(np.abs(mean)))
    z_row = np.zeros(3)
    z_row[up] = math.copysign(1.0, mean[up])
    a = next(i for i in range(3) if i != up)
    x_row = np.zeros(3)
    x_row[a] = 1.0
    R = np.stack([x_row, np.cross(z_row, x_row), z_row])
    notes = [f"check: not enough motion to check the mount: up from gravity alone, forward assumed IMU +{'xyz'[a]}"]
    if not 8.0 < g < 11.5:
        notes.append(f"check: |mean specific force| is {g:.2f} m/s², not gravity (does the IMU report m/s²?)")
    return {"rpy_deg": _rpy_deg(R)}, notes


def _propose_fusion(prop: Proposal, c: _Candidates, win: dict) -> None:
    fusion = {"label_gap_s": 0.2, "wheel_gap_s": 0.2, "imu_gap_s": 0.1}
    notes = ["fusion: gaps longer than these invalidate labels / skip samples (docs/bags.md)"]
    for key, topic in (
        ("label_gap_s", c.label_topic),
        ("wheel_gap_s", c.wheel_topic),
        ("imu_gap_s", c.imus[0] if c.imus else None),
    ):
        rate = _rate([s for s, _, _ in win.get(topic, [])]) if topic else None
        if rate and 3.0 / rate > fusion[key]:
            fusion[key] = round(3.0 / rate, 2)
            notes.append(f"{key} raised to 3 periods of the {rate:.1f} Hz {topic}")
    prop.data["fusion"] = fusion
    prop.notes["fusion"] = notes

"""The robot's own geometry from a recording: its URDF (/robot_description) and static transforms.

robot_state_publisher publishes the URDF on /robot_description (std_msgs/String) and the fixed
joints on /tf_static (tf2_msgs/TFMessage); a bag that recorded them says what the robot is:

- wheel radius: the radius of the cylinder (or sphere) of the wheel joints' child links, collision
  geometry first (what the simulation and the planners use), else visual;
- track: the distance between the left and the right wheel joint origins in base_link y (mean per
  side: a skid-steer's front and rear wheels);
- each wheel joint's side (y > 0: left) and sign (+1 when a positive rotation about its axis rolls
  the robot forward, i.e. the axis points along base_link +y);
- the IMU mount: the rotation of the IMU's frame (its messages' frame_id, or a link named imu) in
  base_link, v_base = R · v_imu, as in the topic map's imu.rotation.

Parsed with the standard library's XML parser; a document with a DOCTYPE or entities is refused
(no URDF needs them, and entity expansion is how XML bombs work).
"""

from __future__ import annotations

import logging
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import numpy as np

from odomlearn.common.odometry.rotations import matrix_rpy, quaternion_matrix, rpy_matrix

log = logging.getLogger(__name__)
STRING_TYPE = "std_msgs/msg/String"
TF_TYPE = "tf2_msgs/msg/TFMessage"
MAX_URDF_BYTES = 10_000_000
BASE_NAMES = ("base_link", "base_footprint")


class UrdfError(ValueError):
    """A robot description that cannot be read, as one line."""


Transform = tuple[np.ndarray, np.ndarray]  # (R, t): x_parent = R · x_child + t


def _compose(a: Transform, b: Transform) -> Transform:
    return a[0] @ b[0], a[0] @ b[1] + a[1]


def _inverse(a: Transform) -> Transform:
    return a[0].T, -a[0].T @ a[1]


@dataclass(frozen=True)
class WheelJoint:
    name: str
    link: str
    side: str  # left | right
    sign: int  # +1: a positive joint rotation rolls the robot forward; 0: cannot tell
    y: float  # joint origin in base_link y [m]
    radius: float | None  # m, from the child link's geometry


@dataclass
class RobotModel:
    """What a URDF and/or /tf_static say about the robot, in its base frame."""

    source: str  # where it was read ("/robot_description (URDF)", "/tf_static", both)
    base: str  # the base frame (base_link, else base_footprint, else the tree's root)
    frames: dict[str, Transform] = field(default_factory=dict)  # frame → its pose in base
    wheels: list[WheelJoint] = field(default_factory=list)
    name: str = ""

    @property
    def wheel_radius(self) -> float | None:
        r = [w.radius for w in self.wheels if w.radius]
        return float(np.median(r)) if r else None

    @property
    def track(self) -> float | None:
        left = [w.y for w in self.wheels if w.side == "left"]
        right = [w.y for w in self.wheels if w.side == "right"]
        if not left or not right:
            return None
        return float(np.mean(left) - np.mean(right))

    def mount(self, frame: str | None = None) -> tuple[np.ndarray, str] | None:
        """(R, frame) of the IMU frame in base: `frame` (the IMU messages' frame_id) when the tree
        has it, else the one frame whose name says imu."""
        if frame and frame.lstrip("/") in self.frames:
            name = frame.lstrip("/")
            return self.frames[name][0], name
        cands = sorted((f for f in self.frames if "imu" in f.lower()), key=lambda f: (f != "imu_link", len(f), f))
        return (self.frames[cands[0]][0], cands[0]) if cands else None

    def line(self) -> str:
        parts = []
        if self.wheel_radius:
            parts.append(f"wheel radius {self.wheel_radius:.4g} m")
        if self.track:
            parts.append(f"track {self.track:.4g} m")
        if self.wheels:
            parts.append("wheel joints " + ", ".join(f"{w.name} ({w.side}, {w.sign:+d})" for w in self.wheels))
        m = self.mount()
        if m is not None:
            parts.append(f"{m[1]} rpy {_rpy_text(m[0])} deg")
        return f"{self.source}{' ' + self.name if self.name else ''}: " + ("; ".join(parts) or "no wheels or IMU")


def _rpy_text(R: np.ndarray) -> str:
    return "(" + ", ".join(f"{round(math.degrees(a), 1) + 0.0:g}" for a in matrix_rpy(R)) + ")"


def _floats(text: str | None, n: int, default: float = 0.0) -> np.ndarray:
    if not text:
        return np.full(n, default)
    vals = [float(v) for v in text.split()]
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise UrdfError(f"expected {n} numbers, got {text!r}")
    return np.array(vals)


def _origin(el) -> Transform:
    o = el.find("origin")
    if o is None:
        return np.eye(3), np.zeros(3)
    return rpy_matrix(*_floats(o.get("rpy"), 3)), _floats(o.get("xyz"), 3)


def _link_radius(link) -> float | None:
    for kind in ("collision", "visual"):
        for shape in ("cylinder", "sphere"):
            for g in link.findall(f"{kind}/geometry/{shape}"):
                try:
                    r = float(g.get("radius", "nan"))
                except ValueError:
                    continue
                if math.isfinite(r) and r > 0:
                    return r
    return None


def _tree_frames(edges: dict[str, tuple[str, Transform]], names: set[str]) -> tuple[str, dict[str, Transform]]:
    """Every frame's pose in the base frame, from child → (parent, T_parent_child)."""

    def from_root(f: str, seen: set[str]) -> tuple[str, Transform]:
        if f not in edges:
            return f, (np.eye(3), np.zeros(3))
        if f in seen:
            raise UrdfError(f"the transform tree has a loop at {f}")
        parent, T = edges[f]
        root, T_p = from_root(parent, seen | {f})
        return root, _compose(T_p, T)

    roots = {f: from_root(f, set()) for f in names}
    base = next((b for b in BASE_NAMES if b in names), None)
    if base is None:
        counts: dict[str, int] = {}
        for r, _ in roots.values():
            counts[r] = counts.get(r, 0) + 1
        base = max(counts, key=lambda r: counts[r]) if counts else ""
    base_root, T_rb = roots.get(base, (base, (np.eye(3), np.zeros(3))))
    inv = _inverse(T_rb)
    return base, {f: _compose(inv, T) for f, (r, T) in roots.items() if r == base_root}


def parse_urdf(text: str) -> RobotModel:
    """The wheels, track and frames of a URDF document (raises UrdfError naming what is wrong)."""
    if len(text) > MAX_URDF_BYTES:
        raise UrdfError(f"the URDF is {len(text)} bytes (more than {MAX_URDF_BYTES})")
    if "<!DOCTYPE" in text or "<!ENTITY" in text:
        raise UrdfError("the URDF has a DOCTYPE or entities (refused: no URDF needs them)")
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise UrdfError(f"not valid XML: {exc}") from None
    if root.tag != "robot":
        raise UrdfError(f"the root element is <{root.tag}>, not <robot>")
    links = {el.get("name", ""): el for el in root.findall("link")}
    edges: dict[str, tuple[str, Transform]] = {}
    joints = []
    for j in root.findall("joint"):
        parent_el, child_el = j.find("parent"), j.find("child")
        if parent_el is None or child_el is None:
            continue
        p, c = parent_el.get("link", ""), child_el.get("link", "")
        T = _origin(j)
        edges[c] = (p, T)
        axis_el = j.find("axis")  # URDF default: the joint axis is x
        axis = _floats(axis_el.get("xyz"), 3) if axis_el is not None else np.array([1.0, 0.0, 0.0])
        joints.append((j.get("name", ""), j.get("type", ""), c, axis))
    base, frames = _tree_frames(edges, set(links) | set(edges) | {p for p, _ in edges.values()})
    model = RobotModel("/robot_description (URDF)", base, frames, name=root.get("name", ""))
    for name, typ, child, axis in joints:
        low = f"{name} {child}".lower()
        if typ not in ("continuous", "revolute") or "wheel" not in low or "caster" in low or child not in frames:
            continue
        R, t = frames[child]
        a = R @ axis
        if np.linalg.norm(a) < 1e-9:
            continue
        a = a / np.linalg.norm(a)
        sign = int(np.sign(a[1])) if abs(a[1]) > 0.7 else 0  # rolling forward: rotation about +y
        radius = _link_radius(links[child]) if child in links else None
        model.wheels.append(WheelJoint(name, child, "left" if t[1] > 0 else "right", sign, float(t[1]), radius))
    return model


def from_tf_static(transforms: list[tuple[str, str, np.ndarray, np.ndarray]], model: RobotModel | None) -> RobotModel:
    """The frames of /tf_static's (parent, child, translation, quaternion xyzw) added to a URDF's model
    (or a model of its own): a frame the URDF does not have is taken from the transforms."""
    edges: dict[str, tuple[str, Transform]] = {}
    for parent, child, t, q in transforms:
        try:
            R = quaternion_matrix(*(float(v) for v in q))
        except ValueError:
            continue
        edges[child.lstrip("/")] = (parent.lstrip("/"), (R, np.asarray(t, dtype=np.float64)))
    base, frames = _tree_frames(edges, set(edges) | {p for p, _ in edges.values()})
    if model is None:
        return RobotModel("/tf_static", base, frames)
    if base == model.base:
        for f, T in frames.items():
            model.frames.setdefault(f, T)
        model.source += " and /tf_static"
    return model


def read_robot_model(bag) -> RobotModel | None:
    """The robot model of a bag's /robot_description and /tf_static, or None (not recorded, or
    unreadable: logged)."""
    urdf_topics = [t for t, i in bag.topics.items() if i.msgtype == STRING_TYPE and t.endswith("robot_description")]
    tf_topics = [t for t, i in bag.topics.items() if i.msgtype == TF_TYPE and t.endswith("tf_static")]
    if not urdf_topics and not tf_topics:
        return None
    text: str | None = None
    transforms: list[tuple[str, str, np.ndarray, np.ndarray]] = []
    for topic, _, msg in bag.messages(urdf_topics + tf_topics):
        if topic in urdf_topics:
            text = text or str(msg.data)
        else:
            for tf in msg.transforms:
                tr, rot = tf.transform.translation, tf.transform.rotation
                xyz, q = np.array([tr.x, tr.y, tr.z]), np.array([rot.x, rot.y, rot.z, rot.w])
                transforms.append((str(tf.header.frame_id), str(tf.child_frame_id), xyz, q))
    model = None
    if text:
        try:
            model = parse_urdf(text)
        except UrdfError as exc:
            log.warning("%s: cannot use the URDF: %s", urdf_topics[0], exc)
    if transforms:
        model = from_tf_static(transforms, model)
    return model

"""wheels.mirror, wheels.twist_frame and labels.mirror (common/io/topic_map.py).

A recording whose wheel odometry and labels are in mirrored (left-handed) frames and whose wheel
twist is in the odometry's parent frame, as robot_localization's 2014 test bag has them, imports with
these keys exactly as the plain recording of the same drive does; without them the checks refuse it
as they did before the keys existed, and the refusal names the mirror as the other explanation. The
forward speed of a parent-frame twist does not depend on whether it is taken before or after the
mirror. The keys are for wheel odometry only: on a JointState map they are one-line errors.
"""

from __future__ import annotations

import copy
import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from odomlearn.common.io import fixes
from odomlearn.common.io.bags import import_bag
from odomlearn.common.io.topic_map import ODOMETRY_TYPE, BagError, MessageDecoder, parse_topic_map
from odomlearn.common.odometry.robot import default_robot
from odomlearn.common.sim.example_bag import Quirks, make_example_bag

JACKAL = default_robot()
DURATION = 40.0
SEED = 5
# The robot_localization bag's three properties at once; the plain bag is the same drive.
PLAIN = Quirks(wheels="odometry")
MIRRORED = Quirks(wheels="odometry", odom_mirrored=True, odom_twist_in_parent=True, label_mirrored=True)


@pytest.fixture(scope="module")
def examples(tmp_path_factory):
    root = tmp_path_factory.mktemp("frames")
    return {
        name: make_example_bag(root / f"{name}.bag", "bag", DURATION, seed=SEED, quirks=q)
        for name, q in (("plain", PLAIN), ("mirrored", MIRRORED))
    }


def _with(topic_map: dict, wheels: dict | None = None, labels: dict | None = None) -> dict:
    tm = copy.deepcopy(topic_map)
    tm["wheels"].update(wheels or {})
    tm["labels"].update(labels or {})
    return tm


FRAMES = {"wheels": {"mirror": True, "twist_frame": "parent"}, "labels": {"mirror": True}}


def test_the_mirrored_parent_frame_bag_imports_as_the_plain_one(examples):
    """Same stamps, validity and IMU bit for bit; wheel speeds and labels within float rounding."""
    plain_map = examples["plain"].topic_map
    plain, _, _ = import_bag(examples["plain"].path, parse_topic_map(plain_map), JACKAL)
    mirrored, stats, _ = import_bag(examples["mirrored"].path, parse_topic_map(_with(plain_map, **FRAMES)), JACKAL)
    assert len(plain) > 900
    np.testing.assert_array_equal(mirrored.stamp_ns, plain.stamp_ns)
    np.testing.assert_array_equal(mirrored.valid, plain.valid)
    np.testing.assert_array_equal(mirrored.u[:, 2:], plain.u[:, 2:])
    np.testing.assert_allclose(mirrored.u[:, :2], plain.u[:, :2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(mirrored.label, plain.label, rtol=0, atol=1e-9)
    # The twist, turned into the child frame, is its pose's rate (as the plain bag's is).
    assert stats.fields is not None and stats.fields.same_signal, stats.fields


def test_without_the_keys_the_checks_refuse_as_before(examples, caplog):
    """Without the mirrors the gyro is the odd one out of the yaw vote (with or without twist_frame):
    refused, the printed fix mirrors the IMU (imu.rotation with accel_scale −1, which the data cannot
    tell from mirrored wheels and labels), and the line names the two mirrors as the other
    explanation. Either one applied, the bag imports. The parent-frame twist alone is only warned
    about on this drive (it reads 0.95× its pose's rate, r = 0.95; the odometry-parent-twist defect
    of tests/test_diagnoses.py turns more and is refused), and twist_frame: parent takes the warning
    away."""
    path, plain_map = examples["mirrored"].path, examples["plain"].topic_map
    for tm in (plain_map, _with(plain_map, {"twist_frame": "parent"})):
        with pytest.raises(BagError, match="imu: the gyro's yaw axis is inverted") as exc:
            import_bag(path, parse_topic_map(tm), JACKAL)
        line = str(exc.value)
        fix = fixes.parse(line)
        assert fix is not None and set(fix) == {"imu.rotation", "imu.accel_scale"}, line
        assert fix["imu.accel_scale"] == -1.0, line
        assert "wheels.mirror: true (a JointState: its sides swapped) and labels.mirror: true instead" in line
        imu_mirrored, _ = fixes.apply(tm, None, fix)
        import_bag(path, parse_topic_map(imu_mirrored), JACKAL)
    caplog.set_level("WARNING")
    import_bag(path, parse_topic_map(_with(plain_map, {"mirror": True}, {"mirror": True})), JACKAL)
    assert "CHECK wheels: the odometry twist reads 0.95× the rate of its pose" in caplog.text, caplog.text
    caplog.clear()
    import_bag(path, parse_topic_map(_with(plain_map, **FRAMES)), JACKAL)
    assert "CHECK" not in caplog.text, caplog.text


def test_labels_mirror_comes_before_the_label_rotation(tmp_path):
    """3D labels of a z-down sensor (labels.rotation rpy (180, 0, 0): its y axis is horizontal) in a
    mirrored frame: reflected as p → S p, R → S R S first, then turned by the rotation, they are the
    plain bag's labels; without the mirror their yaw turns against the gyro's and they are refused."""
    q = Quirks(label_rpy_deg=(180.0, 0.0, 0.0))
    plain = make_example_bag(tmp_path / "plain.bag", "bag", 30.0, seed=SEED, quirks=q)
    mirrored = make_example_bag(tmp_path / "m.bag", "bag", 30.0, seed=SEED, quirks=replace(q, label_mirrored=True))
    assert mirrored.topic_map["labels"]["mirror"] is True
    a, _, _ = import_bag(plain.path, parse_topic_map(plain.topic_map), JACKAL)
    b, _, _ = import_bag(mirrored.path, parse_topic_map(mirrored.topic_map), JACKAL)
    np.testing.assert_array_equal(b.valid, a.valid)
    np.testing.assert_allclose(b.label, a.label, rtol=0, atol=1e-9)
    with pytest.raises(BagError, match="labels: the label sensor.s frame is not the topic map.s"):
        import_bag(mirrored.path, parse_topic_map(plain.topic_map), JACKAL)


def _odometry(x: float, y: float, yaw: float, vx: float, vy: float, w: float):
    v3 = lambda a, b, c: SimpleNamespace(x=a, y=b, z=c)  # noqa: E731
    quat = SimpleNamespace(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
    return SimpleNamespace(
        header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=0)),
        pose=SimpleNamespace(pose=SimpleNamespace(position=v3(x, y, 0.0), orientation=quat)),
        twist=SimpleNamespace(twist=SimpleNamespace(linear=v3(vx, vy, 0.0), angular=v3(0.0, 0.0, w))),
    )


def _speed_and_rate(wheels: dict, msg) -> tuple[float, float]:
    tm = parse_topic_map({"imu": {"topic": "/i"}, "wheels": {"topic": "/o", "track": 1.0, **wheels}})
    _, (v_l, v_r) = MessageDecoder(tm, JACKAL, ODOMETRY_TYPE, None).wheels(msg, 0)
    return 0.5 * (v_l + v_r), v_r - v_l


def test_the_forward_speed_does_not_depend_on_the_mirrors_order():
    """The import mirrors first and projects on the mirrored yaw; the pre-processing the real-data
    result once needed projected on the raw yaw: v = vx·cos ψ + vy·sin ψ either way, ω negated."""
    rng = np.random.default_rng(0)
    for x, y, yaw, vx, vy, w in rng.uniform(-3.2, 3.2, (200, 6)):
        msg = _odometry(x, y, yaw, vx, vy, w)
        psi = math.atan2(
            2 * msg.pose.pose.orientation.z * msg.pose.pose.orientation.w, 1 - 2 * msg.pose.pose.orientation.z**2
        )
        v, om = _speed_and_rate({"mirror": True, "twist_frame": "parent"}, msg)
        assert v == pytest.approx(vx * math.cos(psi) + vy * math.sin(psi), abs=1e-12)
        assert om == pytest.approx(-w, abs=1e-12)
        assert _speed_and_rate({"twist_frame": "parent"}, msg)[0] == pytest.approx(v, abs=1e-12)
        assert _speed_and_rate({"mirror": True}, msg) == pytest.approx((vx, -w), abs=1e-12)
        assert _speed_and_rate({}, msg) == pytest.approx((vx, w), abs=1e-12)


JOINTS = [{"name": "l", "side": "left"}, {"name": "r", "side": "right"}]


@pytest.mark.parametrize(
    ("wheels", "labels", "message"),
    [
        (
            {"type": "joint_state", "joints": JOINTS, "mirror": True},
            {},
            "wheels: mirror and twist_frame are for type odometry",
        ),
        ({"joints": JOINTS, "twist_frame": "parent"}, {}, "wheels: mirror and twist_frame are for type odometry"),
        ({"type": "odometry", "twist_frame": "world"}, {}, "wheels.twist_frame: Input should be 'child' or 'parent'"),
        ({"type": "odometry", "mirror": "sideways"}, {}, "wheels.mirror: Input should be a valid boolean"),
        ({"type": "odometry"}, {"mirror": "sideways"}, "labels.mirror: Input should be a valid boolean"),
        ({"type": "odometry"}, {"twist_frame": "parent"}, "labels.twist_frame: Extra inputs are not permitted"),
    ],
)
def test_the_keys_are_validated_in_one_line(wheels, labels, message):
    data = {"imu": {"topic": "/i"}, "wheels": {"topic": "/w", **wheels}, "labels": {"topic": "/l", **labels}}
    with pytest.raises(BagError) as exc:
        parse_topic_map(data, "m.yaml")
    assert str(exc.value).startswith(f"m.yaml: {message}") and "\n" not in str(exc.value), str(exc.value)
    ok = {
        "imu": {"topic": "/i"},
        "wheels": {"topic": "/w", "type": "odometry", "mirror": True, "twist_frame": "parent"},
    }
    assert parse_topic_map({**ok, "labels": {"topic": "/l", "mirror": True}}).wheels.twist_frame == "parent"

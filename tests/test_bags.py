"""Real bag formats in: ROS 1 .bag, ROS 2 .db3 and .mcap made from the simulator with real-robot
quirks (common/sim/example_bag.py), imported and compared per sample with
the simulator's own 25 Hz stream; topic-map proposal; errors on bad bags and maps."""

from __future__ import annotations

import math
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest
import yaml

from odomlearn.common.io import bags
from odomlearn.common.io.bags import import_bag
from odomlearn.common.io.fused import read_fused, read_metadata, to_arrays
from odomlearn.common.odometry import rotations, se2
from odomlearn.common.odometry.robot import default_robot
from odomlearn.common.sim.example_bag import EPOCH_NS, make_example_bag
from odomlearn.tools import bag_import

JACKAL = default_robot()

DURATION = 40.0
# Tolerances of the import against the simulator's own 25 Hz stream: about 2× the worst case
# measured over 6 seeds × 60 s (docs/bags.md). They come from the header-stamp jitter (IMU σ 0.2 ms,
# wheels and labels σ 1 ms) acting on tick-quantised wheel speeds and noisy 200 Hz IMU samples, and
# from the labels' 30 Hz → 25 Hz interpolation; without jitter u is exact to 1e-12.
TOL_U = np.array(
    [0.012, 0.012, 0.015, 0.005, 0.010, 0.012, 0.012, 0.003]
)  # v_l v_r [m/s] ax ay az [m/s²] wx wy wz [rad/s]
TOL_LABEL = np.array([0.007, 0.007, 0.006])  # x, y [m], yaw [rad]


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    root = tmp_path_factory.mktemp("bags")
    out = {}
    for fmt in ("bag", "db3", "mcap"):
        path = root / ("jackal.bag" if fmt == "bag" else f"jackal_{fmt}")
        out[fmt] = make_example_bag(path, fmt, DURATION, seed=3)
    return out


def compare(fused, ex):
    tr = ex.trace
    i = (fused.stamp_ns - ex.epoch_ns) // 40_000_000
    assert np.all((fused.stamp_ns - ex.epoch_ns) % 40_000_000 == 0)
    du = np.abs(fused.u - tr.u[i])
    both = fused.valid & tr.label_valid[i]
    # The import expresses labels relative to its first valid label: compare in that frame.
    first = int(np.flatnonzero(fused.valid)[0])
    ref = se2.relative(tr.label[i[first]], tr.label[i])
    dl = fused.label - ref
    dl[:, 2] = se2.wrap(dl[:, 2])
    return du, np.abs(dl[both]), i


@pytest.mark.parametrize("fmt", ["bag", "db3", "mcap"])
def test_import_matches_simulator(example, fmt):
    ex = example[fmt]
    fused, stats, desc = import_bag(ex.path, bags.parse_topic_map(ex.topic_map), JACKAL)
    assert ("ROS 1" if fmt == "bag" else "ROS 2") in desc
    du, dl, i = compare(fused, ex)
    assert np.all(du.max(axis=0) < TOL_U), du.max(axis=0)
    assert np.all(dl.max(axis=0) < TOL_LABEL), dl.max(axis=0)
    # Every sample of the recording is there (the robot data has no IMU/wheel gap).
    assert fused.summary.n_published == fused.summary.n_grid >= DURATION * 25 - 2
    assert list(fused.seq) == list(range(len(fused)))
    # The injected 2 s label gap is invalid, never interpolated; elsewhere labels are valid where the
    # simulator's are (up to one sample at each edge of a gap).
    t = (fused.stamp_ns - EPOCH_NS) * 1e-9
    g0, g1 = ex.label_gap
    assert not fused.valid[(t > g0 + 0.04) & (t < g1 - 0.04)].any()
    mismatch = fused.valid != ex.trace.label_valid[i]
    in_gap = (t >= g0 - 0.1) & (t <= g1 + 0.1)
    assert mismatch[~in_gap].sum() <= 6
    # The quirks are seen and counted.
    s = fused.summary
    assert s.streams["imu"].out_of_order == 1 and s.streams["wheels"].duplicates == 1
    assert any(g.kind == "label" and 1.9 <= g.duration_s <= 2.1 for g in s.gaps)
    assert stats.messages["imu"] == DURATION * 200


def test_header_stamps_not_receive_times(example):
    """The example's labels arrive 20–40 ms late: receive times would shift them visibly."""
    ex = example["mcap"]
    tm = dict(ex.topic_map, stamps="receive")
    fused, _, _ = import_bag(ex.path, bags.parse_topic_map(tm), JACKAL)
    _du, dl, _ = compare(fused, ex)
    assert dl[:, :2].max() > 1.5 * TOL_LABEL[0]  # ≈ 30 ms × 0.4 m/s


def test_wheel_odometry_twist_as_wheel_source(example):
    ex = example["db3"]
    tm = dict(
        ex.topic_map, wheels={"topic": "/jackal_velocity_controller/odom", "type": "odometry", "track": 1.5 * 0.37559}
    )
    fused, _, _ = import_bag(ex.path, bags.parse_topic_map(tm), JACKAL)
    du, _, _ = compare(fused, ex)
    assert np.all(du[:, :2].max(axis=0) < TOL_U[:2])


def test_single_files_without_metadata(example, tmp_path):
    """A .mcap or .db3 copied out of its bag folder still reads (definitions from the file)."""
    for fmt in ("mcap", "db3"):
        ex = example[fmt]
        src = next(ex.path.glob(f"*.{fmt}"))
        dst = tmp_path / f"alone.{fmt}"
        shutil.copy(src, dst)
        with bags.open_bag(dst) as bag:
            assert "file" in bag.kind and bag.topics["/imu/data"].count == DURATION * 200
        fused, _, _ = import_bag(dst, bags.parse_topic_map(ex.topic_map), JACKAL)
        du, _, _ = compare(fused, ex)
        assert np.all(du.max(axis=0) < TOL_U)


@pytest.mark.parametrize("fmt", ["bag", "db3", "mcap"])
def test_proposal_finds_topics_joints_signs_and_mount(example, fmt):
    ex = example[fmt]
    with bags.open_bag(ex.path) as bag:
        prop = bags.propose(bag, JACKAL)
    assert prop.missing == [] and prop.complete
    text = prop.yaml()
    tm = bags.parse_topic_map(yaml.safe_load(text))  # the printed YAML is a ready-to-save map
    true = bags.parse_topic_map(ex.topic_map)
    assert tm.imu.topic == "/imu/data" and tm.wheels.topic == "/joint_states"
    assert tm.labels.topic == true.labels.topic  # not the wheel odometry, also an Odometry topic
    assert {(j.name, j.side, j.sign) for j in tm.wheels.joints} == {
        (j.name, j.side, j.sign) for j in true.wheels.joints
    }
    np.testing.assert_allclose(tm.imu.rotation.matrix(), true.imu.rotation.matrix(), atol=1e-9)
    assert "MISSING" not in text and "/jackal_velocity_controller/odom" in text


def test_proposal_reports_what_is_missing(tmp_path):
    """A bag with only an IMU: the proposal names the missing wheels and labels; import exits 2."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    path = tmp_path / "imu_only"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=ts)
        c2 = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
        v = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=9.81)
        for k in range(100):
            hdr = T["std_msgs/msg/Header"](
                stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=k * 5_000_000), frame_id="imu"
            )
            m = T["sensor_msgs/msg/Imu"](
                header=hdr,
                orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=np.zeros(9),
                angular_velocity=v,
                angular_velocity_covariance=np.zeros(9),
                linear_acceleration=v,
                linear_acceleration_covariance=np.zeros(9),
            )
            w.write(c, 10**9 + k * 5_000_000, ts.serialize_cdr(m, "sensor_msgs/msg/Imu"))
            w.write(
                c2, 10**9 + k * 5_000_000, ts.serialize_cdr(T["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String")
            )
    with bags.open_bag(path) as bag:
        prop = bags.propose(bag, JACKAL)
    assert not prop.complete
    assert any(m.startswith("wheels") for m in prop.missing) and any(m.startswith("labels") for m in prop.missing)
    assert "# MISSING: wheels" in prop.yaml() and "/chatter" in prop.yaml()


class _TopicsOnly(bags.Bag):
    """A bag with topics and types but no messages: what the proposal makes of names alone."""

    kind = "test"

    def __init__(self, topics: dict[str, str]) -> None:
        super().__init__(Path("names-only"))
        self.topics = {t: bags.TopicInfo(typ, 100) for t, typ in topics.items()}

    def _iter(self, topics):
        return iter(())


@pytest.mark.parametrize(
    "topics,wheels,labels",
    [
        (
            {
                "/joint_states": bags.JOINT_STATE_TYPE,
                "/odom": bags.ODOMETRY_TYPE,
                "/camera/odom/sample": bags.ODOMETRY_TYPE,
            },
            "/joint_states",
            "/camera/odom/sample",
        ),
        (
            {
                "/odom": bags.ODOMETRY_TYPE,
                "/odometry/filtered": bags.ODOMETRY_TYPE,
                "/vrpn/robot/pose": bags.POSE_TYPES[0],
            },
            "/odom",
            "/vrpn/robot/pose",
        ),
        (
            {"/jackal_velocity_controller/odom": bags.ODOMETRY_TYPE, "/vio/odom": bags.ODOMETRY_TYPE},
            "/jackal_velocity_controller/odom",
            "/vio/odom",
        ),
        ({"/odom": bags.ODOMETRY_TYPE}, "/odom", None),
    ],
)
def test_proposal_from_topic_names(topics, wheels, labels):
    prop = bags.propose(_TopicsOnly({"/imu/data_raw": bags.IMU_TYPE, "/imu/data": bags.IMU_TYPE, **topics}), JACKAL)
    assert prop.data["wheels"]["topic"] == wheels
    assert prop.data.get("labels", {}).get("topic") == labels
    assert prop.data["imu"]["topic"] == "/imu/data"
    assert any(m.startswith("labels") for m in prop.missing) == (labels is None)


def run_import(capsys, *argv):
    code = bag_import.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_import_and_propose(example, tmp_path, capsys):
    ex = example["mcap"]
    code, out, err = run_import(capsys, str(ex.path), "--propose")
    assert code == 0 and out.startswith("# odomlearn topic map proposed for")
    tm_file = tmp_path / "topic_map.yaml"
    tm_file.write_text(out)
    # Fix what the proposal cannot know (the camera extrinsic), as a user would.
    data = yaml.safe_load(out)
    data["labels"]["extrinsic"] = list(ex.topic_map["labels"]["extrinsic"])
    tm_file.write_text(yaml.safe_dump(data))
    dst = tmp_path / "fused.mcap"
    code, out, err = run_import(capsys, str(ex.path), "--topic-map", str(tm_file), "-o", str(dst))
    assert code == 0, err
    assert out.startswith(
        f"wrote {dst}: 999 samples"
    )  # grid 0 … 39.92 s: the last wheel stamp jitters to just before 39.96 s
    arr = to_arrays(read_fused(str(dst)))
    assert len(arr) == 999 and arr.valid.sum() > 900
    meta = read_metadata(str(dst))
    assert "ROS 2 bag" in meta["bag"] and "/vio/pose" in meta["topic_map"]
    # Without a topic map: the proposal is printed and, being complete, used.
    dst2 = tmp_path / "fused2.mcap"
    code, out, err = run_import(capsys, str(ex.path), "-o", str(dst2))
    assert code == 0 and "imu:" in out and f"wrote {dst2}" in out


def test_topic_map_toml_and_quaternion(example, tmp_path):
    # rpy (180°, 0, 90°) = Rz(90°)·Rx(180°) = q_z(90°) ⊗ q_x(180°) = (x, y, z, w) = (√½, √½, 0, 0)
    R = rotations.rpy_matrix(math.pi, 0, math.pi / 2)
    qx = qy = math.sqrt(0.5)
    ex = example["bag"]
    joints = "\n".join(
        f'[[wheels.joints]]\nname = "{j["name"]}"\nside = "{j["side"]}"\nsign = {j["sign"]}'
        for j in ex.topic_map["wheels"]["joints"]
    )
    toml = f"""
[imu]
topic = "/imu/data"
rotation = {{ quaternion = [{qx}, {qy}, 0.0, 0.0] }}

[wheels]
topic = "/joint_states"
{joints}

[labels]
topic = "/t265/odom/sample"
extrinsic = [0.15, 0.0, 0.0]
"""
    p = tmp_path / "map.toml"
    p.write_text(toml)
    tm = bags.load_topic_map(p)
    np.testing.assert_allclose(tm.imu.rotation.matrix(), R, atol=1e-12)
    fused, _, _ = import_bag(ex.path, tm, JACKAL)
    du, _, _ = compare(fused, ex)
    assert np.all(du.max(axis=0) < TOL_U)


@pytest.mark.parametrize(
    "content,match",
    [
        ({"imu": {"topic": "/imu/data"}}, "wheels: Field required"),
        (
            {
                "imu": {"topic": "/i", "rotation": {"rpy_deg": [0, 0, 0], "quaternion": [0, 0, 0, 1]}},
                "wheels": {"topic": "/w"},
            },
            "give one of",
        ),
        (
            {"imu": {"topic": "/i"}, "wheels": {"topic": "/w", "joints": [{"name": "a", "side": "left"}]}},
            "at least one left and one right",
        ),
        ({"imu": {"topic": "/i"}, "wheels": {"topic": "/w"}, "lables": {"topic": "/l"}}, "lables: Extra inputs"),
    ],
)
def test_bad_topic_maps(tmp_path, content, match):
    p = tmp_path / "m.yaml"
    p.write_text(yaml.safe_dump(content))
    with pytest.raises(bags.BagError, match=match):
        bags.load_topic_map(p)


def _one_line_error(code, err):
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("odomlearn import: error: ") and "Traceback" not in err
    return lines[0]


def test_corrupt_and_missing_bags(example, tmp_path, capsys):
    # A ROS 2 bag folder whose MCAP file was cut short.
    ex = example["mcap"]
    broken = tmp_path / "broken"
    shutil.copytree(ex.path, broken)
    f = next(broken.glob("*.mcap"))
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    line = _one_line_error(*run_import(capsys, str(broken), "-o", str(tmp_path / "x.mcap"))[::2])
    assert str(broken) in line
    # A ROS 1 bag with garbage in its middle (the chunk data).
    bad = tmp_path / "garbage.bag"
    raw = bytearray(example["bag"].path.read_bytes())
    raw[5000:60000] = b"\x00" * 55000
    bad.write_bytes(bytes(raw))
    line = _one_line_error(*run_import(capsys, str(bad), "-o", str(tmp_path / "x.mcap"))[::2])
    assert "garbage.bag" in line
    # Not a bag at all; empty; missing; an SQLite file that is no bag.
    (tmp_path / "notes.db3").write_bytes(b"hello world, not a bag")
    line = _one_line_error(*run_import(capsys, str(tmp_path / "notes.db3"), "--propose")[::2])
    assert "unknown or corrupt" in line
    (tmp_path / "empty.mcap").write_bytes(b"")
    assert "empty" in _one_line_error(*run_import(capsys, str(tmp_path / "empty.mcap"), "--propose")[::2])
    assert "no such file" in _one_line_error(*run_import(capsys, str(tmp_path / "nope"), "--propose")[::2])
    db = tmp_path / "other.db3"
    sqlite3.connect(db).execute("CREATE TABLE t (x)").connection.commit()
    assert "not a ROS 2 bag" in _one_line_error(*run_import(capsys, str(db), "--propose")[::2])


def test_topic_errors_name_the_problem(example, tmp_path, capsys):
    ex = example["db3"]
    cases = [
        (dict(ex.topic_map, imu={"topic": "/imu/nope"}), "imu topic /imu/nope is not in"),
        (
            dict(ex.topic_map, imu={"topic": "/joint_states"}),
            "imu topic /joint_states is sensor_msgs/msg/JointState, expected sensor_msgs/msg/Imu",
        ),
        (
            dict(
                ex.topic_map,
                wheels=dict(
                    ex.topic_map["wheels"],
                    joints=[
                        {"name": "front_left_wheel", "side": "left"},
                        {"name": "front_right_wheel_joint", "side": "right"},
                    ],
                ),
            ),
            "joint(s) front_left_wheel never appear",
        ),
    ]
    for tm, match in cases:
        p = tmp_path / "m.yaml"
        p.write_text(yaml.safe_dump(tm))
        line = _one_line_error(
            *run_import(capsys, str(ex.path), "--topic-map", str(p), "-o", str(tmp_path / "o.mcap"))[::2]
        )
        assert match in line, line


def test_slow_imu_and_wheels_bag_has_no_skipped_sample(tmp_path):
    """A 20 Hz IMU and 10 Hz wheels (a TurtleBot3-like recording): interpolated, none skipped (the old
    fusion skipped every fifth sample as an 'imu gap', so no 10-sample window ever formed)."""
    from odomlearn.common.sim.example_bag import Quirks

    ex = make_example_bag(tmp_path / "slow", "mcap", 20.0, seed=2, quirks=Quirks(imu_every=10, wheel_every=20))
    fused, _, _ = import_bag(ex.path, bags.parse_topic_map(ex.topic_map), JACKAL)
    assert fused.summary.skipped == {} and fused.summary.n_published == fused.summary.n_grid >= 20 * 25 - 3
    assert fused.summary.streams["imu"].median_period_s == pytest.approx(0.05, abs=1e-3)

"""Real robot data out: nav_msgs/Odometry CDR, the recording MCAP (mcap + rosbags read it back),
TUM export, and a bag replayed through the running system into `odomlearn record`."""

from __future__ import annotations

import math
import shutil
import signal

import msgpack
import numpy as np
import pytest
import yaml
import zenoh
from mcap.reader import make_reader

from odomlearn.common.io import bags
from odomlearn.common.io.bags import import_bag
from odomlearn.common.io.fused import FUSED_TOPIC, SCHEMA_NAME, read_fused
from odomlearn.common.io.recording import RecordingWriter
from odomlearn.common.odometry import rotations
from odomlearn.common.odometry.robot import default_robot
from odomlearn.common.ros2 import msgs as ros2
from odomlearn.common.ros2.msgs import ODOMETRY_TYPE, TOPICS
from odomlearn.common.sim.example_bag import make_example_bag
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import FusedSample, Odometry, Pose2D
from odomlearn.tools import export
from tests.conftest import wait_for

E = 1_700_000_000 * 10**9


def odom(src: str, i: int, theta: float = 0.3) -> Odometry:
    fused = src == "fused"
    return Odometry(
        robot="jackal",
        stream=5,
        seq=i,
        stamp=E + i * 40_000_000,
        source=src,
        pose=Pose2D(x=0.01 * i, y=-0.02 * i, theta=theta),
        delta=Pose2D(x=0.004, y=0.0001, theta=0.002),
        covariance=[1e-4, 2e-5, 3e-6, 2e-5, 4e-4, 5e-6, 3e-6, 5e-6, 6e-3]
        if src == "ekf"
        else [1e-6, 0, 0, 0, 1e-6, 0, 0, 0, 1e-6],
        driven_by="vio" if fused else None,
        vio_age=0.0 if fused else None,
        correction_pending=Pose2D(x=0, y=0, theta=0) if fused else None,
    )


def fused(i: int) -> FusedSample:
    return FusedSample.from_row(
        "jackal", 5, i, E + i * 40_000_000, [0.1, 0.2, 0, 0, 9.81, 0, 0, 0.1], (0.01 * i, 0.0, 0.0) if i % 10 else None
    )


def test_odometry_cdr_roundtrip_and_msgdef():
    o = odom("ekf", 7)
    m = ros2.deserialize_odometry(ros2.serialize_odometry(o))
    assert m.header.frame_id == "odom" and m.child_frame_id == "base_link"
    assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == o.stamp
    p, q = m.pose.pose.position, m.pose.pose.orientation
    assert (p.x, p.y, p.z) == pytest.approx((0.07, -0.14, 0.0))
    assert rotations.quaternion_yaw(q.x, q.y, q.z, q.w) == pytest.approx(0.3) and q.x == q.y == 0.0
    cov = m.pose.covariance.reshape(6, 6)
    assert cov[0, 0] == 1e-4 and cov[1, 1] == 4e-4 and cov[5, 5] == 6e-3 and cov[0, 5] == 3e-6 and cov[5, 1] == 5e-6
    assert cov[2, 2] == cov[3, 3] == cov[4, 4] == 0.0
    assert m.twist.twist.linear.x == pytest.approx(0.1) and m.twist.twist.angular.z == pytest.approx(0.05)
    text = ros2.msgdef(ODOMETRY_TYPE)
    assert text.startswith("std_msgs/Header header\nstring child_frame_id\n")
    for dep in (
        "MSG: std_msgs/Header",
        "MSG: geometry_msgs/PoseWithCovariance",
        "float64[36] covariance",
        "MSG: builtin_interfaces/Time",
    ):
        assert dep in text


def write_some(writer: RecordingWriter, n: int = 100) -> None:
    for i in range(n):
        writer.write_fused(fused(i))
        for src in TOPICS:
            writer.write_odometry(odom(src, i, theta=math.remainder(-3.0 + 0.06 * i, 2 * math.pi)))


def test_single_file_recording_reads_with_mcap_and_fused_io(tmp_path):
    path = tmp_path / "run.mcap"
    with RecordingWriter(str(path), metadata={"robot": "jackal"}) as w:
        write_some(w)
    with open(path, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        assert header.profile == "ros2"
        by_topic = {ch.topic: (ch, summary.schemas[ch.schema_id]) for ch in summary.channels.values()}
        assert set(by_topic) == {FUSED_TOPIC, *TOPICS.values()}
        ch, schema = by_topic[FUSED_TOPIC]
        assert (ch.message_encoding, schema.name, schema.encoding) == ("json", SCHEMA_NAME, "jsonschema")
        for topic in TOPICS.values():
            ch, schema = by_topic[topic]
            assert (ch.message_encoding, schema.name, schema.encoding) == ("cdr", ODOMETRY_TYPE, "ros2msg")
            assert schema.data.decode() == ros2.msgdef() and "offered_qos_profiles" in ch.metadata
        assert sum(summary.statistics.channel_message_counts.values()) == 100 * (1 + len(TOPICS))
    samples = list(read_fused(str(path)))
    assert len(samples) == 100 and samples[3] == fused(3)


def test_folder_recording_reads_with_rosbags(tmp_path):
    from rosbags.highlevel import AnyReader

    out = tmp_path / "run"
    with RecordingWriter(str(out)) as w:
        write_some(w)
    assert w.fused_mode == "schemaless"
    meta = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap" and meta["message_count"] == 100 * len(TOPICS)
    with AnyReader([out]) as reader:
        assert {t: i.msgtype for t, i in reader.topics.items()} == {t: ODOMETRY_TYPE for t in TOPICS.values()}
        conns = [c for c in reader.connections if c.topic == TOPICS["ekf"]]
        msgs = [reader.deserialize(raw, c.msgtype) for c, _t, raw in reader.messages(connections=conns)]
    assert len(msgs) == 100
    assert msgs[10].pose.pose.position.x == pytest.approx(0.1) and msgs[10].pose.covariance[35] == 6e-3
    # The fused samples are in the same file, readable with the fused_io reader.
    assert len(list(read_fused(str(out / "run_0.mcap")))) == 100


def test_export_tum(tmp_path):
    path = tmp_path / "run.mcap"
    with RecordingWriter(str(path)) as w:
        write_some(w)
    written = export.export(path, tmp_path / "tum")
    assert written == {
        "odom_corrected.tum": 100,
        "odom_ekf.tum": 100,
        "odom_wheel.tum": 100,
        "odom_fused.tum": 100,
        "vio.tum": 90,
    }
    lines = [ln for ln in (tmp_path / "tum" / "odom_ekf.tum").read_text().splitlines() if not ln.startswith("#")]
    assert lines[1].startswith("1700000000.040000000 ")  # exact ns, not a float of 1.7e18
    rows = np.loadtxt(tmp_path / "tum" / "odom_ekf.tum")
    assert rows.shape == (100, 8)
    assert rows[0, 0] == pytest.approx(E * 1e-9) and np.allclose(np.diff(rows[:, 0]), 0.04, atol=1e-6)
    yaw = np.arctan2(2 * rows[:, 7] * rows[:, 6], 1 - 2 * rows[:, 6] ** 2)
    assert yaw[50] == pytest.approx(-3.0 + 0.06 * 50)
    vio = np.loadtxt(tmp_path / "tum" / "vio.tum")
    assert vio[0, 1] == pytest.approx(0.01)


def test_crash_loses_at_most_the_open_chunk(tmp_path):
    """A recorder that dies leaves no summary/footer: export still reads every complete chunk."""
    path = tmp_path / "crashed.mcap"
    w = RecordingWriter(str(path), chunk_size=16 * 1024)
    write_some(w, 310)  # 310 samples leave the last 16 KiB chunk open (300 would close it exactly)
    w.flush()
    snapshot = path.read_bytes()  # what is on disk if the process died now
    w.close()
    crashed = tmp_path / "copy.mcap"
    crashed.write_bytes(snapshot)
    written = export.export(crashed, tmp_path / "tum")
    # 16 KiB chunks hold ~20 samples × 5 messages: at most one chunk's worth is missing.
    n_odom = sum(n for name, n in written.items() if name.startswith("odom_"))
    assert 310 * len(TOPICS) - 25 * (1 + len(TOPICS)) <= n_odom < 310 * len(TOPICS)
    assert export.main([str(crashed), "-o", str(tmp_path / "tum2")]) == 0


def test_export_errors(tmp_path, capsys):
    (tmp_path / "x.mcap").write_bytes(b"nope")
    assert export.main([str(tmp_path / "x.mcap"), "-o", str(tmp_path / "o")]) == 2
    assert "not an MCAP file" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------
# Integration: bag → bridge --source bag → inference → record (file, folder, and one killed)
# ----------------------------------------------------------------------------------------------


def status_replies(session, keys: Keys, service: str) -> list[dict]:
    out = []
    # No consolidation: several recorders answer on the same key, and we want every answer.
    for r in session.get(keys.status(service), timeout=2.0, consolidation=zenoh.ConsolidationMode.NONE):
        if r.ok is not None:
            out.append(msgpack.unpackb(r.ok.payload.to_bytes()))
    return out


@pytest.mark.integration
def test_bag_replay_through_the_system_is_recorded(services, client, tmp_path):
    from rosbags.highlevel import AnyReader

    ex = make_example_bag(tmp_path / "bag", "mcap", 16.0, seed=4, label_gap_at=8.0)
    tm_file = tmp_path / "topic_map.yaml"
    tm_file.write_text(yaml.safe_dump(ex.topic_map))
    expected, _, _ = import_bag(ex.path, bags.parse_topic_map(ex.topic_map), default_robot())
    n = len(expected)
    keys = Keys(robot=services.robot)

    services.start("inference")
    services.start("rec_file", "-o", str(tmp_path / "run.mcap"), module="odomlearn.services.recorder")
    services.start("rec_dir", "-o", str(tmp_path / "run_bag"), module="odomlearn.services.recorder")
    services.start(
        "rec_killed", "-o", str(tmp_path / "killed.mcap"), "--chunk-size", "16", module="odomlearn.services.recorder"
    )
    # A service answers its status query only after its subscribers are declared (same session, in
    # order): once all four answer, the router routes the bridge's very first sample to each of them.
    wait_for(lambda: len(status_replies(client, keys, "recorder")) == 3, 60, what="three recorders")
    wait_for(lambda: status_replies(client, keys, "inference"), 60, what="inference up")
    bridge = services.start(
        "sensor_bridge", "--source", "bag", str(ex.path), "--topic-map", str(tm_file), "--speed", "5"
    )

    def all_written():
        reps = status_replies(client, keys, "recorder")
        return len(reps) == 3 and all(r["written"]["fused"] >= n and r["written"]["model"] >= n for r in reps)

    try:
        wait_for(all_written, 120, what=f"{n} samples and their odometry in every recording")
    except AssertionError as exc:  # what each recorder has, and what inference published and shed
        detail = [(r["written"], r.get("counters")) for r in status_replies(client, keys, "recorder")]
        raise AssertionError(f"{exc}: {detail}; inference: {status_replies(client, keys, 'inference')}") from None
    assert bridge.wait(30) == 0, services.log("sensor_bridge")
    assert "replaying" in services.log("sensor_bridge")

    # One recorder dies hard: its file has no footer but loses at most its open chunk.
    services.procs["rec_killed"].send_signal(signal.SIGKILL)
    services.procs["rec_killed"].wait(10)
    assert services.stop("rec_file") == 0 and services.stop("rec_dir") == 0
    assert "closed" in services.log("rec_file")

    # The recorded fused stream is the imported one, seq gaps and stamps included.
    rec = list(read_fused(str(tmp_path / "run.mcap")))
    assert [s.seq for s in rec] == [int(q) for q in expected.seq]
    assert [s.stamp for s in rec] == [int(t) for t in expected.stamp_ns]
    np.testing.assert_allclose(np.array([s.u() for s in rec]), expected.u, atol=1e-12)
    assert sum(s.label_valid for s in rec) == int(expected.valid.sum())

    # Corrected, wheel and EKF odometry for every sample, as nav_msgs/Odometry, read by mcap …
    with open(tmp_path / "run.mcap", "rb") as f:
        counts = {}
        for schema, ch, _msg in make_reader(f).iter_messages(topics=list(TOPICS.values())):
            assert schema.name == ODOMETRY_TYPE
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
    assert counts == {t: n for t in TOPICS.values()}
    # … and by rosbags (the folder recording).
    with AnyReader([tmp_path / "run_bag"]) as reader:
        conns = [c for c in reader.connections if c.topic == TOPICS["model"]]
        corrected = [reader.deserialize(raw, c.msgtype) for c, _t, raw in reader.messages(connections=conns)]
    assert len(corrected) == n
    last = corrected[-1]
    assert last.header.frame_id == "odom" and last.child_frame_id == "base_link"
    assert math.hypot(last.pose.pose.position.x, last.pose.pose.position.y) > 0.3  # the robot moved

    # TUM export of the finished and of the crashed recording.
    written = export.export(tmp_path / "run.mcap", tmp_path / "tum")
    assert written["odom_corrected.tum"] == n and written["vio.tum"] == int(expected.valid.sum())
    crashed = export.export(tmp_path / "killed.mcap", tmp_path / "tum_killed")
    assert n - 25 <= crashed["odom_corrected.tum"] <= n
    shutil.rmtree(tmp_path / "bag")

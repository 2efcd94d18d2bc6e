"""ROS 2 in and out: a ROS 2 peer written from rmw_zenoh's design (tests/ros2_peer.py) drives the
whole system through `odomlearn bridge --source ros2`, and reads our outputs as a ROS node would;
the same peer as a Humble node (TypeHashNotSupported) against `--ros-distro humble`, and the
zenoh-bridge-ros2dds layout, on in-process sessions."""

from __future__ import annotations

import re
import threading

import numpy as np
import pytest
import zenoh

from odomlearn.common.runtime import zconf
from odomlearn.common.runtime.client import alive_services
from odomlearn.common.wire.keys import ODOM_NAMES, Keys
from odomlearn.common.wire.messages import FusedSample, Odometry
from tests import ros2_peer
from tests.conftest import Collector, _free_port, wait_for

ODOM_HASH = "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
QOS = "::,10:,:,:,,"


def peer_config(endpoint: str) -> zenoh.Config:
    """A ROS 2 node's session: a peer connecting to the router (rmw_zenoh's default), no multicast."""
    return zconf.config("peer", connect=[endpoint])


@pytest.mark.integration
def test_ros2_peer_drives_the_system_and_reads_its_odometry(services, client, router):
    robot = services.robot
    keys = Keys(robot=robot)
    fused = Collector(client, keys.fused, FusedSample)
    corrected = Collector(client, keys.corrected, Odometry)
    # The robot's drive first (CPU-bound; the services' start would slow it down).
    messages, trace = ros2_peer.robot_messages(ros2_peer.jazzy(), 100.0)  # the player stops once done
    with zenoh.open(peer_config(router)) as session:
        peer = ros2_peer.DesignPeer(session)
        for topic, typ in ros2_peer.TOPIC_TYPES.items():
            peer.advertise(topic, typ)
        peer.echo(f"{robot}/odom/*", "nav_msgs/msg/Odometry")  # any type hash
        # No topic map: the bridge proposes one from the ROS graph and 2.5 s of its data.
        services.start("sensor_bridge", "--source", "ros2", "--propose-window", "2.5")
        services.start("trainer", "--publish-every", "5", "--warmup", "64")
        services.start("inference", "--ros2")
        wait_for(lambda: any("/NN/%/%/odomlearn_capture" in t for t in peer.graph()), 30, what="the bridge's capture")
        stop = threading.Event()
        # The first 30 s of the drive feed the proposal; the rest goes out once the bridge subscribes.
        first = [m for m in messages if m[0] < 30.0]
        rest = [(t - 30.0, topic, msg) for t, topic, msg in messages if t >= 30.0]
        ros2_peer.play(peer.publish, first, 12.0, stop)
        wait_for(lambda: any("/NN/%/%/odomlearn_bridge" in t for t in peer.graph()), 30, what="the bridge")
        player = threading.Thread(target=ros2_peer.play, args=(peer.publish, rest, 12.0, stop))
        player.start()
        try:
            wait_for(lambda: {"trainer", "inference"} <= alive_services(client, keys), 60, what="trainer, inference")
            wait_for(lambda: len(fused.all()) > 500, 60, what="fused samples")
            wait_for(lambda: any(not o.fallback for o in corrected.all()), 60, what="model odometry")
            wait_for(lambda: len(peer.got()) > len(ODOM_NAMES) * 300, 20, what="ROS 2 odometry at the peer")
            graph = peer.graph()
        finally:
            stop.set()
            player.join()
        got = peer.got()
        peer.close()
    assert services.stop("sensor_bridge") == 0  # its last line: what it received, fused and rejected
    last = services.log("sensor_bridge").strip().splitlines()[-1]
    assert "published" in last and "rejected" not in last and " 0 skipped" in last, last

    # The proposal from the graph found the topics, the mount and the joints' signs.
    log = services.log("sensor_bridge")
    assert "topic: /imu/data" in log and "rpy_deg: [180.0, 0.0, 90.0]" in log and "topic: /vio/odom" in log
    assert "- {name: left_wheel_joint, side: left, sign: 1}" in log
    assert "consistency checks passed" in log  # the import's checks, on the live stream

    # Fused samples from live ROS 2 topics: contiguous on the 25 Hz grid, the simulator's values.
    f = fused.all()
    assert len(f) > 500
    assert [s.seq for s in f] == list(range(f[0].seq, f[0].seq + len(f)))
    t = np.array([(s.stamp - ros2_peer.EPOCH_NS) / 40_000_000 for s in f])
    assert np.all(t == np.round(t))
    i = t.astype(int)
    u = np.array([s.u() for s in f])
    # Wheels at 50 Hz land on the grid: the simulator's 25 Hz values. The IMU: the mean of the 100 Hz
    # messages the peer sent in (t − 40 ms, t] (every second physics step), back in base_link.
    raw = trace.raw
    sent = np.arange(1, len(raw.t), 2)
    imu_ref = np.array(
        [
            np.hstack([raw.imu_acc, raw.imu_gyro])[
                sent[(raw.t[sent] > k * 0.04 - 0.04 + 1e-9) & (raw.t[sent] <= k * 0.04 + 1e-9)]
            ].mean(axis=0)
            for k in i
        ]
    )
    assert np.abs(u[:, :2] - trace.u[i, :2]).max() < 1e-9
    # (From the second sample: the bridge joined mid-stream, so the first interval is partly measured.)
    assert np.abs(u[1:, 2:] - imu_ref[1:]).max() < 1e-9
    assert sum(s.label_valid for s in f) > 0.9 * len(f)

    # The system ran on it: snapshots were trained and used.
    assert any(not o.fallback for o in corrected.all())

    # Our outputs as a ROS node sees them: every source on its rmw_zenoh key, 33-byte attachments with
    # a sequence from 1 and one GID per publisher, nav_msgs/Odometry in odom / base_link.
    by_key: dict[str, list] = {}
    for r in got:
        by_key.setdefault(r.key, []).append(r)
    assert set(by_key) == {
        f"0/{robot}/odom/{n}/nav_msgs::msg::dds_::Odometry_/{ODOM_HASH}" for n in ODOM_NAMES.values()
    }
    stamps = {s.stamp for s in f}
    for rs in by_key.values():
        assert [r.seq for r in rs] == list(range(1, len(rs) + 1))
        assert len({r.gid for r in rs}) == 1
        m = rs[-1].msg
        assert (m.header.frame_id, m.child_frame_id) == ("odom", "base_link")
        assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec in stamps
    assert by_key[f"0/{robot}/odom/ekf/nav_msgs::msg::dds_::Odometry_/{ODOM_HASH}"][-1].msg.pose.covariance[0] > 0
    assert peer.bad_attachments == 0

    # ... and on the graph (`ros2 node list`, `ros2 topic list -t`): node and endpoint tokens.
    z = r"[0-9a-f]+/\d+/\d+"
    assert any(re.fullmatch(rf"@ros2_lv/0/{z}/NN/%/%/odomlearn_inference", g) for g in graph)
    assert any(re.fullmatch(rf"@ros2_lv/0/{z}/NN/%/%/odomlearn_bridge", g) for g in graph)
    for name in ODOM_NAMES.values():
        pattern = (
            rf"@ros2_lv/0/{z}/MP/%/%/odomlearn_inference/%{robot}%odom%{name}/"
            rf"nav_msgs::msg::dds_::Odometry_/{ODOM_HASH}/{re.escape(QOS)}"
        )
        assert any(re.fullmatch(pattern, g) for g in graph), (name, graph)
    for topic, typ in ros2_peer.TOPIC_TYPES.items():
        mangled = topic.replace("/", "%")
        assert any(
            re.fullmatch(
                rf"@ros2_lv/0/{z}/MS/%/%/odomlearn_bridge/{mangled}/{ros2_peer.dds_name(typ)}/RIHS01_\w+/2::,5:,:,:,,",
                g,
            )
            for g in graph
        ), (topic, graph)
    codes = services.stop_all()
    assert all(c == 0 for c in codes.values()), codes


def direct_peers():
    """Two peer sessions connected to each other, no router: (the ROS side, ours)."""
    ep = f"tcp/127.0.0.1:{_free_port()}"
    ros = zenoh.open(zconf.config("peer", listen=[ep]))
    return ros, zenoh.open(peer_config(ep))


def design_topic_map():
    """The topic map of the peer's drivers (tests/ros2_peer.py)."""
    from odomlearn.common.io import bags

    return bags.parse_topic_map(
        {
            "imu": {"topic": "/imu/data", "rotation": {"rpy_deg": list(ros2_peer.IMU_RPY_DEG)}},
            "wheels": {
                "topic": "/joint_states",
                "type": "joint_state",
                "joints": [
                    {"name": "left_wheel_joint", "side": "left"},
                    {"name": "right_wheel_joint", "side": "right"},
                ],
            },
            "labels": {"topic": "/vio/odom"},
        }
    )


def test_humble_node_sees_and_receives_our_outputs_with_ros_distro_humble():
    """inference --ros2 --ros-distro humble: a Humble node (rmw_zenoh's humble branch) finds our
    publishers on the graph with TypeHashNotSupported and receives every source on the exact key its
    own subscription declares; a Jazzy node's exact subscription hears nothing of it."""
    from odomlearn.common.ros2.cli import Ros2Options
    from odomlearn.services.inference.node import build_parser

    args = build_parser().parse_args(["--ros2", "--ros-distro", "humble", "--robot", "jackal"])
    ros, ours = direct_peers()
    with ros, ours:
        humble = ros2_peer.DesignPeer(ros, distro="humble", node="humble_echo")
        jazzy = ros2_peer.DesignPeer(ros, node="jazzy_echo")
        for name in ODOM_NAMES.values():
            humble.echo(f"jackal/odom/{name}", "nav_msgs/msg/Odometry", exact=True)
            jazzy.echo(f"jackal/odom/{name}", "nav_msgs/msg/Odometry", exact=True)
        out = Ros2Options.from_args(args).outputs(ours, "jackal")
        probe = ours.declare_publisher(humble.key("/jackal/odom/fused", "nav_msgs/msg/Odometry"))
        wait_for(lambda: probe.matching_status.matching, 10, what="the Humble subscription, seen from our session")
        probe.undeclare()
        z = r"[0-9a-f]+/\d+/\d+"
        for name in ODOM_NAMES.values():
            pattern = (
                rf"@ros2_lv/0/{z}/MP/%/%/odomlearn_inference/%jackal%odom%{name}/"
                rf"nav_msgs::msg::dds_::Odometry_/TypeHashNotSupported/{re.escape(QOS)}"
            )
            wait_for(lambda p=pattern: any(re.fullmatch(p, g) for g in humble.graph()), 10, what=f"{name}'s token")
        from tests.test_ros2_rmw import odometry

        for i in range(1, 4):
            for src in ODOM_NAMES:
                out.publish(odometry(src, i))
        wait_for(lambda: len(humble.got()) >= 3 * len(ODOM_NAMES), 10, what="our odometry at the Humble node")
        got = humble.got()
        assert {r.key for r in got} == {
            f"0/jackal/odom/{n}/nav_msgs::msg::dds_::Odometry_/TypeHashNotSupported" for n in ODOM_NAMES.values()
        }
        assert humble.bad_attachments == 0 and all(r.msg.header.frame_id == "odom" for r in got)
        assert jazzy.got() == []  # rmw_zenoh subscriptions hear their own distribution only
        out.close()
        humble.close()
        jazzy.close()


def test_bridge_source_ros2_humble_receives_a_humble_node():
    """bridge --source ros2 --ros-distro humble: a Humble node's IMU, wheels and VIO (keys and tokens
    with TypeHashNotSupported) become fused samples; the bridge's subscriptions are on the graph with
    Humble's hash chunk."""
    from odomlearn.common.odometry.robot import default_robot
    from odomlearn.common.ros2 import cli as ros2cli
    from odomlearn.common.ros2.source import Ros2Source
    from odomlearn.services.sensor_bridge.node import build_parser

    layout = ros2cli.layout(build_parser().parse_args(["--source", "ros2", "--ros-distro", "humble"]))
    assert layout.distro == "humble"
    messages, _ = ros2_peer.robot_messages(ros2_peer.humble(), 6.0, seed=5)
    ros, ours = direct_peers()
    with ros, ours:
        peer = ros2_peer.DesignPeer(ros, distro="humble")
        keys = {t: peer.advertise(t, typ) for t, typ in ros2_peer.TOPIC_TYPES.items()}
        assert keys["/imu/data"] == "0/imu/data/sensor_msgs::msg::dds_::Imu_/TypeHashNotSupported"
        source = Ros2Source(ours, design_topic_map(), default_robot(), layout, check=False)
        pubs = [p for p, *_ in peer.pubs.values()]
        wait_for(lambda: all(p.matching_status.matching for p in pubs), 10, what="the bridge's subscriptions")
        for _, topic, msg in messages:
            peer.publish(topic, msg)
        counts = {r: sum(1 for m in messages if m[1] == t) for r, t in design_topic_map().topics().items()}
        rows: list = []
        wait_for(
            lambda: (
                rows.extend(source.poll(0.05))
                or all(source.counters.snapshot().get(f"{r}:accepted") == n for r, n in counts.items())
            ),
            20,
            what="every message",
        )
        rows += source.poll(0.05)
        z = r"[0-9a-f]+/\d+/\d+"
        graph = peer.graph()
        for topic, typ in ros2_peer.TOPIC_TYPES.items():
            pattern = (
                rf"@ros2_lv/0/{z}/MS/%/%/odomlearn_bridge/{topic.replace('/', '%')}/"
                rf"{ros2_peer.dds_name(typ)}/TypeHashNotSupported/2::,5:,:,:,,"
            )
            assert any(re.fullmatch(pattern, g) for g in graph), (topic, graph)
        assert not any("rejected" in k for k in source.counters.snapshot()), source.counters.snapshot()
        source.close()
        peer.close()
    assert len(rows) > 100  # 6 s at 25 Hz, less the fusion's window


def test_ros2dds_layout_same_fusion_as_a_bag():
    """zenoh-bridge-ros2dds keys (the topic under the bridge namespace, raw CDR, no attachment, no type
    in the key): Ros2Source gives the samples fuse() gives for the same messages decoded as a bag's."""
    from odomlearn.common.io.fusion import fuse
    from odomlearn.common.io.topic_map import MessageDecoder, streams_from_rows
    from odomlearn.common.odometry.robot import default_robot
    from odomlearn.common.ros2.node import Layout
    from odomlearn.common.ros2.source import Ros2Source

    ts = ros2_peer.jazzy()
    messages, _ = ros2_peer.robot_messages(ts, 12.0, seed=5)
    tm = design_topic_map()
    robot = default_robot()
    ep = f"tcp/127.0.0.1:{_free_port()}"
    with (
        zenoh.open(zconf.config("peer", listen=[ep])) as dds,
        zenoh.open(peer_config(ep)) as ours,
    ):
        source = Ros2Source(ours, tm, robot, Layout("ros2dds", namespace="/bot1"), check=False)
        # BLOCK: the test needs every message through (DROP may shed a burst on a loaded machine).
        pubs = {
            t: dds.declare_publisher(f"bot1{t}", congestion_control=zenoh.CongestionControl.BLOCK)
            for t in ros2_peer.TOPIC_TYPES
        }
        wait_for(lambda: all(p.matching_status.matching for p in pubs.values()), 10, what="routes")
        rows: list = []
        pubs["/imu/data"].put(b"\x00\x01\x00\x00garbage")  # malformed: rejected, counted, no crash
        for _, topic, msg in messages:
            pubs[topic].put(bytes(ts.serialize_cdr(msg, ros2_peer.TOPIC_TYPES[topic])))
        n_imu = sum(1 for m in messages if m[1] == "/imu/data")
        wait_for(
            lambda: rows.extend(source.poll(0.05)) or source.counters.snapshot().get("imu:accepted") == n_imu,
            20,
            what="every message",
        )
        rows += source.poll(0.05)
        counters = source.counters.snapshot()
        source.close()
    assert counters.get("imu:rejected:unknown_type") == 1
    # The same messages as a bag would decode and fuse them.
    dec = MessageDecoder(tm, robot, "sensor_msgs/msg/JointState", "nav_msgs/msg/Odometry")
    raw: dict = {k: ([], []) for k in ("imu", "wheels", "labels")}
    role = {v: k for k, v in tm.topics().items()}
    for _, topic, msg in messages:
        r = dec.decode(role[topic], msg, 0)
        raw[role[topic]][0].append(r[0])
        raw[role[topic]][1].append(r[1])
    ref = fuse(streams_from_rows(raw, True), tm.fusion_config())
    n = len(rows)
    assert [r[0] for r in rows] == list(ref.seq[:n]) and [r[1] for r in rows] == list(ref.stamp_ns[:n])
    np.testing.assert_allclose(np.array([r[2] for r in rows]), ref.u[:n], atol=1e-12)
    labels = np.array([r[3] if r[3] is not None else (np.nan,) * 3 for r in rows])
    np.testing.assert_allclose(labels[ref.valid[:n]], ref.label[:n][ref.valid[:n]], atol=1e-9)

"""rmw_zenoh's wire format, byte for byte against the documented layout (rmw_zenoh's docs/design.md):
data keys, liveliness tokens, QoS strings, the 33-byte attachment, CDR payloads, type hashes; and the
ROS 2 outputs on in-process peer sessions (no router)."""

from __future__ import annotations

import struct
import threading

import numpy as np
import pytest
import zenoh
import zenoh.ext

from odomlearn.common.ros2 import rmw
from odomlearn.common.ros2.msgs import ODOMETRY_TYPE, TF_TYPE, jazzy_typestore
from odomlearn.common.ros2.outputs import Ros2Outputs
from odomlearn.common.runtime import zconf
from odomlearn.common.wire.keys import ODOM_NAMES
from odomlearn.common.wire.messages import Odometry, Pose2D
from tests.conftest import _free_port, wait_for

# The type hashes of ROS 2 Jazzy's messages (rosbags computes the same).
HASHES = {
    "nav_msgs/msg/Odometry": "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "sensor_msgs/msg/Imu": "RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b",
    "sensor_msgs/msg/JointState": "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
}


@pytest.mark.parametrize("msgtype,expected", HASHES.items())
def test_type_hashes_are_the_documented_jazzy_ones(msgtype, expected):
    assert rmw.type_hash(msgtype) == expected


def test_data_key():
    assert (
        rmw.topic_key(0, "/jackal/odom/fused", "nav_msgs/msg/Odometry")
        == "0/jackal/odom/fused/nav_msgs::msg::dds_::Odometry_/"
        "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
    )
    assert rmw.topic_key(7, "/imu/data/", "sensor_msgs/msg/Imu", "TypeHashNotSupported") == (
        "7/imu/data/sensor_msgs::msg::dds_::Imu_/TypeHashNotSupported"
    )
    assert rmw.topic_key_any_hash(0, "/joint_states", "sensor_msgs/msg/JointState") == (
        "0/joint_states/sensor_msgs::msg::dds_::JointState_/*"
    )
    assert rmw.parse_topic_key("3/a/b/geometry_msgs::msg::dds_::PoseStamped_/RIHS01_x") == (
        3,
        "/a/b",
        "geometry_msgs/msg/PoseStamped",
        "RIHS01_x",
    )
    with pytest.raises(rmw.Ros2FormatError):
        rmw.parse_topic_key("0/a/not_a_type/h")
    assert rmw.ros2dds_key("/imu/data") == "imu/data" and rmw.ros2dds_key("/imu/data", "/bot1") == "bot1/imu/data"


def test_humble_writes_type_hash_not_supported_in_keys_and_tokens():
    """rmw_zenoh's humble branch: the hash chunk of data keys and of endpoint tokens is the literal
    TypeHashNotSupported; the token layout, QoS field and GID are those of Jazzy."""
    assert rmw.type_hash(ODOMETRY_TYPE, "humble") == "TypeHashNotSupported"
    assert rmw.topic_key(0, "/jackal/odom/fused", ODOMETRY_TYPE, distro="humble") == (
        "0/jackal/odom/fused/nav_msgs::msg::dds_::Odometry_/TypeHashNotSupported"
    )
    pub = rmw.Entity(
        0,
        ZID,
        0,
        1,
        "MP",
        "/",
        "/",
        "odomlearn_inference",
        "/jackal/odom/fused",
        ODOMETRY_TYPE,
        type_hash=rmw.type_hash(ODOMETRY_TYPE, "humble"),
        qos=rmw.Qos(depth=10),
    )
    assert pub.token() == (
        f"@ros2_lv/0/{ZID}/0/1/MP/%/%/odomlearn_inference/%jackal%odom%fused/nav_msgs::msg::dds_::Odometry_/"
        "TypeHashNotSupported/::,10:,:,:,,"
    )
    assert rmw.parse_token(pub.token()) == pub
    # Jazzy and every later distribution: the RIHS01 hash.
    for distro in ("jazzy", "kilted", "lyrical", "rolling"):
        assert rmw.type_hash(ODOMETRY_TYPE, distro) == HASHES[ODOMETRY_TYPE]
    with pytest.raises(rmw.Ros2FormatError):
        rmw.type_hash(ODOMETRY_TYPE, "noetic")
    with pytest.raises(rmw.Ros2FormatError):
        rmw.type_hash("not/a/type/at all", "humble")


def test_ros_distro_flag_env_and_default(monkeypatch):
    """--ros-distro, else ROS_DISTRO, else jazzy; inference's outputs, the bridge's layout and the
    launcher's service flags all carry it."""
    import argparse

    from odomlearn.common.ros2 import cli as ros2cli
    from odomlearn.services.inference.node import build_parser as inference_parser
    from odomlearn.services.sensor_bridge.node import build_parser as bridge_parser
    from odomlearn.tools import launcher

    monkeypatch.delenv("ROS_DISTRO", raising=False)
    args = inference_parser().parse_args(["--ros2"])
    assert ros2cli.Ros2Options.from_args(args).distro == "jazzy"
    monkeypatch.setenv("ROS_DISTRO", "humble")
    assert ros2cli.Ros2Options.from_args(args).distro == "humble"
    assert ros2cli.layout(bridge_parser().parse_args(["--source", "ros2"])).distro == "humble"
    args = inference_parser().parse_args(["--ros2", "--ros-distro", "kilted"])
    assert ros2cli.Ros2Options.from_args(args).distro == "kilted"
    monkeypatch.setenv("ROS_DISTRO", "noetic")  # a ROS 1 shell
    with pytest.raises(SystemExit, match="ROS_DISTRO='noetic'.*--ros-distro"):
        ros2cli.distro(argparse.Namespace(ros_distro=None))
    with pytest.raises(SystemExit):
        inference_parser().parse_args(["--ros2", "--ros-distro", "foxy"])
    up = launcher.build_parser("up").parse_args(["--ros-distro", "humble"])
    assert launcher.ros2_inference_args(up)[-2:] == ["--ros-distro", "humble"]
    assert launcher.ros2_distro_args(up) == ["--ros-distro", "humble"]
    assert launcher.ros2_distro_args(launcher.build_parser("demo").parse_args([])) == []


@pytest.mark.parametrize(
    "qos,text",
    [
        (rmw.Qos(), "::,:,:,:,,"),  # every field rmw_zenoh's default: all empty
        (rmw.Qos(depth=10), "::,10:,:,:,,"),  # the documented example: reliable, volatile, keep-last 10
        (rmw.Qos(reliability=2, depth=5), "2::,5:,:,:,,"),  # SensorDataQoS
        (rmw.Qos(durability=1, depth=1), ":1:,1:,:,:,,"),  # transient local (e.g. /tf_static)
        (rmw.Qos(history=2), "::2,:,:,:,,"),  # keep all
        (rmw.Qos(deadline=(1, 500), lifespan=(0, 7), liveliness=3, lease=(2, 0)), "::,:1,500:0,7:3,2,0"),
    ],
)
def test_qos_string(qos, text):
    assert qos.keyexpr() == text
    assert rmw.Qos.parse(text) == qos


@pytest.mark.parametrize("bad", ["4::,10:,:,:,,", ":4:,10:,:,:,,", "::,10:,:,:,", "::,x:,:,:,,", "::,10:,:,"])
def test_qos_strings_rmw_zenoh_rejects(bad):
    with pytest.raises(rmw.Ros2FormatError):
        rmw.Qos.parse(bad)


ZID = "8cc3f08e8c1804fd10e7228e10494997"


def test_node_and_publisher_tokens():
    node = rmw.Entity(0, ZID, 0, 0, "NN", "/", "/", "odomlearn_inference")
    assert node.token() == f"@ros2_lv/0/{ZID}/0/0/NN/%/%/odomlearn_inference"
    pub = rmw.Entity(
        0, ZID, 0, 1, "MP", "/", "/", "odomlearn_inference", "/jackal/odom/fused", ODOMETRY_TYPE, qos=rmw.Qos(depth=10)
    )
    assert pub.token() == (
        f"@ros2_lv/0/{ZID}/0/1/MP/%/%/odomlearn_inference/%jackal%odom%fused/nav_msgs::msg::dds_::Odometry_/"
        "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0/::,10:,:,:,,"
    )
    # A namespaced node in another domain, a subscription: every '/' inside a field becomes '%'.
    sub = rmw.Entity(
        42, ZID, 3, 9, "MS", "/", "/robot1", "driver", "/robot1/imu", "sensor_msgs/msg/Imu", qos=rmw.SENSOR_QOS
    )
    assert sub.token().startswith(
        f"@ros2_lv/42/{ZID}/3/9/MS/%/%robot1/driver/%robot1%imu/sensor_msgs::msg::dds_::Imu_/"
    )
    assert sub.token().endswith("/2::,5:,:,:,,")
    for e in (node, pub, sub):
        assert rmw.parse_token(e.token()) == rmw.Entity(
            **{**e.__dict__, "type_hash": rmw.parse_token(e.token()).type_hash}
        )
    assert sub.fqn == "/robot1/driver" and node.fqn == "/odomlearn_inference"


@pytest.mark.parametrize(
    "bad",
    [
        f"@ros2_lv/0/{ZID}/0/0/XX/%/%/n",  # unknown kind
        f"@ros2_lv/0/{ZID}/0/0/NN/%/%",  # too short
        f"@ros2_lv/0/{ZID}/0/1/MP/%/%/n/%t/std_msgs::msg::dds_::String_/h",  # no QoS
        f"@ros2_lv/0/{ZID}/0/1/MP/%/%/n/%t/std_msgs::msg::dds_::String_/h/4::,:,:,:,,",  # BEST_AVAILABLE
        f"@ros2_lv/x/{ZID}/0/0/NN/%/%/n",  # domain not a number
        "@other/0/z/0/0/NN/%/%/n",
    ],
)
def test_tokens_rmw_zenoh_would_reject(bad):
    with pytest.raises(rmw.Ros2FormatError):
        rmw.parse_token(bad)


def test_gid_is_xxh3_128_of_the_token_low_half_first():
    import xxhash

    e = rmw.Entity(0, ZID, 0, 1, "MP", "/", "/", "n", "/t", "std_msgs/msg/String", qos=rmw.Qos())
    h = xxhash.xxh3_128(e.token().encode()).intdigest()
    low, high = h & (2**64 - 1), h >> 64
    assert e.gid() == struct.pack("<QQ", low, high) and len(e.gid()) == 16


def test_attachment_bytes():
    gid = bytes(range(16))
    a = rmw.attachment(1, 1765570000041680000, gid)
    assert len(a) == 33
    assert a == (1).to_bytes(8, "little") + (1765570000041680000).to_bytes(8, "little") + b"\x10" + gid
    # The same bytes zenoh's own serializer makes of (int64, int64, 16-byte buffer), as rmw_zenoh does.
    assert a == zenoh.ext.z_serialize((zenoh.ext.Int64(1), zenoh.ext.Int64(1765570000041680000), gid)).to_bytes()
    p = rmw.parse_attachment(a)
    assert (p.seq, p.stamp_ns, p.gid) == (1, 1765570000041680000, gid)
    for bad in (None, a[:-1], a[:16] + b"\x0f" + a[17:], rmw.attachment(0, 5, gid)):
        with pytest.raises(rmw.Ros2FormatError):
            rmw.parse_attachment(bad)
    with pytest.raises(rmw.Ros2FormatError):
        rmw.attachment(1, 2, b"short")


def odometry(source: str, seq: int, cov: bool = False) -> Odometry:
    fused = source == "fused"
    return Odometry(
        robot="jackal",
        stream=1,
        seq=seq,
        stamp=1_765_570_000_000_000_000 + seq * 40_000_000,
        source=source,
        fallback=False,
        model_version=3 if source == "model" else -1,
        pose=Pose2D(x=1.5, y=-0.25, theta=0.5),
        delta=Pose2D(x=0.01, y=0.0, theta=0.004),
        covariance=[0.01, 0, 0, 0, 0.02, 0, 0, 0, 0.003] if cov else [1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-4],
        driven_by="learned" if fused else None,
        vio_age=2.0 if fused else None,
    )


@pytest.fixture
def peers():
    """Two peer sessions connected directly (no router)."""
    ep = f"tcp/127.0.0.1:{_free_port()}"
    with zenoh.open(zconf.config("peer", listen=[ep])) as a, zenoh.open(zconf.config("peer", connect=[ep])) as b:
        yield a, b


def test_outputs_on_the_graph_and_the_wire(peers):
    """Ros2Outputs (what inference runs with --ros2): one node, one MP token per ODOM_NAMES source and
    /tf, nav_msgs/Odometry CDR with the attachment on every sample, as a ROS subscriber reads it."""
    ours, ros = peers
    out = Ros2Outputs(ours, "jackal", domain=5, tf_source="model")
    got, lock = [], threading.Lock()

    def on(sample):
        with lock:
            got.append((str(sample.key_expr), sample.payload.to_bytes(), sample.attachment.to_bytes()))

    sub = ros.declare_subscriber("5/**", on)
    # Publish only once our session has learnt of that subscriber (else the first samples go nowhere).
    probe = ours.declare_publisher("5/probe")
    wait_for(lambda: probe.matching_status.matching, 10, what="the ROS subscriber, seen from our session")
    probe.undeclare()
    tokens = wait_for(
        lambda: (
            (t := [str(r.ok.key_expr) for r in ros.liveliness().get("@ros2_lv/5/**") if r.ok])
            and len(t) == len(ODOM_NAMES) + 2
            and t
        ),
        10,
        what="tokens",
    )
    zid = str(ours.zid())
    assert f"@ros2_lv/5/{zid}/{out.node.node_id}/{out.node.node_id}/NN/%/%/odomlearn_inference" in tokens
    for src, name in ODOM_NAMES.items():
        assert any(
            t.startswith(f"@ros2_lv/5/{zid}/{out.node.node_id}/")
            and t.endswith(
                f"/MP/%/%/odomlearn_inference/%jackal%odom%{name}/nav_msgs::msg::dds_::Odometry_/{HASHES[ODOMETRY_TYPE]}/::,10:,:,:,,"
            )
            for t in tokens
        ), (src, tokens)
    assert any("/%tf/tf2_msgs::msg::dds_::TFMessage_/" in t and t.endswith("/::,100:,:,:,,") for t in tokens)
    for i in range(1, 4):
        for src in ODOM_NAMES:
            out.publish(odometry(src, i, cov=src == "ekf"))
    wait_for(lambda: len(got) >= 3 * (len(ODOM_NAMES) + 1), 10, what="samples")
    ts = jazzy_typestore()
    seen: dict[str, list] = {}
    for key, payload, att in got:
        assert payload[:4] == b"\x00\x01\x00\x00"
        a = rmw.parse_attachment(att)
        seen.setdefault(key, []).append(a)
        if key.startswith("5/tf/"):
            tf = ts.deserialize_cdr(payload, TF_TYPE).transforms[0]
            assert (tf.header.frame_id, tf.child_frame_id) == ("odom", "base_link")
            assert tf.transform.translation.x == 1.5
            continue
        m = ts.deserialize_cdr(payload, ODOMETRY_TYPE)
        assert (m.header.frame_id, m.child_frame_id) == ("odom", "base_link")
        assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec in {odometry("wheel", i).stamp for i in (1, 2, 3)}
        assert m.pose.pose.position.x == 1.5 and m.pose.pose.orientation.z == pytest.approx(np.sin(0.25))
        assert m.twist.twist.linear.x == pytest.approx(0.01 / 0.04)
        if "/odom/ekf/" in key:
            assert m.pose.covariance[0] == 0.01 and m.pose.covariance[35] == 0.003
    expected = {rmw.topic_key(5, f"/jackal/odom/{n}", ODOMETRY_TYPE) for n in ODOM_NAMES.values()} | {
        rmw.topic_key(5, "/tf", TF_TYPE)
    }
    assert set(seen) == expected
    for atts in seen.values():  # per publisher: sequence from 1, one GID
        assert [a.seq for a in atts] == [1, 2, 3] and len({a.gid for a in atts}) == 1
    assert len({atts[0].gid for atts in seen.values()}) == len(seen)
    sub.undeclare()
    out.close()
    wait_for(lambda: not [r for r in ros.liveliness().get("@ros2_lv/5/**") if r.ok], 10, what="tokens gone")

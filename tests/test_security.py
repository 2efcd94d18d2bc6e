"""Network security: deploy/zenoh-router-secure.json5 (authentication, default-deny per role) and the
TLS / mutual-TLS configs, with the certificates and configs `odomlearn keygen --tls` makes.

One secure router serves every role check: what each account may publish, serve and see, and that
an account in the dictionary but in no role, or one with a wrong password, gets nothing."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID

from odomlearn.common.runtime import zconf
from odomlearn.common.runtime.client import replies
from tests.conftest import ROOT, _free_port, wait_for

pytestmark = pytest.mark.integration

R = "odomlearn/jackal"
ROLES = ("router", "sensor", "trainer", "inference", "metrics", "viewer", "ros2_viewer", "ros2_source", "stranger")
REFUSED_UNTIL_CLOSE: list = []  # entities the router refused: never undeclared (test_default_deny_...)


def client(endpoint: str, user: str | None, password: str | None, conf_file: str | None = None) -> zenoh.Session:
    conf = zconf.config("client", connect=[endpoint], file=conf_file, wait_for_router=False)
    conf.insert_json5("connect/timeout_ms", "1000")
    conf.insert_json5("connect/exit_on_failure", "true")
    if user:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return zenoh.open(conf)


class Got:
    def __init__(self) -> None:
        self.lock, self.items = threading.Lock(), []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def payloads(self, key: str) -> list[bytes]:
        with self.lock:
            return [p for k, p in self.items if k == key]


def barrier(*sessions: zenoh.Session) -> None:
    """Everything each session sent before is through the router: a liveliness query (allowed to every
    role) is answered only after the router has handled what came before it on the same link."""
    for s in sessions:
        list(s.liveliness().get(f"{R}/alive/streams/*", timeout=2.0))


@pytest.fixture(scope="module")
def secure_router(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("secure")
    creds = {r: f"{r}-secret" for r in ROLES}
    (tmp / "credentials").write_text("".join(f"{u}:{p}\n" for u, p in creds.items()))
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    conf = zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh-router-secure.json5"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5(
        "transport/auth/usrpwd",
        json.dumps({"user": "router", "password": creds["router"], "dictionary_file": str(tmp / "credentials")}),
    )
    with zenoh.open(conf):
        sessions = {r: client(endpoint, r, creds[r]) for r in ROLES if r != "router"}
        sessions["ros2_viewer_2"] = client(endpoint, "ros2_viewer", creds["ros2_viewer"])  # a second ROS node
        yield endpoint, sessions
        for s in sessions.values():
            s.close()


def test_a_wrong_password_is_refused(secure_router):
    endpoint, _ = secure_router
    with pytest.raises(zenoh.ZError):
        client(endpoint, "sensor", "guess").close()
    with pytest.raises(zenoh.ZError):
        client(endpoint, None, None).close()


def test_default_deny_with_one_allow_per_role(secure_router):
    _, s = secure_router
    seen = {r: Got() for r in ("trainer", "inference", "metrics", "viewer", "sensor")}
    subs = [s["viewer"].declare_subscriber(f"{R}/**", seen["viewer"])]
    # The bridge reads the fused odometry only (a replay waits for inference), nothing else of odom/.
    subs += [s["sensor"].declare_subscriber(f"{R}/odom/{src}", seen["sensor"]) for src in ("fused", "corrected")]
    subs += [s[r].declare_subscriber(f"{R}/sensors/fused", seen[r]) for r in ("trainer", "inference", "metrics")]
    subs += [s["inference"].declare_subscriber(f"{R}/model/weights", seen["inference"])]
    subs += [s["metrics"].declare_subscriber(f"{R}/odom/*", seen["metrics"])]
    serving = [
        s["trainer"].declare_queryable(f"{R}/model/weights", lambda q: q.reply(f"{R}/model/weights", b"trainer's")),
        s["stranger"].declare_queryable(f"{R}/model/weights", lambda q: q.reply(f"{R}/model/weights", b"stranger's")),
        s["trainer"].declare_queryable(f"{R}/status/trainer", lambda q: q.reply(f"{R}/status/trainer", b"ok")),
    ]
    tokens = [
        s["sensor"].liveliness().declare_token(f"{R}/alive/streams/1"),
        s["stranger"].liveliness().declare_token(f"{R}/alive/streams/2"),
        s["viewer"].liveliness().declare_token(f"{R}/alive/streams/3"),
    ]
    fused, weights, corrected = f"{R}/sensors/fused", f"{R}/model/weights", f"{R}/odom/corrected"
    fused_odom = f"{R}/odom/fused"
    # Wait until the allowed paths work (subscriptions propagated), then try everything else.
    wait_for(lambda: (s["sensor"].put(fused, b"probe"), seen["trainer"].payloads(fused))[1], 10, what="a first sample")
    puts = [
        ("sensor", fused, b"sensor"),
        ("viewer", fused, b"viewer"),  # the hijack: a viewer account feeding samples
        ("stranger", fused, b"stranger"),
        ("trainer", weights, b"trainer"),
        ("sensor", weights, b"sensor"),
        ("inference", weights, b"inference"),
        ("stranger", weights, b"stranger"),  # in the dictionary, in no role: it once loaded its v14000000
        ("inference", corrected, b"inference"),
        ("inference", fused_odom, b"inference"),
        ("viewer", corrected, b"viewer"),
        ("metrics", corrected, b"metrics"),
        ("sensor", corrected, b"sensor"),
    ]
    allowed = {("sensor", fused), ("trainer", weights), ("inference", corrected), ("inference", fused_odom)}
    pubs = {}  # the allowed ones as the services publish: declared publishers, which learn the matching
    # subscribers from the router (and send nothing without); every other one as a bare put, sent anyway
    for who, key, payload in puts:
        if (who, key) in allowed:
            pub = pubs.setdefault((who, key), s[who].declare_publisher(key))
            wait_for(lambda pub=pub: pub.matching_status.matching, 5, what=f"{who}'s publisher to see a subscriber")
            pub.put(payload)
        else:
            s[who].put(key, payload)
    barrier(*s.values())
    wait_for(lambda: b"inference" in seen["metrics"].payloads(corrected), 10, what="inference's odometry")
    wait_for(lambda: b"trainer" in seen["inference"].payloads(weights), 10, what="the trainer's weights")
    barrier(*s.values())

    def others(who: str, key: str) -> list[bytes]:  # a session's own puts reach its own subscribers locally
        return [p for p in seen[who].payloads(key) if p not in (who.encode(), b"probe")]

    assert others("trainer", fused) == [b"sensor"]  # not the viewer's, not the stranger's
    assert others("viewer", weights) == [b"trainer"]  # not the sensor's, inference's or the stranger's
    assert others("inference", weights) == [b"trainer"]
    assert others("metrics", corrected) == [b"inference"]  # not the viewer's
    assert others("viewer", corrected) == [b"inference"]  # not metrics' or the sensor's
    assert others("sensor", fused_odom) == [b"inference"] and others("sensor", corrected) == []
    # Weight queries: only the trainer's queryable answers; the stranger's is never even asked.
    answers = [r.ok.payload.to_bytes() for r in s["inference"].get(weights, timeout=2.0) if r.ok is not None]
    assert answers == [b"trainer's"]
    assert [r.ok.payload.to_bytes() for r in s["viewer"].get(f"{R}/status/*", timeout=2.0) if r.ok] == [b"ok"]
    # Inference serves the snapshot it runs to a resumed trainer's query, the bridge its status; the
    # stranger's queryable is still never asked.
    serving += [
        s["inference"].declare_queryable(weights, lambda q: q.reply(weights, b"inference's")),
        s["sensor"].declare_queryable(
            f"{R}/status/sensor_bridge", lambda q: q.reply(f"{R}/status/sensor_bridge", b"s")
        ),
    ]

    def asked(who: str, key: str) -> list[bytes]:  # every reply (a plain get keeps one per key: the latest)
        return sorted(sample.payload.to_bytes() for sample in replies(s[who], key, timeout=2.0))

    wait_for(lambda: asked("trainer", weights) == [b"inference's", b"trainer's"], 10, what="inference's snapshot")
    wait_for(lambda: asked("viewer", f"{R}/status/*") == [b"ok", b"s"], 10, what="the bridge's status")
    # Stream tokens: only the sensor's counts, whoever asks.
    for who in ("trainer", "inference", "metrics", "viewer"):
        got = {str(r.ok.key_expr) for r in s[who].liveliness().get(f"{R}/alive/streams/*", timeout=2.0) if r.ok}
        own = {f"{R}/alive/streams/3"} if who == "viewer" else set()  # its own token, seen locally only
        assert got - own == {f"{R}/alive/streams/1"}, who
    # A stranger sees nothing at all.
    assert not list(r for r in s["stranger"].get(f"{R}/status/*", timeout=1.0) if r.ok)
    # Only what the router accepted is undeclared: the stranger's queryable and the stranger's and the
    # viewer's tokens were refused at ingress, so the router never registered them, and undeclaring
    # them makes it log "Unknown id" / "Unknown token id=2" at ERROR (zenoh's words for an undeclaration
    # of something it does not hold; the red lines `make test` used to print). A dropped token
    # undeclares itself, so they are kept until their sessions close, which ends them silently.
    refused = [serving.pop(1), tokens.pop(2), tokens.pop(1)]
    REFUSED_UNTIL_CLOSE.extend(refused)
    for e in (*subs, *serving, *tokens, *pubs.values()):
        e.undeclare()


def test_ros2_roles_read_our_outputs_and_feed_the_bridge(secure_router):
    """ROS 2 nodes on the secured router: inference publishes its rmw_zenoh topics and tokens (what `up
    --secure` runs); a ros2_viewer receives /jackal/odom/fused and sees the graph but publishes
    nothing (its put and its MP token go nowhere); a ros2_source feeds the bridge (the sensor role)
    IMU and VIO topics but cannot put on odomlearn's outputs."""
    from odomlearn.common.ros2 import rmw
    from odomlearn.common.ros2.node import Ros2Node
    from odomlearn.common.ros2.outputs import Ros2Outputs
    from odomlearn.common.wire.keys import ODOM_NAMES
    from tests import ros2_peer
    from tests.test_ros2_rmw import odometry

    _, s = secure_router
    odom = rmw.topic_key(0, "/jackal/odom/fused", "nav_msgs/msg/Odometry")
    viewed, fed = Got(), Got()
    # The ROS side, written from rmw_zenoh's design: a viewer (ros2 topic echo) and a driver.
    viewer = ros2_peer.DesignPeer(s["ros2_viewer"], node="echo")
    viewer.echo("jackal/odom/fused", "nav_msgs/msg/Odometry", exact=True)
    subs = [s["ros2_viewer"].declare_subscriber(odom, viewed)]
    driver = ros2_peer.DesignPeer(s["ros2_source"], node="driver")
    imu = driver.advertise("/imu/data", "sensor_msgs/msg/Imu")
    vio = driver.advertise("/vio/odom", "nav_msgs/msg/Odometry")
    # Ours: inference's outputs and the bridge's subscriptions, by the services' own code.
    out = Ros2Outputs(s["inference"], "jackal")
    bridge = Ros2Node(s["sensor"], "odomlearn_bridge")
    for topic, typ in (("/imu/data", "sensor_msgs/msg/Imu"), ("/vio/odom", "nav_msgs/msg/Odometry")):
        bridge.subscription(topic, typ, fed)
    wait_for(lambda: (out.publish(odometry("fused", 1)), viewer.got())[1], 10, what="/jackal/odom/fused at the viewer")
    messages, _ = ros2_peer.robot_messages(driver.ts, 1.0)
    first = {t: m for _, t, m in reversed(messages)}
    wait_for(lambda: (driver.publish("/imu/data", first["/imu/data"]), fed.payloads(imu))[1], 10, what="IMU")
    wait_for(lambda: (driver.publish("/vio/odom", first["/vio/odom"]), fed.payloads(vio))[1], 10, what="VIO")
    assert viewer.bad_attachments == 0 and viewer.got()[0].msg.header.frame_id == "odom"
    # The viewer's and the driver's puts on /jackal/odom/fused, and every other output's, reach no one.
    s["ros2_viewer_2"].put(odom, b"viewer")
    for name in ODOM_NAMES.values():
        s["ros2_source"].put(rmw.topic_key(0, f"/jackal/odom/{name}", "nav_msgs/msg/Odometry"), b"source")
    s["ros2_source"].put(rmw.topic_key(0, "/tf", "tf2_msgs/msg/TFMessage"), b"source")
    n_imu = len(fed.payloads(imu))
    driver.publish("/imu/data", first["/imu/data"])  # after them on the same link: once it is through, so are they
    wait_for(lambda: len(fed.payloads(imu)) > n_imu, 5, what="the last IMU message")
    # Tokens: the viewer may declare its node and subscriptions, not a publisher; the driver its node
    # and publishers (DesignPeer declared NN and MP tokens above); inference its own.
    z, h = str(s["ros2_viewer"].zid()), viewer.type_hash("nav_msgs/msg/Odometry")
    endpoint = f"%jackal%odom%fused/nav_msgs::msg::dds_::Odometry_/{h}/::,10:,:,:,,"
    viewer_tokens = {  # DesignPeer declared the NN token
        "NN": f"@ros2_lv/0/{z}/0/0/NN/%/%/echo",
        "MS": f"@ros2_lv/0/{z}/0/1/MS/%/%/echo/{endpoint}",
        "MP": f"@ros2_lv/0/{z}/0/2/MP/%/%/echo/{endpoint}",
    }
    declared = {k: s["ros2_viewer"].liveliness().declare_token(viewer_tokens[k]) for k in ("MS", "MP")}

    def graph(who: str) -> set[str]:
        return {str(r.ok.key_expr) for r in s[who].liveliness().get("@ros2_lv/0/**", timeout=2.0) if r.ok}

    wait_for(lambda: viewer_tokens["MS"] in graph("sensor"), 10, what="the viewer's subscription on the graph")
    seen = graph("sensor")  # the bridge's view of the graph (its topic proposal reads it)
    assert viewer_tokens["NN"] in seen and viewer_tokens["MP"] not in seen
    zs = str(s["ros2_source"].zid())
    assert f"@ros2_lv/0/{zs}/0/0/NN/%/%/driver" in seen
    assert sorted(t.split("/")[9] for t in seen if t.startswith(f"@ros2_lv/0/{zs}/0/") and "/MP/" in t) == [
        "%imu%data",
        "%vio%odom",
    ]
    ours = graph("ros2_viewer_2")  # another ROS node's `ros2 topic list`: inference's publishers
    assert len([t for t in ours if "/MP/%/%/odomlearn_inference/%jackal%odom%" in t]) == len(ODOM_NAMES), ours
    assert any(t.endswith("/NN/%/%/odomlearn_bridge") for t in ours)
    assert viewer_tokens["MP"] not in ours
    graph("ros2_viewer")  # a barrier on the viewer's link: what the router forwarded to it is through
    assert viewed.payloads(odom) and b"viewer" not in viewed.payloads(odom)
    assert b"source" not in viewed.payloads(odom) and all(r.key == odom for r in viewer.got())
    assert len(fed.payloads(vio)) >= 1
    # Refused ones are kept until their session closes (see test_default_deny_...): the MP token.
    REFUSED_UNTIL_CLOSE.append(declared.pop("MP"))
    for t in declared.values():
        t.undeclare()
    for sub in subs:
        sub.undeclare()
    out.close()
    bridge.close()
    viewer.close()
    driver.close()


def test_up_secure_writes_passwords_for_the_ros2_roles_too(tmp_path):
    """`up --secure` without --credentials: one random password per role, the ROS 2 accounts included;
    a given dictionary may leave the ROS 2 accounts out."""
    from odomlearn.tools import launcher

    path, creds = launcher.run_credentials(str(tmp_path), None)
    assert set(creds) == {*launcher.ROLES, "ros2_viewer", "ros2_source"} and len(set(creds.values())) == len(creds)
    assert launcher.read_credentials(path) == creds and (Path(path).stat().st_mode & 0o077) == 0
    given = tmp_path / "given"
    given.write_text("".join(f"{r}:pw-{r}\n" for r in launcher.ROLES))
    assert set(launcher.run_credentials(str(tmp_path), str(given))[1]) == set(launcher.ROLES)


# -- TLS -----------------------------------------------------------------------------------------


@contextlib.contextmanager
def tls_router(d: Path, mtls: bool, log: Path):
    """A real router process on the generated config (`odomlearn router --config DIR/zenoh-router-*.json5`)."""
    endpoint = f"tls/localhost:{_free_port()}"
    conf = d / ("zenoh-router-mtls.json5" if mtls else "zenoh-router-tls.json5")
    with open(log, "w") as out:
        p = subprocess.Popen(
            [sys.executable, "-m", "odomlearn.tools.cli", "router", "--config", str(conf), "--listen", endpoint],
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        wait_for(lambda: "listening on" in log.read_text() or p.poll() is not None, 60, what="the TLS router")
        assert p.poll() is None, log.read_text()
        yield endpoint
    finally:
        p.terminate()
        p.wait(15)


def tls_client(endpoint: str, conf_file: Path, **tls: str | None) -> zenoh.Session:
    conf = zconf.config("client", connect=[endpoint], file=str(conf_file), wait_for_router=False)
    conf.insert_json5("connect/timeout_ms", "1000")
    for k, v in tls.items():  # what a misconfigured client lacks
        conf.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
    return zenoh.open(conf)


def roundtrip(a: zenoh.Session, b: zenoh.Session) -> None:
    got = Got()
    sub = b.declare_subscriber(f"{R}/sensors/fused", got)
    wait_for(lambda: (a.put(f"{R}/sensors/fused", b"x"), got.payloads(f"{R}/sensors/fused"))[1], 10, what="TLS data")
    sub.undeclare()


def test_keygen_tls_makes_v3_certificates_for_the_router_and_a_client(tls_dir):
    ca, server, client_ = (
        x509.load_pem_x509_certificate((tls_dir / f"{n}.pem").read_bytes()) for n in ("ca", "server", "client")
    )
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert server.issuer == ca.subject and client_.issuer == ca.subject and server.version == x509.Version.v3
    sans = server.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert sans.get_values_for_type(x509.DNSName) == ["localhost"]
    assert [str(a) for a in sans.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    eku = lambda c: list(c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value)  # noqa: E731
    assert eku(server) == [ExtendedKeyUsageOID.SERVER_AUTH] and eku(client_) == [ExtendedKeyUsageOID.CLIENT_AUTH]
    assert all((tls_dir / f"{n}.key").stat().st_mode & 0o077 == 0 for n in ("ca", "server", "client"))
    assert str(tls_dir) in (tls_dir / "zenoh-client-mtls.json5").read_text()
    again = subprocess.run(
        [sys.executable, "-m", "odomlearn.tools.cli", "keygen", "--tls", "-o", str(tls_dir)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert again.returncode == 2 and again.stderr.count("\n") == 1 and "--force" in again.stderr, again.stderr


@pytest.mark.parametrize("mtls", [False, True], ids=["tls", "mutual-tls"])
def test_tls_needs_the_ca_and_mutual_tls_a_client_certificate(tls_dir, tmp_path, mtls):
    conf = tls_dir / ("zenoh-client-mtls.json5" if mtls else "zenoh-client-tls.json5")
    with tls_router(tls_dir, mtls, tmp_path / "router.log") as endpoint:
        # Without a CA of its own, a client falls back to the public web roots, which never signed ours.
        with pytest.raises(zenoh.ZError):
            tls_client(endpoint, conf, root_ca_certificate=None).close()
        if mtls:
            with pytest.raises(zenoh.ZError):  # the CA but no client certificate
                tls_client(endpoint, conf, connect_certificate=None, connect_private_key=None).close()
            with pytest.raises(zenoh.ZError):  # the TLS-only client config: no certificate to show
                tls_client(endpoint, tls_dir / "zenoh-client-tls.json5").close()
        with tls_client(endpoint, conf) as a, tls_client(endpoint, conf) as b:
            roundtrip(a, b)

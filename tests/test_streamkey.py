"""The stream key (common/wire/streamkey.py): the key file, the MAC, and what an Inbox with a key does
with what a publisher with or without it sends; `odomlearn keygen --stream`; the router that will not
listen beyond loopback without authentication."""

from __future__ import annotations

import os
import stat

import pytest
import zenoh

from odomlearn.common.runtime import cli
from odomlearn.common.runtime.node import Counters, Inbox, Publisher, SequenceGuard
from odomlearn.common.wire import codec
from odomlearn.common.wire.messages import FusedSample
from odomlearn.common.wire.signing import KeyFileError
from odomlearn.common.wire.streamkey import KEY_FILE, TAG_BYTES, StreamKey, write_stream_key
from odomlearn.services.router import node as router
from odomlearn.tools import keygen
from tests.conftest import make_fused, wait_for

KEY = "odomlearn/jackal/sensors/fused"
ENC = zenoh.Encoding(codec.encoding_for(FusedSample))


def test_key_file_is_private_and_checked(tmp_path):
    path = write_stream_key(tmp_path / "k" / KEY_FILE)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    key = StreamKey.from_file(path)
    with pytest.raises(FileExistsError):
        write_stream_key(path)
    os.chmod(path, 0o644)
    with pytest.raises(KeyFileError, match="readable by others.*chmod 600"):
        StreamKey.from_file(path)
    bad = tmp_path / "bad.key"
    for text in ("zz" * 32, "ab" * 16, ""):
        bad.write_text(text)
        os.chmod(bad, 0o600)
        with pytest.raises(KeyFileError):
            StreamKey.from_file(bad)
    with pytest.raises(KeyFileError, match="No such file"):
        StreamKey.from_file(tmp_path / "missing.key")
    assert len(key.tag(KEY, b"x")) == TAG_BYTES


def test_the_tag_binds_key_expression_payload_and_secret():
    a, b = StreamKey.generate(), StreamKey.generate()
    payload = codec.encode(make_fused())
    tag = a.tag(KEY, payload)
    assert a.verify(KEY, payload, tag)
    assert not b.verify(KEY, payload, tag)  # another run's key
    assert not a.verify("odomlearn/husky/sensors/fused", payload, tag)  # replayed onto another robot's key
    assert not a.verify(KEY, payload + b"\x00", tag)  # one byte more
    assert not a.verify(KEY, payload, tag[:8])  # truncated
    assert not a.verify(KEY, payload, bytes(TAG_BYTES))


def test_an_inbox_with_the_key_takes_only_what_carries_its_mac(peer):
    """What a keyed publisher sends is accepted; a plain put (no attachment), a wrong tag, another run's
    key or a tag made for another key are rejected before decoding and before the order check: a forged
    seq + 10⁹ never moves the guard. A consumer without the key still reads the keyed stream."""
    key, other = StreamKey.generate(), StreamKey.generate()
    c = Counters()
    guard = SequenceGuard(c, "fused:")
    inbox = Inbox(FusedSample, c, "fused", robot="jackal", guard=guard, auth=key)
    keyless = Inbox(FusedSample, Counters(), "fused", robot="jackal")
    subs = [peer.declare_subscriber(KEY, inbox), peer.declare_subscriber(KEY, keyless)]
    pub = Publisher(peer, KEY, FusedSample, auth=key)
    pub.put(make_fused(seq=1, stamp=40_000_000))
    forged = codec.encode(make_fused(seq=10**9, stamp=10**9 * 40_000_000))
    peer.put(KEY, forged, encoding=ENC)
    peer.put(KEY, forged, encoding=ENC, attachment=bytes(TAG_BYTES))
    peer.put(KEY, forged, encoding=ENC, attachment=other.tag(KEY, forged))
    peer.put(KEY, forged, encoding=ENC, attachment=key.tag("odomlearn/husky/sensors/fused", forged))
    pub.put(make_fused(seq=2, stamp=80_000_000))
    want = {"fused:accepted": 2, "fused:rejected:no_mac": 1, "fused:rejected:bad_mac": 3}
    wait_for(lambda: c.snapshot() == want, 5, what=f"{want}")
    assert [m.seq for m in inbox.drain()] == [1, 2] and guard.seq == 2
    wait_for(lambda: keyless.counters.snapshot().get("fused:accepted") == 6, 5, what="everything, keyless")
    for e in subs:
        e.undeclare()
    pub.undeclare()


def test_keygen_stream_and_a_bad_key_in_one_line(tmp_path, capsys):
    assert keygen.main(["--stream", "-o", str(tmp_path)]) == 0
    path = tmp_path / KEY_FILE
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and f"--stream-key {path}" in capsys.readouterr().out
    assert keygen.main(["--stream", "-o", str(tmp_path)]) == 2  # never overwritten unasked
    assert "exists" in capsys.readouterr().err
    os.chmod(path, 0o640)
    p = cli.parser("x", "x")
    cli.add_stream_key(p)
    with pytest.raises(SystemExit) as exit_:
        cli.stream_key_from(p.parse_args(["--stream-key", str(path)]), "odomlearn x")
    err = capsys.readouterr().err.strip()
    assert exit_.value.code == 2 and len(err.splitlines()) == 1 and "chmod 600" in err, err


@pytest.mark.parametrize(
    ("endpoint", "local"),
    [
        ("tcp/127.0.0.1:7447", True),
        ("tcp/127.0.3.4:7447", True),
        ("tls/localhost:7447", True),
        ("tcp/[::1]:7447", True),
        ("unixsock-stream//tmp/z.sock", True),
        ("tcp/0.0.0.0:7447", False),
        ("tcp/[::]:7447", False),
        ("tcp/192.168.1.10:7447", False),
        ("tcp/robot.local:7447", False),
        ("udp/10.0.0.1:7447#iface=eth0", False),
    ],
)
def test_which_endpoints_are_loopback(endpoint, local):
    assert router.is_loopback(endpoint) is local


def test_the_router_refuses_to_listen_beyond_loopback_without_authentication(capsys, tmp_path):
    assert router.main(["--listen", "tcp/0.0.0.0:0"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "zenoh-router-secure.json5" in err and "--allow-unauthenticated" in err
    secure = zenoh.Config.from_file(str(router_config("zenoh-router-secure.json5")))
    assert not router.authenticates(secure)  # its dictionary is given at run time
    secure.insert_json5("transport/auth/usrpwd/dictionary_file", '"/run/odomlearn/credentials"')
    assert router.authenticates(secure)
    assert router.authenticates(zenoh.Config.from_file(str(router_config("zenoh-router-mtls.json5"))))
    assert not router.authenticates(zenoh.Config.from_file(str(router_config("zenoh-router-tls.json5"))))


def router_config(name: str):
    from odomlearn import deploy

    return deploy.path(name)

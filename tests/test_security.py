"""deploy/zenoh-router-secure.json5: authenticated clients, and a sensor that cannot push weights."""

from __future__ import annotations

import json

import pytest
import zenoh

from odomlearn.common.runtime import zconf
from tests.conftest import ROOT, _free_port, wait_for

pytestmark = pytest.mark.integration

KEYS = {
    "fused": "odomlearn/jackal/sensors/fused",
    "weights": "odomlearn/jackal/model/weights",
    "corrected": "odomlearn/jackal/odom/corrected",
}
QOS = dict(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.DATA)


def client(endpoint: str, user: str, password: str) -> zenoh.Session:
    conf = zconf.config("client", connect=[endpoint], wait_for_router=False)
    conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return zenoh.open(conf)


def test_acl_and_auth(tmp_path):
    creds = {
        "router": "r-secret",
        "sensor": "s-secret",
        "trainer": "t-secret",
        "inference": "i-secret",
        "viewer": "v-secret",
    }
    dictionary = tmp_path / "credentials"
    dictionary.write_text("".join(f"{u}:{p}\n" for u, p in creds.items()))
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    conf = zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh-router-secure.json5"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5(
        "transport/auth/usrpwd",
        json.dumps({"user": "router", "password": creds["router"], "dictionary_file": str(dictionary)}),
    )
    with zenoh.open(conf):
        with pytest.raises(zenoh.ZError):  # a wrong password is refused outright
            client(endpoint, "sensor", "guess").close()
        got: dict[str, list[bytes]] = {"fused": [], "weights": [], "corrected": []}
        # (a session's own puts reach its own subscribers locally, so the listener is a separate viewer)
        with (
            client(endpoint, "viewer", creds["viewer"]) as viewer,
            client(endpoint, "inference", creds["inference"]) as inf,
            client(endpoint, "sensor", creds["sensor"]) as sensor,
            client(endpoint, "trainer", creds["trainer"]) as trainer,
        ):
            for what in got:
                key = KEYS[what]
                viewer.declare_subscriber(key, lambda s, what=what: got[what].append(s.payload.to_bytes()))
            # Every put goes through a publisher that sees the viewer's subscriber: the router knows
            # it, so a put that does not arrive was refused by the router, not sent too early.
            pubs = {
                (name, what): session.declare_publisher(KEYS[what], **QOS)
                for name, session, what in (
                    ("sensor", sensor, "weights"),
                    ("sensor", sensor, "fused"),
                    ("trainer", trainer, "weights"),
                    ("inference", inf, "weights"),
                    ("inference", inf, "corrected"),
                )
            }
            wait_for(lambda: all(p.matching_status.matching for p in pubs.values()), 10, what="matched publishers")
            pubs["sensor", "weights"].put(b"forged by the sensor")
            pubs["inference", "weights"].put(b"forged by inference")
            pubs["trainer", "weights"].put(b"from the trainer")
            # Sentinels: each forger's next put, on a key it may use, with the same priority and
            # reliability. One session's puts are delivered in order, so once the sentinels are in,
            # a forged put that had passed the router would be in too.
            pubs["sensor", "fused"].put(b"sample")
            pubs["inference", "corrected"].put(b"inference sentinel")
            wait_for(
                lambda: got["fused"] and got["corrected"] and got["weights"], 10, what="the trainer's put and sentinels"
            )
    assert got["fused"] == [b"sample"]
    assert got["corrected"] == [b"inference sentinel"]
    assert got["weights"] == [b"from the trainer"]

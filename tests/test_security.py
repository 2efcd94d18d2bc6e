"""deploy/zenoh-router-secure.json5: authenticated clients, and a sensor that cannot push weights."""

from __future__ import annotations

import json
import time

import pytest
import zenoh

from odomlearn.common.runtime import zconf
from tests.conftest import ROOT, _free_port

pytestmark = pytest.mark.integration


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
        got: dict[str, list[bytes]] = {"fused": [], "weights": []}
        # (a session's own puts reach its own subscribers locally, so the listener is a separate viewer)
        with (
            client(endpoint, "viewer", creds["viewer"]) as viewer,
            client(endpoint, "inference", creds["inference"]) as inf,
            client(endpoint, "sensor", creds["sensor"]) as sensor,
            client(endpoint, "trainer", creds["trainer"]) as trainer,
        ):
            viewer.declare_subscriber(
                "odomlearn/jackal/sensors/fused", lambda s: got["fused"].append(s.payload.to_bytes())
            )
            viewer.declare_subscriber(
                "odomlearn/jackal/model/weights", lambda s: got["weights"].append(s.payload.to_bytes())
            )
            time.sleep(0.5)
            sensor.put("odomlearn/jackal/sensors/fused", b"sample")
            sensor.put("odomlearn/jackal/model/weights", b"forged by the sensor")
            trainer.put("odomlearn/jackal/model/weights", b"from the trainer")
            inf.put("odomlearn/jackal/model/weights", b"forged by inference")
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline and not (got["fused"] and got["weights"]):
                time.sleep(0.05)
            time.sleep(0.5)
    assert got["fused"] == [b"sample"]
    assert got["weights"] == [b"from the trainer"]

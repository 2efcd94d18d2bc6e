"""A service waiting for a router that is not there still stops cleanly on SIGTERM."""

import signal
import subprocess
import sys

import pytest

from tests.conftest import ROOT, _free_port, wait_for

pytestmark = pytest.mark.integration


@pytest.mark.parametrize("service", ["trainer", "inference", "metrics", "sensor_bridge"])
def test_sigterm_while_waiting_for_the_router(service, tmp_path):
    port = _free_port()  # nothing listens there
    log = open(tmp_path / "log", "w")  # noqa: SIM115 (the child process owns it)
    p = subprocess.Popen(
        [sys.executable, "-m", f"odomlearn.services.{service}", "--connect", f"tcp/127.0.0.1:{port}"],
        cwd=ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
    )

    # SIGTERM only once the service is up and waiting (a cold start imports torch for seconds)
    def waiting() -> bool:
        text = (tmp_path / "log").read_text()
        assert p.poll() is None, text  # it must not give up on its own
        return "connecting to the router" in text

    wait_for(waiting, 60, interval=0.1, what=f"{service} to wait for the router")
    p.send_signal(signal.SIGTERM)
    try:
        assert p.wait(10) == 0
    finally:
        p.kill()
    assert "stopped while waiting for the router" in (tmp_path / "log").read_text()

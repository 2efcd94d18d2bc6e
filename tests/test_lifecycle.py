"""A service waiting for a router that is not there still stops cleanly on SIGTERM."""

import signal
import subprocess
import sys

import pytest
from mcap.reader import make_reader

from tests.conftest import ROOT, _free_port, wait_for

pytestmark = pytest.mark.integration

# Every process that connects to a router as a client, with the arguments it needs to start.
CLIENTS = {
    "trainer": [],
    "inference": [],
    "metrics": [],
    "sensor_bridge": [],
    "recorder": ["-o", "{tmp}/rec.mcap"],
}


def test_sigterm_while_waiting_for_the_router(tmp_path):
    """All of them at once: their cold starts (imports, mostly disk reads here) overlap instead of
    adding up, and each is checked on its own."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"  # nothing listens there
    procs: dict[str, subprocess.Popen] = {}
    logs = {name: tmp_path / f"{name}.log" for name in CLIENTS}
    try:
        for name, extra in CLIENTS.items():
            with open(logs[name], "w") as log:  # the child keeps its own descriptor
                procs[name] = subprocess.Popen(
                    [sys.executable, "-m", f"odomlearn.services.{name}", "--connect", endpoint]
                    + [a.format(tmp=tmp_path) for a in extra],
                    cwd=ROOT,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                )

        # SIGTERM each one only once it is up and waiting (a cold start imports torch for seconds).
        def waiting(name: str) -> bool:
            text = logs[name].read_text()
            assert procs[name].poll() is None, f"{name} gave up on its own:\n{text}"
            return "connecting to the router" in text

        for name in CLIENTS:
            wait_for(lambda name=name: waiting(name), 60, interval=0.1, what=f"{name} to wait for the router")
        for p in procs.values():
            p.send_signal(signal.SIGTERM)
        failed = {}
        for name, p in procs.items():
            try:
                code = p.wait(10)
            except subprocess.TimeoutExpired:
                code = "still running 10 s after SIGTERM"
            text = logs[name].read_text()
            if code != 0 or "stopped while waiting for the router" not in text:
                failed[name] = f"exit {code}:\n{text[-2000:]}"
        assert not failed, failed
    finally:
        for p in procs.values():
            p.kill()
            p.wait()
    # The recorder still closed its file properly: a valid, empty recording.
    with open(tmp_path / "rec.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == 0

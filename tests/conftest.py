"""Fixtures: an in-process Zenoh router on a free loopback port and real service processes."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from odomlearn.common.runtime import zconf

ROOT = Path(__file__).resolve().parent.parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def router():
    """A router session inside the test process; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    with zenoh.open(zconf.config("router", listen=[endpoint])) as session:
        yield endpoint
    del session


def client_config(endpoint: str, wait_for_router: bool = False) -> zenoh.Config:
    """wait_for_router: the router is another process that may not listen yet."""
    return zconf.config("client", connect=[endpoint], wait_for_router=wait_for_router)


@pytest.fixture
def client(router):
    with zenoh.open(client_config(router)) as session:
        yield session


class Services:
    """Starts `python -m services.<name>` processes and stops them with SIGTERM at teardown."""

    def __init__(self, endpoint: str, log_dir: Path, robot: str) -> None:
        self.endpoint, self.log_dir, self.robot = endpoint, log_dir, robot
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, *args: str, module: str | None = None) -> subprocess.Popen:
        log = open(self.log_dir / f"{name}.log", "w")  # noqa: SIM115 (the child process owns it)
        cmd = [
            sys.executable,
            "-m",
            module or f"odomlearn.services.{name}",
            "--connect",
            self.endpoint,
            "--robot",
            self.robot,
            *args,
        ]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        p = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env)
        self.procs[name] = p
        return p

    def alive(self, name: str) -> bool:
        return self.procs[name].poll() is None

    def log(self, name: str) -> str:
        return (self.log_dir / f"{name}.log").read_text()

    def stop(self, name: str, timeout: float = 15.0) -> int:
        p = self.procs[name]
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
                msg = f"{name} did not stop on SIGTERM within {timeout} s:\n{self.log(name)[-3000:]}"
                raise AssertionError(msg) from None
        return p.returncode

    def stop_all(self) -> dict[str, int]:
        return {n: self.stop(n) for n in list(self.procs)[::-1]}


@pytest.fixture
def services(router, tmp_path, request):
    robot = "t" + str(abs(hash(request.node.name)) % 10**6)
    s = Services(router, tmp_path, robot)
    yield s
    for p in s.procs.values():
        if p.poll() is None:
            p.kill()
            p.wait()


def wait_for(pred, timeout: float, interval: float = 0.05, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")

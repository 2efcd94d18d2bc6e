"""Shared test helpers.

- Integration: an in-process Zenoh router on a free loopback port (`router`, `client`), real service
  processes (`services`), and what tests ask of them (`alive`, `status`, `start_core`, `Collector`).
- Unit: an in-process Zenoh *peer* session with no listener and no router (`peer`), for node classes
  driven directly, and small valid messages (`make_fused`, `make_odom`).
- `wait_for`: the one way a test waits (on a condition, never a bare sleep).
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import sysconfig
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import pytest
import zenoh

from odomlearn.common.runtime import zconf
from odomlearn.common.runtime.client import alive_services, query_status
from odomlearn.common.wire import codec, signing, streamkey
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import FusedSample, Message, Odometry, Pose2D, WeightSnapshot

ROOT = Path(__file__).resolve().parent.parent


def pytest_configure(config: pytest.Config) -> None:
    """One math thread per process, set before any test module imports torch or numpy (this file
    imports neither, so a test that needs no torch does not load it), which take it from the
    environment: in-process training and inference then run on one thread, as the services and
    `odomlearn eval` do by default. On this 2-core machine, shared with the services the tests start
    (one torch thread each) and with other jobs, torch's default of one thread per core makes
    in-process training spin and wait: two threads took 1.67 s per Adam step against 0.12 s for one,
    and under load test_online took 115 s with 2 threads and 7 s with 1. An explicit setting in the
    environment wins; the service processes inherit it."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, "1")


@pytest.fixture(scope="session", autouse=True)
def signing_keys(tmp_path_factory):
    """One trainer key pair for the session; every service process started by a test inherits it
    (ODOMLEARN_SIGNING_KEY for trainers, ODOMLEARN_TRUSTED_KEYS for inference)."""
    key, pub = signing.write_keypair(tmp_path_factory.mktemp("keys"))
    old = {k: os.environ.get(k) for k in (signing.ENV_SIGNING_KEY, signing.ENV_TRUSTED_KEYS)}
    os.environ[signing.ENV_SIGNING_KEY], os.environ[signing.ENV_TRUSTED_KEYS] = str(key), str(pub)
    yield signing.Signer.from_file(key)
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(scope="session")
def tls_dir(tmp_path_factory) -> Path:
    """What a user makes for TLS: `odomlearn keygen --tls` (a CA, the router's and a client's
    certificates, and the shipped TLS configs pointing at them)."""
    d = tmp_path_factory.mktemp("tls")
    cmd = [sys.executable, "-m", "odomlearn.tools.cli", "keygen", "--tls", "-o", str(d)]
    subprocess.run(cmd, check=True, timeout=60, stdout=subprocess.DEVNULL)
    return d


@pytest.fixture
def stream_key(tmp_path, monkeypatch) -> streamkey.StreamKey:
    """A run's stream key, as `odomlearn up` makes one: every service a test starts after this inherits
    it (ODOMLEARN_STREAM_KEY), so samples and odometry carry and need a MAC. Without this fixture the
    services run without one."""
    path = streamkey.write_stream_key(tmp_path / "keys" / streamkey.KEY_FILE)
    monkeypatch.setenv(streamkey.ENV_STREAM_KEY, str(path))
    return streamkey.StreamKey.from_file(path)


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
    """Starts `python -m odomlearn.services.<name>` processes and stops them with SIGTERM at teardown."""

    def __init__(self, endpoint: str, log_dir: Path, robot: str) -> None:
        self.endpoint, self.log_dir, self.robot = endpoint, log_dir, robot
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, *args: str, module: str | None = None) -> subprocess.Popen:
        if name == "inference" and module is None and "--max-lag" not in args:
            # These tests check which step each output took, not whether a shared CI machine keeps up: on
            # a loaded one samples wait past the default 0.5 s and take the late path (the kinematic
            # step, flagged), which has tests of its own (test_inference_node, test_launch's demo).
            args = (*args, "--max-lag", "60")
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


T = TypeVar("T")
M = TypeVar("M", bound=Message)


def wait_for(pred: Callable[[], T], timeout: float, interval: float = 0.05, what: str = "condition") -> T:
    """Polls pred() until it returns something truthy (and returns that), or fails the test."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


# ---------------------------------------------------------------------------------------------
# What integration tests ask of running services
# ---------------------------------------------------------------------------------------------


def alive(session: zenoh.Session, keys: Keys) -> set[str]:
    """The services whose liveliness token is declared now."""
    return alive_services(session, keys)


def status(session: zenoh.Session, keys: Keys, service: str) -> dict:
    """A service's status answer; fails the test if it does not answer."""
    st = query_status(session, keys, service)
    assert st is not None, f"{service} did not answer its status query"
    return st


def start_core(services: Services, trainer_args: tuple[str, ...] = ()) -> None:
    """Trainer (fast snapshots), inference and metrics (short window), as the integration tests run them."""
    services.start("trainer", "--publish-every", "5", "--warmup", "64", *trainer_args)
    services.start("inference")
    services.start("metrics", "--window", "30", "--segment-lengths", "0.5,1")


class Collector:
    """Subscribes to one key and keeps every message of one type, decoded (thread-safe)."""

    def __init__(self, session: zenoh.Session, key: str, cls: type[M]) -> None:
        self.cls, self.msgs, self.lock = cls, [], threading.Lock()
        self.sub = session.declare_subscriber(key, self)

    def __call__(self, sample: zenoh.Sample) -> None:
        msg = codec.decode(sample.payload.to_bytes(), str(sample.encoding), self.cls)
        with self.lock:
            self.msgs.append(msg)

    def all(self) -> list:
        with self.lock:
            return list(self.msgs)

    def undeclare(self) -> None:
        self.sub.undeclare()


# ---------------------------------------------------------------------------------------------
# Unit tests of node logic: a peer session without router or listener, and small valid messages
# ---------------------------------------------------------------------------------------------


@pytest.fixture
def peer():
    """An in-process peer session that listens nowhere and scouts nothing: its puts reach only its
    own subscribers, so node classes can be driven without a router or other processes."""
    with zenoh.open(zconf.config("peer", listen=[])) as session:
        yield session


def make_fused(**kw: Any) -> FusedSample:
    """A valid FusedSample (robot "jackal", stream 7, seq 3, a VIO label); keyword arguments override."""
    base: dict[str, Any] = dict(
        robot="jackal",
        stream=7,
        seq=3,
        stamp=120_000_000,
        v_l=0.2,
        v_r=0.25,
        ax=0.1,
        ay=-0.05,
        az=9.81,
        wx=0.001,
        wy=-0.002,
        wz=0.12,
        label=Pose2D(x=1.0, y=2.0, theta=0.5),
        label_valid=True,
    )
    base.update(kw)
    return FusedSample(**base)


def make_odom(**kw: Any) -> Odometry:
    """A valid Odometry (robot "jackal", source "model", seq 3); keyword arguments override. A fused
    one is dead-reckoned by the learned model 3 s after the last good VIO pose unless told otherwise."""
    base: dict[str, Any] = dict(
        robot="jackal",
        stream=7,
        seq=3,
        stamp=120_000_000,
        source="model",
        pose=Pose2D(x=0.0, y=0.0, theta=0.0),
        delta=Pose2D(x=0.0, y=0.0, theta=0.0),
        covariance=[1e-4, 0.0, 0.0, 0.0, 1e-4, 0.0, 0.0, 0.0, 1e-4],
    )
    if kw.get("source") == "fused":
        base.update(driven_by="learned", vio_age=3.0)
    base.update(kw)
    return Odometry(**base)


@dataclass(frozen=True)
class Installed:
    """odomlearn as `pip install .` (not editable) puts it into a venv."""

    wheel: Path
    build_log: str  # what building the wheel printed
    python: Path  # the venv's interpreter
    site: Path  # the venv's site-packages, which holds the wheel's odomlearn/

    @property
    def odomlearn(self) -> Path:
        return self.python.parent / "odomlearn"


@pytest.fixture(scope="session")
def installed(tmp_path_factory) -> Installed:
    """The package built as a wheel and installed, not editable, into a fresh venv outside the repository.

    The dependencies are not installed a second time (torch alone unpacks to 750 MB): a .pth file
    puts this environment's site-packages on the venv's path, after the venv's own. A .pth line only
    adds a directory (that directory's own .pth files are not run), so the editable install's import
    hook stays out and every odomlearn module and deploy file comes from the wheel. supervisord and
    supervisorctl are linked into the venv's bin/, where `pip install supervisor` would put them."""
    tmp = tmp_path_factory.mktemp("installed")
    # Built from a clean copy: setuptools reuses an in-tree build/ directory, whose stale files would be packed.
    src = tmp / "src"
    junk = (".git", ".venv", "build", "dist", "var", "runs", "*.egg-info", "__pycache__", ".*_cache")
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(*junk), symlinks=True)
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-w", str(tmp / "dist"), str(src)],
        capture_output=True,
        text=True,
    )
    assert build.returncode == 0, build.stdout + build.stderr
    wheel = next((tmp / "dist").glob("odomlearn-*.whl"))
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    site = Path(
        subprocess.run(
            [python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    )
    deps = dict.fromkeys([sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]])
    (site / "zz_odomlearn_dependencies.pth").write_text("".join(f"{d}\n" for d in deps))
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "--quiet", "--no-deps", "--no-index", wheel],
        check=True,
    )
    for tool in ("supervisord", "supervisorctl"):
        (venv / "bin" / tool).symlink_to(Path(sys.executable).parent / tool)
    return Installed(wheel, build.stdout + build.stderr, python, site)


class StreamTokens:
    """The liveliness token a bridge declares for its FusedSample stream (keys.stream_alive), on a
    test's session: services admit a stream only while its token exists and the previous stream's
    token is gone (common/runtime/node.SequenceGuard)."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.session, self.keys = session, keys
        self.tokens: dict[int, zenoh.LivelinessToken] = {}

    def only(self, stream: int) -> None:
        """This stream's publisher is alive, every other one has gone (a bridge restarted)."""
        for s in [s for s in self.tokens if s != stream]:
            self.tokens.pop(s).undeclare()
        self.add(stream)

    def add(self, stream: int) -> None:
        if stream not in self.tokens:
            self.tokens[stream] = self.session.liveliness().declare_token(self.keys.stream_alive(stream))

    def close(self) -> None:
        for t in self.tokens.values():
            t.undeclare()
        self.tokens.clear()


def signed(snap: WeightSnapshot) -> WeightSnapshot:
    """The snapshot signed with the session's trainer key (the one services and `trusted()` trust)."""
    from odomlearn.common.learning.snapshot import signed as sign

    return sign(snap, signing.Signer.from_file(os.environ[signing.ENV_SIGNING_KEY]))


def trusted() -> signing.TrustStore:
    """The session's trainer public key, as inference is configured with it."""
    return signing.TrustStore.from_env(os.environ[signing.ENV_TRUSTED_KEYS])

"""`odomlearn up` and `odomlearn demo`: router + four services under supervisor.

The launcher fills in deploy/supervisord.conf's variables, runs supervisord in the foreground,
waits (over Zenoh liveliness) until trainer, inference and metrics are up, then starts the
bridge. `demo` drives 30 simulated minutes accelerated, prints the final metrics table and stops
everything; `up` runs until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time

import zenoh

from odomlearn import deploy
from odomlearn.common.odometry.tables import format_table, verdict
from odomlearn.common.runtime import cli, zconf
from odomlearn.common.runtime.client import alive_services, query_status
from odomlearn.common.runtime.lifecycle import install_stop_handlers
from odomlearn.common.wire import codec
from odomlearn.common.wire.channels import RATE_HZ
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import MetricsReport

log = logging.getLogger("odomlearn.launcher")
CONF = deploy.path("supervisord.conf")
SERVICES = ("trainer", "inference", "metrics")


DEFAULT_PORT = 7447


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def router_port(requested: int | None) -> int:
    """The requested port, else 7447 (what the README's client snippet connects to) when it is free,
    else any free port."""
    if requested:
        return requested
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", DEFAULT_PORT))
            return DEFAULT_PORT
        except OSError:
            log.warning("port %d is taken: the router listens on a free port instead", DEFAULT_PORT)
    return free_port()


class Supervisor:
    """supervisord in the foreground as a child process, driven with supervisorctl."""

    def __init__(self, run_dir: str, env: dict[str, str]) -> None:
        self.run_dir, self.env = run_dir, env
        exe = shutil.which("supervisord", path=os.path.dirname(sys.executable)) or shutil.which("supervisord")
        if exe is None:
            raise SystemExit("supervisord not found: pip install 'odomlearn[full]' (make demo does this)")
        self.exe = exe
        self.proc = subprocess.Popen(
            [exe, "-c", CONF], env=env, cwd=run_dir, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT
        )

    def ctl(self, *args: str) -> str:
        ctl = os.path.join(os.path.dirname(self.exe), "supervisorctl")
        r = subprocess.run([ctl, "-c", CONF, *args], env=self.env, cwd=self.run_dir, capture_output=True, text=True)
        return r.stdout.strip()

    def stop(self, timeout: float = 60.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)  # supervisord stops programs in reverse priority
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        return self.proc.wait()


def wait_alive(session: zenoh.Session, keys: Keys, names, timeout: float, stop: threading.Event) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not stop.is_set():
        if set(names) <= alive_services(session, keys):
            return True
        stop.wait(0.3)
    return False


def build_parser(command: str) -> argparse.ArgumentParser:
    desc = __doc__.splitlines()[0]
    p = cli.parser(f"odomlearn {command}", desc)
    p.add_argument(
        "--run-dir", default=None, help="logs, checkpoint and supervisor socket (default: var/<command>-<time>)"
    )
    default_duration = 1800.0 if command == "demo" else None
    p.add_argument(
        "--duration",
        type=float,
        default=default_duration,
        help="seconds of simulated driving (demo: 1800; up: forever)",
    )
    p.add_argument("--speed", type=float, default=12.0 if command == "demo" else 1.0, help="playback speed factor")
    p.add_argument("--seed", type=int, default=1, help="simulator seed")
    p.add_argument("--profile", default="teleop", help="simulated drive profile")
    p.add_argument("--port", type=int, default=None, help="router port (default: 7447 if free, else a free one)")
    p.add_argument("--bridge-args", default="", help="extra arguments for the bridge")
    p.add_argument("--trainer-args", default="", help="extra arguments for the trainer")
    p.add_argument("--inference-args", default="", help="extra arguments for the inference service")
    p.add_argument("--metrics-args", default="", help="extra arguments for the metrics service")
    cli.add_robot_description(p)
    return p


def main(argv: list[str] | None = None, command: str = "up") -> int:
    args = cli.parse_args(build_parser(command), argv)
    robot = cli.robot_from(args)  # a wrong description stops here, in one line, not in four crash-looping services
    stop = install_stop_handlers()
    endpoint = f"tcp/127.0.0.1:{router_port(args.port)}"
    run_dir = os.path.abspath(args.run_dir or os.path.join("var", f"{command}-{time.strftime('%Y%m%d-%H%M%S')}"))
    os.makedirs(run_dir, exist_ok=True)
    bridge_args = f"--profile {args.profile} --seed {args.seed} --speed {args.speed}"
    if args.duration is not None:
        bridge_args += f" --duration {args.duration}"
    env = dict(
        os.environ,
        ODOMLEARN_RUN_DIR=run_dir,
        ODOMLEARN_PYTHON=sys.executable,
        ODOMLEARN_ENDPOINT=endpoint,
        ODOMLEARN_ROBOT=args.robot,
        # Absolute: the services run in the run directory. They read it as their --robot-description default.
        ODOMLEARN_ROBOT_DESCRIPTION=os.path.abspath(robot.path) if robot.path else args.robot_description,
        ODOMLEARN_BRIDGE_ARGS=f"{bridge_args} {args.bridge_args}",
        ODOMLEARN_TRAINER_ARGS=args.trainer_args,
        ODOMLEARN_INFERENCE_ARGS=args.inference_args,
        ODOMLEARN_METRICS_ARGS=args.metrics_args,
        ODOMLEARN_PREFIX=args.prefix,
    )
    log.info("run directory %s", run_dir)
    print(
        f"router on {endpoint}: follow the outputs with any Zenoh client in client mode, "
        f'connect/endpoints ["{endpoint}"], e.g. key {Keys(args.robot, args.prefix).corrected}',
        flush=True,
    )
    sup = Supervisor(run_dir, env)
    keys = zconf.keys_from(args)
    reports: list[MetricsReport] = []

    def on_report(sample: zenoh.Sample) -> None:
        try:
            reports.append(codec.decode(sample.payload.to_bytes(), str(sample.encoding), MetricsReport))
        except codec.DecodeError as exc:
            log.warning("bad metrics report: %s", exc)

    code = 0
    try:
        with zenoh.open(zconf.config("client", connect=[endpoint])) as session:
            sub = session.declare_subscriber(keys.metrics, on_report)
            if not wait_alive(session, keys, SERVICES, 120.0, stop):
                log.error("services did not come up; see logs in %s", run_dir)
                return 1
            log.info("trainer, inference and metrics are up: starting the bridge")
            sup.ctl("start", "bridge")
            if command == "up":
                while not stop.wait(0.5):
                    if sup.proc.poll() is not None:
                        log.error("supervisord exited")
                        return 1
            else:
                code = run_demo(session, keys, sup, reports, args, stop)
            sub.undeclare()
    finally:
        sup.stop()
        log.info("all stopped; logs in %s", run_dir)
    return code


def run_demo(session, keys: Keys, sup: Supervisor, reports: list[MetricsReport], args, stop) -> int:
    from tqdm import tqdm

    total = int(round(args.duration * RATE_HZ))  # the bridge publishes seq 0 … total − 1
    bar = tqdm(total=total, desc="samples scored", unit="sample", file=sys.stderr, mininterval=2.0)
    while not stop.wait(1.0):
        n = reports[-1].sources["wheel"].n_total if reports else 0
        bar.update(max(0, n - bar.n))
        # The bridge's liveliness token is a cheap in-process check; supervisorctl (a whole Python
        # process) is asked only once the token is gone, to tell "finished" from "restarting".
        if "sensor_bridge" not in alive_services(session, keys):
            state = sup.ctl("status", "bridge")
            if "EXITED" in state or "FATAL" in state:
                log.info("bridge finished: %s", state)
                break
    bar.close()
    final = final_report(session, keys, reports, total - 1, stop)
    if final is None:
        log.error("no metrics report arrived")
        return 1
    print()
    print(format_table(final))
    print(verdict(final))
    return 0


def final_report(
    session, keys: Keys, reports: list[MetricsReport], last_seq: int, stop, timeout: float = 60.0
) -> MetricsReport | None:
    """The first report made after the metrics service has ingested the last sample of every stream
    (fused, and each odometry source), so the table scores the whole drive."""
    deadline = time.monotonic() + timeout
    after = None
    while after is None and time.monotonic() < deadline and not stop.wait(0.5):
        st = query_status(session, keys, "metrics")
        if st and min(st["last_seq"].values()) >= last_seq:
            after = st["report_seq"]
    if after is None:
        log.warning(
            "metrics did not ingest every stream up to seq %d within %.0f s: the table is the last report",
            last_seq,
            timeout,
        )
        return reports[-1] if reports else None
    while time.monotonic() < deadline and not stop.wait(0.2):
        if reports and reports[-1].seq > after:
            break
    return reports[-1] if reports else None


if __name__ == "__main__":
    raise SystemExit(main())

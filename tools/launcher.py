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

from odomlearn.common.wire import codec
from odomlearn.common.runtime import zconf
from odomlearn.common.runtime.cli import parser as base_parser
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import MetricsReport
from odomlearn.common.runtime.node import alive_services, install_stop_handlers
from odomlearn.services.metrics.node import format_table

log = logging.getLogger("odomlearn.launcher")
CONF = deploy.path("supervisord.conf")
SERVICES = ("trainer", "inference", "metrics")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Supervisor:
    """supervisord in the foreground as a child process, driven with supervisorctl."""

    def __init__(self, run_dir: str, env: dict[str, str]) -> None:
        self.run_dir, self.env = run_dir, env
        exe = shutil.which("supervisord", path=os.path.dirname(sys.executable)) or shutil.which("supervisord")
        if exe is None:
            raise SystemExit("supervisord not found: pip install supervisor (make demo does this)")
        self.exe = exe
        self.proc = subprocess.Popen([exe, "-c", CONF], env=env, cwd=run_dir,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)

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
    p = base_parser(f"odomlearn {command}", desc)
    p.add_argument("--run-dir", default=None, help="logs, checkpoint and supervisor socket (default: var/<command>-<time>)")
    default_duration = 1800.0 if command == "demo" else None
    p.add_argument("--duration", type=float, default=default_duration,
                   help="seconds of simulated driving (demo: 1800; up: forever)")
    p.add_argument("--speed", type=float, default=12.0 if command == "demo" else 1.0, help="playback speed factor")
    p.add_argument("--seed", type=int, default=1, help="simulator seed")
    p.add_argument("--profile", default="teleop", help="simulated drive profile")
    p.add_argument("--port", type=int, default=None, help="router port (demo default: a free one; up: 7447)")
    p.add_argument("--bridge-args", default="", help="extra arguments for the bridge")
    p.add_argument("--trainer-args", default="", help="extra arguments for the trainer")
    p.add_argument("--inference-args", default="", help="extra arguments for the inference service")
    p.add_argument("--metrics-args", default="", help="extra arguments for the metrics service")
    return p


def main(argv: list[str] | None = None, command: str = "up") -> int:
    args = build_parser(command).parse_args(argv)
    zconf.setup_logging(args.log_level)
    stop = install_stop_handlers()
    port = args.port or (free_port() if command == "demo" else 7447)
    endpoint = f"tcp/127.0.0.1:{port}"
    run_dir = os.path.abspath(args.run_dir or os.path.join("var", f"{command}-{time.strftime('%Y%m%d-%H%M%S')}"))
    os.makedirs(run_dir, exist_ok=True)
    bridge_args = f"--profile {args.profile} --seed {args.seed} --speed {args.speed}"
    if args.duration is not None:
        bridge_args += f" --duration {args.duration}"
    env = dict(os.environ, ODOMLEARN_RUN_DIR=run_dir, ODOMLEARN_PYTHON=sys.executable,
               ODOMLEARN_ENDPOINT=endpoint, ODOMLEARN_ROBOT=args.robot,
               ODOMLEARN_BRIDGE_ARGS=f"{bridge_args} {args.bridge_args}",
               ODOMLEARN_TRAINER_ARGS=args.trainer_args, ODOMLEARN_INFERENCE_ARGS=args.inference_args,
               ODOMLEARN_METRICS_ARGS=args.metrics_args, ODOMLEARN_PREFIX=args.prefix)
    log.info("run directory %s, router %s", run_dir, endpoint)
    sup = Supervisor(run_dir, env)
    keys = zconf.keys_from(args)
    args.mode, args.connect, args.config = "client", [endpoint], None
    reports: list[MetricsReport] = []

    def on_report(sample: zenoh.Sample) -> None:
        try:
            reports.append(codec.decode(sample.payload.to_bytes(), str(sample.encoding), MetricsReport))
        except codec.DecodeError as exc:
            log.warning("bad metrics report: %s", exc)

    code = 0
    try:
        with zenoh.open(zconf.make_config(args)) as session:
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

    total = int(args.duration * 25)
    bar = tqdm(total=total, desc="samples scored", unit="sample", file=sys.stderr, mininterval=2.0)
    bridge_done_at = None
    last_n = -1
    while not stop.wait(1.0):
        n = reports[-1].sources["wheel"].n_total if reports else 0
        bar.update(max(0, n - bar.n))
        # The bridge's liveliness token is a cheap in-process check; supervisorctl (a whole Python
        # process) is asked only once the token is gone, to tell "finished" from "restarting".
        if bridge_done_at is None and "sensor_bridge" not in alive_services(session, keys):
            state = sup.ctl("status", "bridge")
            if "EXITED" in state or "FATAL" in state:
                bridge_done_at = time.monotonic()
                log.info("bridge finished: %s", state)
        if bridge_done_at is not None and (n == last_n or time.monotonic() - bridge_done_at > 30):
            break  # the pipeline has drained
        last_n = n
    bar.close()
    if not reports:
        log.error("no metrics report arrived")
        return 1
    final = reports[-1]
    print()
    print(format_table(final))
    print(verdict(final))
    return 0


def verdict(rep: MetricsReport) -> str:
    m, w, e = (rep.sources[s] for s in ("model", "wheel", "ekf"))
    lines = []
    for name, ref in (("raw wheel odometry", w), ("the EKF", e)):
        parts = []
        for label, a, b in (("SE_xy", m.se_xy, ref.se_xy), ("SE_θ", m.se_theta, ref.se_theta),
                            ("m-ATE_xy", m.mate_xy, ref.mate_xy), ("m-ATE_θ", m.mate_theta, ref.mate_theta)):
            if a is None or b is None or b == 0:
                parts.append(f"{label} n/a")
            else:
                parts.append(f"{label} {100 * (a - b) / b:+.1f}%")
        lines.append(f"corrected vs {name}: " + ", ".join(parts))
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())

"""`odomlearn up` and `odomlearn demo`: router + four services under supervisor.

The launcher fills in deploy/supervisord.conf's variables, runs supervisord in the foreground,
waits (over Zenoh liveliness) until trainer, inference and metrics are up, then starts the
bridge. `demo` drives 30 simulated minutes accelerated, prints the final metrics table and stops
everything; `up` runs until SIGINT/SIGTERM, says when a finite source has finished, and with
--exit-when-done stops then, after the last table. The programs run in the caller's directory (relative
paths in --bridge-args mean what they mean there); --record PATH adds the recorder.

Per run directory it makes what a safe default needs: an Ed25519 key pair (keys/trainer.key signs
the snapshots, keys/trainer.pub is the one key inference trusts) unless ODOMLEARN_SIGNING_KEY is
set, a stream key (keys/stream.key: every sample and odometry carries its MAC) unless
ODOMLEARN_STREAM_KEY is set, and with --secure a credential dictionary with a random password per role (router, sensor,
trainer, inference, metrics, viewer) for deploy/zenoh-router-secure.json5's default-deny policy.
While the programs run it watches them: one that ends FATAL in supervisor, or keeps crashing
(CRASH_LIMIT exits in CRASH_WINDOW s), is stopped and reported in one FATAL line with its last error.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import logging
import os
import re
import secrets
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import xmlrpc.client
from typing import Any, cast

import zenoh

from odomlearn import deploy
from odomlearn.common.odometry.tables import format_outages, format_table, verdict
from odomlearn.common.runtime import cli, zconf
from odomlearn.common.runtime.client import alive_services, query_status
from odomlearn.common.runtime.lifecycle import install_stop_handlers
from odomlearn.common.wire import codec, signing, streamkey
from odomlearn.common.wire.channels import RATE_HZ
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import MetricsReport
from odomlearn.tools import demo_plot

log = logging.getLogger("odomlearn.launcher")
CONF = deploy.path("supervisord.conf")
SERVICES = ("trainer", "inference", "metrics")
PROGRAMS = ("router", "trainer", "inference", "metrics", "bridge")
# Zenoh accounts of the secure config, and the account each program uses (the launcher: viewer).
ROLES = ("router", "sensor", "trainer", "inference", "metrics", "viewer")
# Accounts for ROS 2 nodes (rmw_zenoh) on the secure router: none of odomlearn's programs uses them; a
# new dictionary gets a password for each, a given one may leave them out (then no ROS node logs in).
ROS2_ROLES = ("ros2_viewer", "ros2_source")
PROGRAM_ROLE = {
    "router": "router",
    "trainer": "trainer",
    "inference": "inference",
    "metrics": "metrics",
    "bridge": "sensor",
}
CRASH_LIMIT, CRASH_WINDOW = 5, 120.0


DEFAULT_PORT = 7447
#: The demo's dark rooms (s of data: start:duration): VIO is lost twice in the last third of the drive,
#: when the model has learned, for 90 s and 60 s.
DEMO_OUTAGES = "1200:90,1560:60"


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


def run_keys(run_dir: str) -> dict[str, str]:
    """The signing environment of a run: the caller's ODOMLEARN_SIGNING_KEY/ODOMLEARN_TRUSTED_KEYS if
    set, else a key pair made once per run directory (RUN_DIR/keys)."""
    if os.environ.get(signing.ENV_SIGNING_KEY):
        key = os.environ[signing.ENV_SIGNING_KEY]
        trusted = os.environ.get(signing.ENV_TRUSTED_KEYS) or ""
        if not trusted:
            pub = os.path.join(os.path.dirname(key), signing.PUB_FILE)
            trusted = pub if os.path.exists(pub) else ""
        return {signing.ENV_SIGNING_KEY: key, signing.ENV_TRUSTED_KEYS: trusted}
    d = os.path.join(run_dir, "keys")
    key, pub = os.path.join(d, signing.KEY_FILE), os.path.join(d, signing.PUB_FILE)
    if not (os.path.exists(key) and os.path.exists(pub)):
        signing.write_keypair(d, overwrite=True)
        log.info("new snapshot signing key %s (trusted by inference: %s)", key, pub)
    return {signing.ENV_SIGNING_KEY: key, signing.ENV_TRUSTED_KEYS: pub}


def run_stream_key(run_dir: str) -> dict[str, str]:
    """The stream key of a run: the caller's ODOMLEARN_STREAM_KEY if set, else RUN_DIR/keys/stream.key
    (made once per run directory, mode 0600). Every program of the run gets it."""
    if os.environ.get(streamkey.ENV_STREAM_KEY):
        path = os.path.abspath(os.environ[streamkey.ENV_STREAM_KEY])
        try:  # a bad file stops here, in one line, not in five crash-looping programs
            streamkey.StreamKey.from_file(path)
        except signing.KeyFileError as exc:
            print(f"odomlearn: error: {exc} ({streamkey.ENV_STREAM_KEY})", file=sys.stderr)
            raise SystemExit(2) from None
        return {streamkey.ENV_STREAM_KEY: path}
    path = os.path.join(run_dir, "keys", streamkey.KEY_FILE)
    if not os.path.exists(path):
        streamkey.write_stream_key(path)
        log.info("new stream key %s (samples and odometry carry its MAC)", path)
    return {streamkey.ENV_STREAM_KEY: path}


def read_credentials(path: str) -> dict[str, str]:
    """A zenoh usrpwd dictionary file (one user:password per line)."""
    out = {}
    with open(path) as f:
        for line in f:
            line = line.strip()
            if line and not line.startswith("#") and ":" in line:
                user, _, pw = line.partition(":")
                out[user] = pw
    return out


def run_credentials(run_dir: str, path: str | None) -> tuple[str, dict[str, str]]:
    """(dictionary file, role → password): the given dictionary, or a new one with random passwords."""
    if path:
        creds = read_credentials(path)
        missing = [r for r in ROLES if r not in creds]
        if missing:
            cli.fail(f"{path} has no password for {', '.join(missing)}: one user:password line per role")
        return os.path.abspath(path), creds
    creds = {r: secrets.token_urlsafe(18) for r in (*ROLES, *ROS2_ROLES)}
    path = os.path.join(run_dir, "credentials")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write("".join(f"{u}:{p}\n" for u, p in creds.items()))
    return path, creds


def last_error(log_path: str, limit: int = 65536) -> str:
    """The line that says why a program died: its last FATAL line, else the exception line of its last
    traceback, else its last line."""
    try:
        with open(log_path, "rb") as f:
            f.seek(max(0, os.path.getsize(log_path) - limit))
            lines = [ln.rstrip() for ln in f.read().decode(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return "(no log)"
    for ln in reversed(lines):
        if "FATAL" in ln:
            return ln[ln.index("FATAL") :][:300]
    for i in range(len(lines) - 1, -1, -1):
        if lines[i].startswith("Traceback"):
            tail = [ln for ln in lines[i + 1 :] if ln and not ln.startswith(" ")]
            if tail:
                return tail[0][:300]
    return lines[-1][:300] if lines else "(empty log)"


class CrashWatch:
    """Follows the programs through supervisord's XML-RPC socket (cheap: no process per poll)."""

    def __init__(self, run_dir: str, limit: int = CRASH_LIMIT, window: float = CRASH_WINDOW) -> None:
        from supervisor.xmlrpc import SupervisorTransport  # type: ignore[import-untyped]

        self.run_dir, self.limit, self.window = run_dir, limit, window
        url = "unix://" + os.path.join(run_dir, "supervisor.sock")
        self.rpc = xmlrpc.client.ServerProxy("http://127.0.0.1", transport=SupervisorTransport(None, None, url))
        self.starts: dict[str, int] = {}
        self.restarts: dict[str, collections.deque[float]] = collections.defaultdict(collections.deque)
        self.fatal: dict[str, str] = {}

    def poll(self) -> None:
        try:
            infos = cast(list[dict[str, Any]], self.rpc.supervisor.getAllProcessInfo())
        except (OSError, xmlrpc.client.Error):
            return  # supervisord starting or stopping
        now = time.monotonic()
        for info in infos:
            name, state = info["name"], info["statename"]
            if name in self.fatal:
                continue
            if info["start"] and self.starts.get(name, info["start"]) != info["start"]:
                q = self.restarts[name]
                q.append(now)
                while q and q[0] < now - self.window:
                    q.popleft()
            self.starts[name] = info["start"]
            log_path = os.path.join(self.run_dir, f"{name}.log")
            if state == "FATAL":
                self._report(name, f"could not stay up ({info.get('spawnerr') or 'exited at start'})", log_path)
            elif state == "EXITED" and info["exitstatus"] not in (0,):
                self._report(name, f"exited with status {info['exitstatus']}", log_path)
            elif len(self.restarts[name]) >= self.limit:
                with contextlib.suppress(xmlrpc.client.Error):
                    self.rpc.supervisor.stopProcess(name, False)
                self._report(
                    name, f"crashed {len(self.restarts[name])} times in {self.window:.0f} s, stopped", log_path
                )

    def _report(self, name: str, what: str, log_path: str) -> None:
        reason = last_error(log_path)
        self.fatal[name] = f"{what}: {reason}"
        log.error("FATAL %s %s; last error: %s (log %s)", name, what, reason, log_path)


def supervisord_exe() -> str | None:
    return shutil.which("supervisord", path=os.path.dirname(sys.executable)) or shutil.which("supervisord")


FULL_INSTALL = (
    "install everything where `up` runs: pip install odomlearn (from a checkout: pip install .; docs/deploy.md)"
)


def check_full_install(command: str) -> None:
    """`up`/`demo` run the trainer (torch) under supervisord, neither of which the robot install has:
    say so in one line before anything starts."""
    import importlib.util

    missing = [
        name
        for name, found in (
            ("torch", importlib.util.find_spec("torch") is not None),
            ("supervisord", supervisord_exe() is not None),
        )
        if not found
    ]
    if missing:
        cli.fail(
            f"{command} runs the trainer under supervisord, and this install has no {' and no '.join(missing)} "
            "(the robot install, requirements/robot.txt: on the robot run the services one by one, e.g. "
            f"odomlearn inference --connect tcp/<router>:7447 --trusted-keys trainer.pub); {FULL_INSTALL}"
        )


class Supervisor:
    """supervisord in the foreground as a child process, driven with supervisorctl."""

    def __init__(self, run_dir: str, env: dict[str, str]) -> None:
        self.run_dir, self.env = run_dir, env
        exe = supervisord_exe()
        if exe is None:
            cli.fail(f"supervisord not found next to {sys.executable} or on PATH: {FULL_INSTALL}")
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


def wait_alive(
    session: zenoh.Session, keys: Keys, names, timeout: float, stop: threading.Event, watch: CrashWatch | None = None
) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not stop.is_set():
        if set(names) <= alive_services(session, keys):
            return True
        if watch is not None:
            watch.poll()
            if set(names) & set(watch.fatal):
                return False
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
    p.add_argument("--speed", type=float, default=8.0 if command == "demo" else 1.0, help="playback speed factor")
    p.add_argument("--seed", type=int, default=1, help="simulator seed")
    p.add_argument("--profile", default="teleop", help="simulated drive profile")
    p.add_argument("--port", type=int, default=None, help="router port (default: 7447 if free, else a free one)")
    p.add_argument(
        "--router-config",
        default=None,
        metavar="FILE",
        help="the router's zenoh JSON5 config (default: deploy/zenoh-router.json5; with --secure "
        "deploy/zenoh-router-secure.json5); a tls/ listen endpoint makes every program use TLS",
    )
    p.add_argument(
        "--secure",
        action="store_true",
        help="authenticated router with the default-deny access policy: every program logs in as its "
        "role (credentials from --credentials, else random ones written to RUN_DIR/credentials)",
    )
    p.add_argument("--credentials", metavar="FILE", default=None, help="--secure: the user:password dictionary")
    p.add_argument(
        "--vio-outages",
        default=DEMO_OUTAGES if command == "demo" else "",
        metavar="START:DURATION,...",
        help="simulated dark rooms: no VIO from START for DURATION seconds of data (demo: two, after the "
        "model has learned; '' for none)",
    )
    if command == "up":
        p.add_argument(
            "--exit-when-done",
            action="store_true",
            help="when the bridge's source has finished (a bag, a recording, --duration): print the last "
            "metrics table and stop everything, instead of running until Ctrl-C",
        )
    p.add_argument(
        "--record",
        metavar="PATH",
        default=None,
        help="also run the recorder (odomlearn record -o PATH, started before the bridge, closed at the end)",
    )
    p.add_argument("--record-args", default="", help="extra arguments for the recorder (odomlearn record --help)")
    p.add_argument(
        "--view",
        action="store_true",
        help="also run the live view (odomlearn view: rerun; native viewer with a display, else the web viewer, "
        "whose URL is printed), started before the bridge",
    )
    p.add_argument(
        "--view-args", default="", help='extra arguments for the view, e.g. "--save run.rrd" (odomlearn view --help)'
    )
    p.add_argument(
        "--bridge-args",
        default="",
        help='extra arguments for the bridge, e.g. "--source bag BAG --topic-map MAP" (relative paths in every '
        "--*-args are relative to this directory: the services run in it)",
    )
    p.add_argument("--trainer-args", default="", help="extra arguments for the trainer")
    p.add_argument("--inference-args", default="", help="extra arguments for the inference service")
    p.add_argument("--metrics-args", default="", help="extra arguments for the metrics service")
    g = p.add_argument_group("ROS 2 (rmw_zenoh)")
    g.add_argument(
        "--ros2",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="publish the odometry as ROS 2 topics /<robot>/odom/<name> (domain: env ROS_DOMAIN_ID)",
    )
    g.add_argument("--ros2-tf", action="store_true", help="also broadcast odom → base_link on /tf")
    from odomlearn.common.ros2.cli import add_distro_arg

    add_distro_arg(g)  # passed on to inference and to the bridge (its --source ros2)
    cli.add_robot_description(p)
    return p


def router_protocol(router_config: str) -> str:
    """tcp, or tls when the router config listens on a tls/ endpoint."""
    try:
        listen = zenoh.Config.from_file(router_config).get_json("listen/endpoints")
    except Exception as exc:
        cli.fail(f"router config {router_config}: {exc}")
    text = str(listen)
    return "tls" if "tls/" in text else "tcp"


def ros2_distro_args(args: argparse.Namespace) -> list[str]:
    """--ros-distro for the inference service and the bridge (its --source ros2) when given; without
    it they read ROS_DISTRO from the environment they inherit, as this process does."""
    return ["--ros-distro", args.ros_distro] if args.ros_distro else []


def ros2_inference_args(args: argparse.Namespace) -> list[str]:
    """The inference service's ROS 2 flags for `up`/`demo` (on unless --no-ros2)."""
    if not args.ros2:
        return ["--no-ros2"]
    return ["--ros2"] + (["--ros2-tf"] if args.ros2_tf else []) + ros2_distro_args(args)


def view_arguments(args: argparse.Namespace) -> str:
    """The view's flags for `up --view`/`demo --view`: free ports for its web viewer and data relay unless
    --view-args names them (a second run beside the first must not fail on 9090), and its address printed
    here, where the user is looking, rather than only in view.log."""
    from odomlearn.tools import view

    extra = shlex.split(args.view_args)
    web = view.DEFAULT_WEB_PORT if "--web-port" in extra else port_or_free(view.DEFAULT_WEB_PORT)
    grpc = view.DEFAULT_GRPC_PORT if "--grpc-port" in extra else port_or_free(view.DEFAULT_GRPC_PORT)
    out = ([] if "--web-port" in extra else ["--web-port", str(web)]) + (
        [] if "--grpc-port" in extra else ["--grpc-port", str(grpc)]
    )
    mode = view.viewer_mode(extra[extra.index("--viewer") + 1] if "--viewer" in extra[:-1] else "auto")
    if mode == "web" and "--web-port" not in extra and "--grpc-port" not in extra:
        print(f"live view: {view.web_url(web, grpc)}", flush=True)
    elif mode == "web":
        print("live view: its URL is in RUN_DIR/view.log", flush=True)
    return " ".join(shlex.quote(a) for a in out + extra)


def port_or_free(port: int) -> int:
    """port if nothing listens on it, else any free one."""
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
            return port
        except OSError:
            return free_port()


def new_run_dir(command: str) -> str:
    """var/<command>-<time>, and var/<command>-latest pointing at it (as ROS's ~/.ros/log/latest): the
    docs' `var/up-latest/credentials` names this run's file however many runs came before."""
    run_dir = os.path.abspath(os.path.join("var", f"{command}-{time.strftime('%Y%m%d-%H%M%S')}"))
    os.makedirs(run_dir, exist_ok=True)
    latest = os.path.join(os.path.dirname(run_dir), f"{command}-latest")
    with contextlib.suppress(OSError):
        tmp = f"{latest}.{os.getpid()}"
        os.symlink(os.path.basename(run_dir), tmp)
        os.replace(tmp, latest)
    return run_dir


def main(argv: list[str] | None = None, command: str = "up") -> int:
    args = cli.parse_args(build_parser(command), argv)
    check_full_install(command)
    robot = cli.robot_from(args)  # a wrong description stops here, in one line, not in four crash-looping services
    stop = install_stop_handlers()
    router_config = os.path.abspath(
        args.router_config or deploy.path("zenoh-router-secure.json5" if args.secure else "zenoh-router.json5")
    )
    client_config = os.path.abspath(args.config or deploy.path("zenoh-client.json5"))
    proto = router_protocol(router_config)
    host = "localhost" if proto == "tls" else "127.0.0.1"  # a TLS certificate names a host, not an address
    endpoint = f"{proto}/{host}:{router_port(args.port)}"
    if args.run_dir:
        run_dir = os.path.abspath(args.run_dir)
        os.makedirs(run_dir, exist_ok=True)
    else:
        run_dir = new_run_dir(command)
    args.run_dir_abs = run_dir
    auth: dict[str, str] = {f"ODOMLEARN_{k}_{r.upper()}": "" for r in ROLES for k in ("USER", "PASSWORD")}
    auth["ODOMLEARN_DICTIONARY"] = ""
    if args.secure:
        dictionary, creds = run_credentials(run_dir, args.credentials)
        for r in ROLES:
            auth[f"ODOMLEARN_USER_{r.upper()}"], auth[f"ODOMLEARN_PASSWORD_{r.upper()}"] = r, creds[r]
        auth["ODOMLEARN_DICTIONARY"] = dictionary
        # The launcher itself watches as the viewer (liveliness, status, metrics: read only).
        os.environ["ODOMLEARN_ZENOH_USER"], os.environ["ODOMLEARN_ZENOH_PASSWORD"] = "viewer", creds["viewer"]
        log.info("secure router (%s), credentials %s", router_config, dictionary)
        ros2 = [r for r in ROS2_ROLES if r in creds]
        if ros2:
            log.info(
                "ROS 2 nodes log in as %s (passwords in %s; docs/ros2.md, A secured router)",
                " or ".join(ros2),
                dictionary,
            )
    bridge_args = f"--profile {args.profile} --seed {args.seed} --speed {args.speed}"
    bridge_args += "".join(f" {a}" for a in ros2_distro_args(args))
    if args.duration is not None:
        bridge_args += f" --duration {args.duration}"
    for spec in filter(None, (v.strip() for v in args.vio_outages.split(","))):
        bridge_args += f" --vio-outage {spec}"
    record_args = ""
    if args.record:
        record_args = f"-o {shlex.quote(args.record)} {args.record_args}"
    view_args = ""
    if args.view:
        view_args = view_arguments(args)
    env = dict(
        os.environ,
        ODOMLEARN_RUN_DIR=run_dir,
        # The services run in the caller's directory, so relative paths in --*-args mean what they mean
        # on the command line (python -P keeps that directory off their import path).
        ODOMLEARN_WORK_DIR=os.getcwd(),
        ODOMLEARN_PYTHON=sys.executable,
        ODOMLEARN_ENDPOINT=endpoint,
        ODOMLEARN_ROBOT=args.robot,
        ODOMLEARN_ROBOT_DESCRIPTION=os.path.abspath(robot.path) if robot.path else args.robot_description,
        ODOMLEARN_BRIDGE_ARGS=f"{bridge_args} {args.bridge_args}",
        ODOMLEARN_TRAINER_ARGS=args.trainer_args,
        ODOMLEARN_INFERENCE_ARGS=" ".join(ros2_inference_args(args) + [args.inference_args]),
        ODOMLEARN_METRICS_ARGS=args.metrics_args,
        ODOMLEARN_RECORD="true" if args.record else "false",
        ODOMLEARN_RECORD_ARGS=record_args,
        ODOMLEARN_VIEW="true" if args.view else "false",
        ODOMLEARN_VIEW_ARGS=view_args,
        ODOMLEARN_PREFIX=args.prefix,
        ODOMLEARN_ROUTER_CONFIG=router_config,
        ODOMLEARN_CLIENT_CONFIG=client_config,
        **auth,
        **run_keys(run_dir),
        **run_stream_key(run_dir),
    )
    log.info("run directory %s", run_dir)
    print(
        f"router on {endpoint}: follow the outputs with any Zenoh client in client mode, "
        f'connect/endpoints ["{endpoint}"], e.g. key {Keys(args.robot, args.prefix).odom("fused")} '
        "(the one to drive on)",
        flush=True,
    )
    if args.ros2:
        from odomlearn.common.ros2.cli import check_robot_name, distro, domain_from_env
        from odomlearn.common.ros2.outputs import odom_topic

        check_robot_name(args.robot)
        print(
            f"ROS 2 (rmw_zenoh, {distro(args)}, ROS_DOMAIN_ID={domain_from_env()}): ros2 topic echo "
            f"{odom_topic(args.robot, 'fused')} (nodes connect to {endpoint}; docs/ros2.md)",
            flush=True,
        )
    sup = Supervisor(run_dir, env)
    watch = CrashWatch(run_dir)
    keys = zconf.keys_from(args)
    reports: list[MetricsReport] = []

    def on_report(sample: zenoh.Sample) -> None:
        try:
            reports.append(codec.decode(sample.payload.to_bytes(), str(sample.encoding), MetricsReport))
        except codec.DecodeError as exc:
            log.warning("bad metrics report: %s", exc)

    code = 0
    waiting = SERVICES + (("recorder",) if args.record else ()) + (("view",) if args.view else ())
    try:
        with zenoh.open(zconf.config("client", connect=[endpoint], file=args.config)) as session:
            sub = session.declare_subscriber(keys.metrics, on_report)
            # The demo's figure: VIO and every odometry, collected as they fly by.
            traj = demo_plot.Trajectories(session, keys) if command == "demo" else None
            if not wait_alive(session, keys, waiting, 120.0, stop, watch):
                if not stop.is_set():
                    log.error("services did not come up; see logs in %s", run_dir)
                    return 1
                return 0
            log.info("%s are up: starting the bridge", ", ".join(waiting[:-1]) + " and " + waiting[-1])
            sup.ctl("start", "bridge")
            if command == "up":
                code = run_up(session, keys, sup, reports, args, stop, watch)
            else:
                code = run_demo(session, keys, sup, reports, args, stop, watch, traj)
            sub.undeclare()
    finally:
        sup.stop()
        log.info("all stopped; logs in %s", run_dir)
        if args.record:
            log.info("recording %s", os.path.abspath(args.record))
    return code


def bridge_finished(session: zenoh.Session, keys: Keys, sup: Supervisor) -> str | None:
    """supervisor's line for the bridge once it has ended, else None. Its liveliness token is a cheap
    in-process check; supervisorctl (a whole Python process) is asked only once the token is gone, to
    tell "finished" from "restarting"."""
    if "sensor_bridge" in alive_services(session, keys):
        return None
    state = sup.ctl("status", "bridge")
    return state if ("EXITED" in state or "FATAL" in state) else None


def finished_line(run_dir: str) -> str:
    """What the bridge said about its source at the end ("source finished: N samples, ...")."""
    path = os.path.join(run_dir, "bridge.log")
    try:
        with open(path, errors="replace") as f:
            lines = [ln.strip() for ln in f if "source finished" in ln]
    except OSError:
        lines = []
    return lines[-1].split(": ", 1)[-1] if lines else "its source has ended"


def run_up(
    session, keys: Keys, sup: Supervisor, reports: list[MetricsReport], args, stop: threading.Event, watch: CrashWatch
) -> int:
    """Until SIGINT/SIGTERM; says when a finite source (a bag, a recording, --duration) has finished,
    and with --exit-when-done prints the last metrics table and stops."""
    finished = False
    while not stop.wait(1.0):
        watch.poll()
        if sup.proc.poll() is not None:
            log.error("supervisord exited")
            return 1
        if "bridge" in watch.fatal:  # a bridge that ended with an error: nothing more will flow
            return 1
        if finished or bridge_finished(session, keys, sup) is None:
            continue
        watch.poll()  # how it ended: an error (exit 2: a bad path, a bad map) is FATAL, not "finished"
        if "bridge" in watch.fatal:
            return 1
        finished = True
        what = finished_line(args.run_dir_abs)
        if not args.exit_when_done:
            print(
                f"the bridge has finished ({what}); the other services keep running: Ctrl-C to stop them "
                "(--exit-when-done stops by itself)",
                flush=True,
            )
            continue
        print(f"the bridge has finished ({what}): the last metrics table, then stopping", flush=True)
        final = settled_report(session, keys, reports, stop)
        if final is None:
            log.error("no metrics report arrived")
            return 1
        print(format_table(final))
        print(format_outages(final))
        st = query_status(session, keys, "inference")
        admitted = int((st or {}).get("samples", {}).get("admitted", 0))
        print(keep_up_line(st, admitted, args.speed, replay_pace(args.run_dir_abs)))
        return 0
    return 0


def settled_report(
    session, keys: Keys, reports: list[MetricsReport], stop: threading.Event, quiet: float = 3.0, timeout: float = 120.0
) -> MetricsReport | None:
    """The first metrics report made after what the metrics service has ingested of every stream stopped
    moving for `quiet` seconds: the bridge has ended, and what was still queued has drained."""
    deadline = time.monotonic() + timeout
    last, since, after = None, time.monotonic(), None
    while after is None and time.monotonic() < deadline and not stop.wait(0.5):
        st = query_status(session, keys, "metrics")
        if not st:
            continue
        if st["last_seq"] != last:
            last, since = st["last_seq"], time.monotonic()
        elif time.monotonic() - since >= quiet:
            after = st["report_seq"]
    if after is None:
        log.warning("the metrics service was still ingesting after %.0f s: the table is the last report", timeout)
    while after is not None and time.monotonic() < deadline and not stop.wait(0.2):
        if reports and reports[-1].seq > after:
            break
    return reports[-1] if reports else None


def run_demo(
    session, keys: Keys, sup: Supervisor, reports: list[MetricsReport], args, stop, watch=None, traj=None
) -> int:
    from tqdm import tqdm

    total = int(round(args.duration * RATE_HZ))  # the bridge publishes seq 0 … total − 1
    bar = tqdm(total=total, desc="samples scored", unit="sample", file=sys.stderr, mininterval=2.0)
    while not stop.wait(1.0):
        if watch is not None:
            watch.poll()
            if watch.fatal:
                bar.close()
                log.error("demo aborted: %s", "; ".join(f"{k} {v}" for k, v in watch.fatal.items()))
                return 1
        n = reports[-1].sources["wheel"].n_total if reports else 0
        bar.update(max(0, n - bar.n))
        state = bridge_finished(session, keys, sup)
        if state is not None:
            if watch is not None:
                watch.poll()
                if "bridge" in watch.fatal:
                    bar.close()
                    log.error("demo aborted: bridge %s", watch.fatal["bridge"])
                    return 1
            log.info("bridge finished: %s", state)
            break
    bar.close()
    final = final_report(session, keys, reports, total - 1, stop)
    if final is None:
        log.error("no metrics report arrived")
        return 1
    print()
    print(format_table(final))
    print(format_outages(final))
    print(verdict(final))
    print(ONE_DRIVE.format(seed=args.seed))
    print(keep_up_line(query_status(session, keys, "inference"), total, args.speed, replay_pace(args.run_dir_abs)))
    if traj is not None:
        traj.close()
        png = demo_plot.plot(
            traj,
            os.path.join(args.run_dir_abs, "trajectories.png"),
            f"odomlearn demo: {args.profile} seed {args.seed}, {args.duration / 60:g} min at {args.speed:g}×, "
            f"model v{final.model_version}; VIO outages shaded",
            min_outage_s=final.outage_min_s,
        )
        if png:
            print(f"trajectories: {png}")
    return 0


#: One drive ranks nothing: the lines above compare the methods on this seed's drive only.
ONE_DRIVE = (
    "(one drive, seed {seed}, is one sample: on other seeds the ranking changes; docs/model.md has seeds 1-5, "
    "or run it again with --seed N)"
)

REPLAY = re.compile(r"([\d.]+) s of data in ([\d.]+) s \(held back ([\d.]+) s waiting for inference\)")


def replay_pace(run_dir: str) -> tuple[float, float, float] | None:
    """(data seconds, wall seconds, seconds held back for inference) of the bridge's finished replay."""
    m = REPLAY.search(finished_line(run_dir))
    return None if m is None else (float(m.group(1)), float(m.group(2)), float(m.group(3)))


def keep_up_line(st: dict | None, total: int, speed: float, pace: tuple[float, float, float] | None = None) -> str:
    """One line: did the run keep up with the replay speed, and if not, what speed would. Two ways of
    falling behind: the replay waited for inference (the bridge's --max-lead: slower, nothing lost),
    or inference fell behind a source that does not wait (late samples, unpublished or shed)."""
    if st is None:
        return "inference did not answer its status query: whether it kept up is unknown"
    smp = st.get("samples", {})
    late, shed, integrated = int(smp.get("late", 0)), int(smp.get("shed", 0)), int(smp.get("integrated", 0))
    unpublished = int(smp.get("unpublished", 0))
    data_s, wall_s, held_s = pace if pace is not None else (0.0, 0.0, 0.0)
    held = held_s > 0.05 * max(wall_s, 1e-9)  # more than 5 % of the replay spent waiting
    if not late and not shed and not held:
        return f"inference kept up at {speed:g}×: every one of {integrated} samples was handled and published in time"
    lost = f", and {shed} were lost (an overflowing inbox: a gap in every odometry)" if shed else ""
    if held:
        ran = data_s / max(wall_s, 1e-9)
        fits = max(1, int(ran * 0.8))
        return (
            f"WARNING: this machine could not keep up at --speed {speed:g}: the replay waited {held_s:.0f} s of its "
            f"{wall_s:.0f} s for inference and ran at {ran:.1f}× on average; {late} samples came late and "
            f"{unpublished} estimates were not published{lost}; --speed {fits} would keep up as it is loaded now"
        )
    # What it managed at this speed, with a 20 % margin: the speed this machine sustains as loaded now.
    on_time = max(0.0, 1.0 - (late + shed) / max(total, 1))
    fits = max(1, int(speed * on_time * 0.8))
    return (
        f"WARNING: this machine could not keep up at --speed {speed:g}: {late} of {total} samples "
        f"({100 * late / max(total, 1):.1f} %) waited longer than --max-lag; each was still integrated with its "
        f"model prediction, but {unpublished} estimates were not published (a newer one was in hand){lost}; "
        f"--speed {fits} would keep up as it is loaded now"
    )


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

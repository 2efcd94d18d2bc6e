"""The supervisor launch: demo end to end, a bag replay under `up` as the docs run it (over mutual TLS),
and crash restart with checkpoint resume under `up`."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
import zenoh

from odomlearn.common.io.bags import import_bag, parse_topic_map
from odomlearn.common.io.fused import read_fused
from odomlearn.common.io.sources import sim_rows
from odomlearn.common.odometry.robot import default_robot
from odomlearn.common.runtime.client import query_status
from odomlearn.common.sim.example_bag import make_example_bag
from odomlearn.common.wire.keys import ODOM_NAMES, Keys
from odomlearn.tools import launcher
from tests.conftest import ROOT, Installed, _free_port, client_config, wait_for

pytestmark = pytest.mark.integration


def test_router_port_prefers_7447_then_any_free_port(monkeypatch):
    with socket.socket() as held:  # a port this test holds plays 7447 taken by someone else
        held.bind(("127.0.0.1", 0))
        taken = held.getsockname()[1]
        monkeypatch.setattr(launcher, "DEFAULT_PORT", taken)
        other = launcher.router_port(None)
        assert other != taken and other > 0
    free = _free_port()
    monkeypatch.setattr(launcher, "DEFAULT_PORT", free)
    assert launcher.router_port(None) == free  # free: the README's port
    assert launcher.router_port(5555) == 5555  # asked for: that one, taken or not


def test_demo_prints_the_table(tmp_path):
    # Its own port and robot name: on a shared machine another run may hold 7447 or talk to it.
    port, robot = _free_port(), f"demo{os.getpid()}"
    run_dir = tmp_path / "run"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "odomlearn.tools.cli",
            "demo",
            "--port",
            str(port),
            "--robot",
            robot,
            "--duration",
            "90",
            "--speed",
            "8",  # what make demo runs: at 15x a loaded machine shed most samples (the table then means nothing)
            "--profile",
            "teleop",
            "--seed",
            "1",
            "--run-dir",
            str(run_dir),
            "--trainer-args",
            "--publish-every 5 --warmup 64",
            # Every estimate published even on a loaded machine (a late one is otherwise not, while
            # a newer is in hand: tests/test_inference_node.py), so the table scores every pose.
            "--inference-args",
            "--max-lag 60",
            "--vio-outages",
            "50:20",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"router on tcp/127.0.0.1:{port}" in r.stdout  # the exact connect line for a Zenoh client
    rows = {
        m.group(1): m.groups()[1:]
        for m in re.finditer(
            rf"^({'|'.join(ODOM_NAMES.values())})\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+(\d+)\s+(\d+)$",
            r.stdout,
            re.M,
        )
    }
    assert set(rows) == set(ODOM_NAMES.values()), r.stdout  # a row per odometry source
    # The table is made once metrics has ingested the last sample of every stream (the launcher says
    # so otherwise). The odometries come from the same inference steps: the same poses are scored for
    # each, and nearly every labelled one (the same drive, simulated here).
    diagnostics = (
        r.stdout
        + r.stderr[-3000:]
        + "".join(  # the services' last lines hold their counters
            f"\n--- {name}.log\n" + (run_dir / f"{name}.log").read_text()[-1500:] for name in ("inference", "metrics")
        )
    )
    assert "did not ingest every stream" not in r.stderr, diagnostics
    labelled = sum(label is not None for _t, _u, label in sim_rows("teleop", 1, 90.0, vio_outages=((50.0, 20.0),)))
    scored = {int(row[-1]) for row in rows.values()}
    assert len(scored) == 1 and 0.9 * labelled < scored.pop() <= labelled, diagnostics
    assert "corrected vs raw wheel odometry" in r.stdout
    # The dark room: one outage line with every source's error at its end, and the figure.
    line = re.search(r"^  outage 1: +(\d+\.\d) s, .* fused ([\d.]+)/([\d.]+), ekf .* wheel .*$", r.stdout, re.M)
    assert line and abs(float(line.group(1)) - 20.0) < 1.0, r.stdout
    png = re.search(r"^trajectories: (.+\.png)$", r.stdout, re.M)
    assert (
        png
        and (run_dir / "trajectories.png").stat().st_size > 10_000
        and png.group(1) == str(run_dir / "trajectories.png")
    )
    log = (run_dir / "supervisord.log").read_text()
    # Router started first and stopped last; every program stopped cleanly on SIGTERM.
    started = re.findall(r"success: (\w+) entered RUNNING", log)
    stopped = re.findall(r"stopped: (\w+) \(exit status (\d+)\)", log)
    assert started[0] == "router", log
    assert stopped[-1] == ("router", "0") and all(code == "0" for _, code in stopped), log
    # Every program ran with the run's stream key (made by the launcher, mode 0600); no MAC failed.
    key = run_dir / "keys" / "stream.key"
    assert stat.S_IMODE(key.stat().st_mode) == 0o600
    for name in ("bridge", "trainer", "inference", "metrics"):
        text = (run_dir / f"{name}.log").read_text()
        assert f"stream key {key}" in text and "_mac=" not in text, (name, text[-2000:])


def test_up_replays_a_bag_named_relative_to_the_caller_records_it_and_exits_when_done(tmp_path, tls_dir):
    """The docs' bag replay as written: --bridge-args with paths relative to where `up` runs (the
    services run there too), the recorder with the services (--record), and --exit-when-done: it says
    the bridge has finished, prints the last table and stops everything. Over mutual TLS, with the
    certificates and configs `odomlearn keygen --tls` wrote (as docs/deploy.md runs it)."""
    ex = make_example_bag(tmp_path / "example_bag", "mcap", 16.0, seed=4)
    (tmp_path / "topic_map.yaml").write_text(yaml.safe_dump(ex.topic_map))
    n = len(import_bag(ex.path, parse_topic_map(ex.topic_map), default_robot())[0])
    port, robot = _free_port(), f"bag{os.getpid()}"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "odomlearn.tools.cli",
            "up",
            "--port",
            str(port),
            "--robot",
            robot,
            "--speed",
            "4",
            "--no-ros2",
            "--record",
            "run.mcap",
            "--exit-when-done",
            "--router-config",
            str(tls_dir / "zenoh-router-mtls.json5"),
            "--config",
            str(tls_dir / "zenoh-client-mtls.json5"),
            "--trainer-args",
            "--publish-every 5 --warmup 64",
            "--bridge-args",
            f"--source bag {os.path.relpath(ex.path, tmp_path)} --topic-map topic_map.yaml",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=240,
    )
    run_dir = (tmp_path / "var" / "up-latest").resolve()
    diagnostics = (
        r.stdout
        + r.stderr[-3000:]
        + "".join(
            f"\n--- {name}.log\n" + (run_dir / f"{name}.log").read_text()[-1500:]
            for name in ("bridge", "recorder")
            if (run_dir / f"{name}.log").exists()
        )
    )
    assert r.returncode == 0, diagnostics
    assert f"router on tls/localhost:{port}" in r.stdout, diagnostics
    assert f"the bridge has finished (source finished: {n} samples" in r.stdout, diagnostics
    assert re.search(r"^corrected\s+[\d.]+\s+[\d.]+\s+[\d.]+\s+[\d.]+\s+\d+\s+\d+$", r.stdout, re.M), diagnostics
    assert run_dir.parent == tmp_path / "var" and (run_dir / "bridge.log").exists()  # var/up-latest: this run
    recorded = [s.seq for s in read_fused(str(tmp_path / "run.mcap"))]  # closed by the stop: it has a summary
    assert len(recorded) == n, diagnostics


def test_up_restarts_a_killed_trainer_which_resumes(tmp_path, installed: Installed):
    """Runs the package as `pip install .` installs it (not editable), from outside the repository, with
    a robot description given as a relative path (the services run in the run directory). The router
    is the secure one (every program logs in as its role, default-deny policy), and the run directory
    starts with a garbage checkpoint: moved aside with one log line, training starts fresh."""
    port = _free_port()
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "trainer.ckpt").write_bytes(b"PK\x03\x04 not a zip at all")
    roles = ("router", "sensor", "trainer", "inference", "metrics", "viewer")
    (tmp_path / "credentials").write_text("".join(f"{r}:{r}-pw-{port}\n" for r in roles))
    robot = "launch"
    installed_robots = installed.site / "odomlearn" / "deploy" / "robots"
    description = (installed_robots / "jackal.yaml").read_text().replace("name: jackal", "name: launchbot")
    description = description.replace("ekf: jackal.ekf.json", f"ekf: {installed_robots / 'jackal.ekf.json'}")
    (tmp_path / "launchbot.yaml").write_text(description)
    up = subprocess.Popen(
        [
            installed.odomlearn,
            "up",
            "--port",
            str(port),
            "--robot",
            robot,
            "--robot-description",
            "launchbot.yaml",
            "--run-dir",
            str(run_dir),
            "--speed",
            "10",
            "--duration",
            "1800",  # a margin: the drive must outlast a restart that takes 30 s on a loaded machine
            "--trainer-args",
            "--publish-every 5 --warmup 64 --checkpoint-every 0.5",
            "--secure",
            "--credentials",
            str(tmp_path / "credentials"),
        ],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.STDOUT,
    )
    keys = Keys(robot=robot)
    try:
        viewer = client_config(f"tcp/127.0.0.1:{port}", wait_for_router=True)
        viewer.insert_json5("transport/auth/usrpwd", json.dumps({"user": "viewer", "password": f"viewer-pw-{port}"}))
        with zenoh.open(viewer) as s:
            before = wait_for(
                lambda: (st := query_status(s, keys, "trainer")) and st["steps"] >= 30 and st, 120, what="trainer steps"
            )
            # A checkpoint written after that answer holds at least its steps: the trainer replies to
            # status and saves in one thread, and os.replace() lands a finished file (mtime at or
            # before the end of its write; the coarse file clock never runs ahead of time_ns()).
            answered = time.time_ns()
            ckpt = run_dir / "trainer.ckpt"
            wait_for(
                lambda: ckpt.exists() and ckpt.stat().st_mtime_ns > answered, 30, what="a checkpoint after that answer"
            )
            pid = int((run_dir / "supervisord.pid").read_text())
            ctl = subprocess.run(
                [
                    sys.executable.replace("python", "supervisorctl"),
                    "-c",
                    os.path.join(ROOT, "deploy", "supervisord.conf"),
                    "pid",
                    "trainer",
                ],
                capture_output=True,
                text=True,
                env=dict(
                    os.environ,
                    ODOMLEARN_RUN_DIR=str(run_dir),
                ),
            )
            trainer_pid = int(ctl.stdout.strip())
            assert trainer_pid != pid
            # supervisor runs the services on the installed package's interpreter
            assert Path(f"/proc/{trainer_pid}/cmdline").read_bytes().split(b"\0")[0] == bytes(installed.python)
            os.kill(trainer_pid, signal.SIGKILL)
            # supervisor restarts it; the new process resumes from the checkpoint, not from zero
            after = wait_for(
                lambda: (
                    (st := query_status(s, keys, "trainer"))
                    and st.get("steps", 0) > 0
                    and st["counters"].get("fused:accepted", 10**9) < before["counters"]["fused:accepted"]
                    and st
                ),
                60,
                what="a restarted trainer",
            )
            assert after["steps"] >= before["steps"] and after["version"] >= before["version"]
    finally:
        up.send_signal(signal.SIGTERM)
        up.wait(60)
    assert up.returncode == 0
    assert "trainer" in (run_dir / "supervisord.log").read_text()
    trainer_log = (run_dir / "trainer.log").read_text()
    assert trainer_log.count("is unusable") == 1 and "moved to" in trainer_log, trainer_log[-3000:]
    assert len(list(run_dir.glob("trainer.ckpt.bad-*"))) == 1
    # The services ran with the given description and its EKF file.
    for service in ("inference", "trainer", "bridge"):
        log = (run_dir / f"{service}.log").read_text()
        assert f"robot description launchbot ({tmp_path / 'launchbot.yaml'})" in log, log
        assert "no EKF config" not in log, log

"""The `odomlearn` command as a new user meets it: every user error is one line naming the cause and the
fix, exit status 2, never a traceback; `--help` says each default once; the safe defaults of tune-ekf.

The robot install's errors (`trainer` and `up` without torch or supervisord) are checked in
tests/test_robot_install.py, in the torch-free venv made there; `record --recover` on a finished file
in tests/test_recover.py; `keygen --tls` in tests/test_security.py."""

from __future__ import annotations

import contextlib
import io
import json
import re
import subprocess
import sys
import types
from pathlib import Path

import pytest
import zenoh

from odomlearn.common.odometry.robot import load_robot
from odomlearn.tools import cli as odomlearn_cli
from odomlearn.tools import tune_ekf
from tests.conftest import ROOT, _free_port

INFO_LOG = re.compile(r"^\S+ \S+ INFO ")  # the timestamped INFO lines every command logs on its way


def run(
    *argv: str, env: dict | None = None, cwd: Path | None = None, timeout: float = 120
) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "odomlearn.tools.cli", *argv],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=cwd,
    )


def one_line_error(r: subprocess.CompletedProcess, command: str) -> str:
    """The command failed as a user error: exit 2, no traceback, and apart from its INFO log lines one
    line, `odomlearn <command>: error: ...`. Returns that line."""
    out = r.stdout + r.stderr
    assert r.returncode == 2, out
    assert "Traceback" not in out, out
    lines = [ln for ln in out.splitlines() if ln.strip() and not INFO_LOG.match(ln)]
    assert len(lines) == 1, out
    assert lines[0].startswith(f"odomlearn {command}: error: "), out
    return lines[0]


def in_process(capsys, *argv: str) -> str:
    """`odomlearn ARGV` in this process (its imports are paid already); asserts the one-line user error
    and returns the line."""
    with pytest.raises(SystemExit) as stop:
        odomlearn_cli.main(list(argv))
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.count("\n") == 1 and err.startswith(f"odomlearn {argv[0]}: error: "), err
    return err


def test_status_without_a_router_says_so():
    line = one_line_error(run("status", "--connect", f"tcp/127.0.0.1:{_free_port()}"), "status")
    assert "no router at tcp/127.0.0.1:" in line and "--connect" in line and "odomlearn up" in line


def test_status_refused_by_a_secure_router_names_the_credentials(tmp_path, capsys, monkeypatch):
    creds = tmp_path / "credentials"
    creds.write_text("router:r-pw\nviewer:v-pw\n")
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    conf = zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh-router-secure.json5"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5(
        "transport/auth/usrpwd", json.dumps({"user": "router", "password": "r-pw", "dictionary_file": str(creds)})
    )
    with zenoh.open(conf):
        line = one_line_error(run("status", "--connect", endpoint), "status")
        assert "refused this client" in line and "ODOMLEARN_ZENOH_USER=viewer" in line
        monkeypatch.setenv("ODOMLEARN_ZENOH_USER", "viewer")
        monkeypatch.setenv("ODOMLEARN_ZENOH_PASSWORD", "guess")
        assert "user 'viewer': is the password right?" in in_process(capsys, "status", "--connect", endpoint)


@pytest.mark.integration
def test_bridge_from_ros2_without_a_ros_graph(router):
    r = run("bridge", "--source", "ros2", "--connect", router, "--propose-window", "1")
    line = one_line_error(r, "bridge")
    assert "no IMU, JointState, Odometry or Pose publisher in the ROS graph" in line and "rmw_zenoh_cpp" in line


def test_eval_with_a_missing_or_unreadable_training_file(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    line = in_process(capsys, "eval", "--train", "nope.mcap", "--out", "r")
    assert "nope.mcap: no such file or folder" in line and "odomlearn import" in line
    assert not (tmp_path / "r").exists()  # nothing written before the check
    (tmp_path / "garbage.mcap").write_bytes(b"not an mcap file at all")
    line = in_process(
        capsys, "eval", "--train", "garbage.mcap", "--test", "garbage.mcap", "--out", "r", "--no-progress"
    )
    assert "cannot read the given data" in line


def test_a_wrong_robot_description_before_anything_starts(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for command in ("up", "tune-ekf"):
        assert "no_such_robot" in in_process(capsys, command, "--robot-description", "no_such_robot")
    assert not (tmp_path / "var").exists()  # up made no run directory


def test_a_one_line_systemexit_is_exit_status_2(monkeypatch, capsys):
    """Commands that stop with SystemExit("error: ...") say it as every other: prefixed, exit 2."""

    def main(argv):
        raise SystemExit("error: the cause; the fix")

    fake = types.ModuleType("fake_command")
    fake.main = main  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "fake_command", fake)
    monkeypatch.setitem(odomlearn_cli.COMMANDS, "keygen", ("fake_command", "a command that fails"))
    assert odomlearn_cli.main(["keygen"]) == 2
    assert capsys.readouterr().err == "odomlearn keygen: error: the cause; the fix\n"


def test_the_robot_install_names_are_the_full_requirements():
    """`odomlearn trainer` on the robot says which install has what it lacks: FULL_ONLY must be the
    import names of requirements/full.txt."""
    import_name = {"rerun-sdk": "rerun", "foxglove-sdk": "foxglove"}  # where they differ
    names = {
        import_name.get(n, n)
        for n in (
            re.split(r"[<>=!~\[ ]", ln.strip())[0].lower()
            for ln in (ROOT / "requirements" / "full.txt").read_text().splitlines()
            if ln.strip() and not ln.startswith("#")
        )
    }
    assert names == set(odomlearn_cli.FULL_ONLY)


def test_help_says_every_default_once(capsys):
    for name, (module, _) in odomlearn_cli.COMMANDS.items():
        with contextlib.redirect_stdout(io.StringIO()) as out, pytest.raises(SystemExit) as stop:
            odomlearn_cli.main([name, "--help"])
        assert stop.value.code == 0, name
        text = " ".join(out.getvalue().split())  # argparse wraps lines
        assert text.startswith(f"usage: odomlearn {name}"), (name, module)
        assert not re.search(r"\(default:[^)]*\)\s*\(default:", text), (name, text)
        for noise in ("(default: None)", "(default: False)", "(default: [])", "(default: )"):
            assert noise not in text, (name, noise, text)


def test_tune_ekf_never_writes_over_a_shipped_file(tmp_path):
    shipped = load_robot("jackal")
    assert tune_ekf.is_shipped(shipped.ekf_path())
    assert tune_ekf.default_output(shipped) == "jackal.ekf.json"  # beside: in the current directory
    mine = tmp_path / "mybot.yaml"
    text = (ROOT / "deploy" / "robots" / "jackal.yaml").read_text()
    mine.write_text(text.replace("name: jackal", "name: mybot").replace("ekf: jackal.ekf.json", "ekf: mybot.ekf.json"))
    assert tune_ekf.default_output(load_robot(str(mine))) == str(tmp_path / "mybot.ekf.json")

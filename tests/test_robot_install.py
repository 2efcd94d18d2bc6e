"""No torch on the robot: a fresh venv holding only the `robot` install set runs the sensor bridge and the
inference service against a snapshot made here (with torch), and the other robot services import there.

The venv is made with `python -m venv --without-pip` and gets exactly the distributions that
`pip install -r requirements/robot.txt && pip install --no-deps .` would install: odomlearn and the
file's requirements, resolved transitively from the installed distributions' metadata (the same
requirements pip reads) and linked from this environment's site-packages, so the test costs seconds,
needs no package index, and cannot see torch. `make robot-venv` does the real pip install.
"""

import importlib.metadata
import os
import shutil
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from odomlearn.common.learning.model import ModelConfig
from odomlearn.common.learning.predictor import Predictor
from odomlearn.common.learning.snapshot import PROBE_TOLERANCE
from odomlearn.common.runtime.client import alive_services, query_status
from odomlearn.common.wire import codec
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import FusedSample, WeightSnapshot
from tests.conftest import signed, wait_for
from tests.test_cli import one_line_error
from tests.test_onnx import snapshot_of

pytestmark = pytest.mark.integration


ROBOT_REQUIREMENTS = Path(__file__).resolve().parent.parent / "requirements" / "robot.txt"


def install_set(requirements: Path, site: str) -> dict[str, importlib.metadata.Distribution]:
    """odomlearn (without its own dependencies) plus the requirements file's distributions and everything
    they require, transitively, as installed in `site`."""
    installed = {canonicalize_name(d.metadata["Name"]): d for d in importlib.metadata.distributions(path=[site])}
    lines = [ln.strip() for ln in requirements.read_text().splitlines()]
    todo = [
        (canonicalize_name(r.name), frozenset(r.extras))
        for r in map(Requirement, (ln for ln in lines if ln and not ln.startswith("#")))
    ]
    seen = {("odomlearn", frozenset())}
    while todo:
        name, extras = todo.pop()
        if (name, extras) in seen:
            continue
        seen.add((name, extras))
        for r in installed[name].requires or []:
            req = Requirement(r)
            if req.marker is None or any(req.marker.evaluate({"extra": e}) for e in extras or {""}):
                todo.append((canonicalize_name(req.name), frozenset(req.extras)))
    return {name: installed[name] for name, _ in seen}


def robot_venv(path: Path) -> Path:
    site = sysconfig.get_paths()["purelib"]
    dists = install_set(ROBOT_REQUIREMENTS, site)
    assert "torch" not in dists, "the robot install set pulls torch"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(path)], check=True, timeout=60)
    py = path / "bin" / "python"
    new_site = Path(
        subprocess.check_output(
            [py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], text=True
        ).strip()
    )
    for d in dists.values():
        for top in {Path(str(f)).parts[0] for f in d.files or []} - {"..", "__pycache__"}:
            if not (new_site / top).exists():
                os.symlink(Path(site) / top, new_site / top)
    return py


def test_robot_venv_runs_inference_without_torch(router, client, tmp_path):
    t0 = time.monotonic()
    py = robot_venv(tmp_path / "robot-venv")
    no_torch = subprocess.run([py, "-c", "import torch"], capture_output=True, text=True, timeout=60)
    assert no_torch.returncode != 0 and "No module named 'torch'" in no_torch.stderr
    imports = (
        "import sys, odomlearn.services.metrics.node, odomlearn.services.recorder.node, odomlearn.services.router.node;"
        " import onnxruntime; assert 'torch' not in sys.modules"
    )
    subprocess.run([py, "-c", imports], check=True, timeout=60)
    setup_s = time.monotonic() - t0
    # What needs the full install says so in one line, and which install has it.
    # The robot venv has no supervisord; one elsewhere on PATH (a system package, an activated dev venv)
    # is found by `up`, which then lacks torch only.
    env = dict(os.environ, PATH=f"{py.parent}{os.pathsep}/usr/local/bin{os.pathsep}/usr/bin{os.pathsep}/bin")
    no_sup = "no torch and no supervisord" if shutil.which("supervisord", path=env["PATH"]) is None else "no torch"
    for command, lacks in (("trainer", "needs torch"), ("view", "needs rerun"), ("up", no_sup)):
        cmd = [py, "-m", "odomlearn.tools.cli", command]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=tmp_path, env=env)
        line = one_line_error(r, command)
        assert lacks in line and "pip install odomlearn" in line and "robot" in line, line
    assert not (tmp_path / "var").exists()

    cfg = ModelConfig()
    robot = "robotvenv"
    snap = signed(snapshot_of(cfg, seed=2, robot=robot))  # made and signed here, with torch: the trainer's side
    reference = Predictor.from_snapshot(snap, cfg, backend="torch")
    keys = Keys(robot=robot)
    payload = codec.encode(snap)
    queryable = client.declare_queryable(
        keys.weights,
        lambda q: q.reply(keys.weights, payload, encoding=zenoh.Encoding(codec.encoding_for(WeightSnapshot))),
    )
    fused: dict[int, FusedSample] = {}
    corrected: list[dict] = []
    subs = [
        client.declare_subscriber(
            keys.fused,
            lambda s: fused.__setitem__((m := codec.decode(s.payload.to_bytes(), str(s.encoding), FusedSample)).seq, m),
        ),
        client.declare_subscriber(keys.corrected, lambda s: corrected.append(msgpack.unpackb(s.payload.to_bytes()))),
    ]
    logs = {n: open(tmp_path / f"{n}.log", "w") for n in ("inference", "bridge")}  # noqa: SIM115
    common = ["--connect", router, "--robot", robot]
    procs = [
        subprocess.Popen(
            [py, "-m", "odomlearn.services.inference", *common],
            cwd=tmp_path,
            stdout=logs["inference"],
            stderr=subprocess.STDOUT,
        )
    ]
    try:
        wait_for(lambda: "inference" in alive_services(client, keys), 60, what="torch-free inference up")
        procs.append(
            subprocess.Popen(
                [
                    py,
                    "-m",
                    "odomlearn.services.sensor_bridge",
                    *common,
                    "--duration",
                    "4",
                    "--speed",
                    "2",
                    "--seed",
                    "3",
                    # No VIO: inference's gyro-bias estimate stays 0 (frozen in an outage), so the raw
                    # windows below are exactly the compensated ones it fed its model.
                    "--vio-outage",
                    "0:60",
                ],
                cwd=tmp_path,
                stdout=logs["bridge"],
                stderr=subprocess.STDOUT,
            )
        )
        wait_for(lambda: sum(not c["fallback"] for c in corrected) >= 30, 60, what="30 model outputs")
        status = query_status(client, keys, "inference")
    finally:
        for p in procs:
            p.terminate()
            p.wait(15)
        for e in (*subs, queryable):
            e.undeclare()
    assert status["backend"] == "onnx" and status["counters"].get("weights:loaded") == 1, status
    # The torch-free process computed what torch computes here, window by window.
    checked = 0
    for c in corrected:
        seqs = range(c["seq"] - cfg.T + 1, c["seq"] + 1)
        if c["fallback"] or not all(s in fused for s in seqs):
            continue
        window = np.array([fused[s].u() for s in seqs], dtype=np.float32)
        got = [c["delta"]["x"], c["delta"]["y"], c["delta"]["theta"]]
        np.testing.assert_allclose(got, reference.predict(window), atol=PROBE_TOLERANCE, rtol=0)
        checked += 1
    assert checked >= 25 and c["model_version"] == snap.version
    print(f"robot venv set up and checked in {setup_s:.1f} s; {checked} outputs compared with torch")

"""The package as `pip install .` makes it, not editable: the wheel ships every deploy/ file, the build
reports no layout problem, and an installed package finds its files without the repository.
(test_launch.py's `up` test runs the services from this installed package, outside the repository.)"""

from __future__ import annotations

import re
import subprocess
import zipfile

import pytest

from tests.conftest import ROOT, Installed

pytestmark = pytest.mark.integration  # builds the wheel and installs it into a venv (processes)


def _deploy_files() -> set[str]:
    """deploy/'s files, as git tracks them (a checkout's stray files do not count); else as on disk."""
    r = subprocess.run(["git", "-C", str(ROOT), "ls-files", "deploy"], capture_output=True, text=True)
    if r.returncode == 0 and r.stdout.strip():
        return {line.removeprefix("deploy/") for line in r.stdout.split()}
    root = ROOT / "deploy"
    return {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file() and "__pycache__" not in p.parts}


def test_the_wheel_ships_every_deploy_file(installed: Installed):
    names = zipfile.ZipFile(installed.wheel).namelist()
    shipped = {n.removeprefix("odomlearn/deploy/") for n in names if n.startswith("odomlearn/deploy/")}
    missing = sorted(_deploy_files() - shipped)
    assert not missing, f"not in the wheel (list them in [tool.setuptools.package-data]): {missing}"
    assert {"supervisord.conf", "zenoh-router.json5", "robots/jackal.yaml", "robots/jackal.ekf.json"} <= shipped


def test_the_build_reports_no_layout_problem(installed: Installed):
    # setuptools' warnings (e.g. a data folder "would be ignored"); pip's own WARNING lines do not count
    assert not re.search(r"\w+Warning\b|would be ignored", installed.build_log), installed.build_log


def test_the_installed_package_finds_its_files_outside_the_repository(installed: Installed, tmp_path):
    code = (
        "import odomlearn.common, odomlearn.services.inference, odomlearn.tools.cli\n"
        "from odomlearn import deploy\n"
        "from odomlearn.common.odometry.robot import default_robot\n"
        "robot = default_robot()\n"
        "for p in (odomlearn.common.__file__, odomlearn.services.inference.__file__, odomlearn.tools.cli.__file__,\n"
        "          deploy.path('supervisord.conf'), deploy.path('zenoh-client.json5'), robot.path, robot.ekf_path()):\n"
        "    print(p)\n"
    )
    r = subprocess.run([installed.python, "-c", code], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    paths = r.stdout.split()
    assert len(paths) == 7, r.stdout
    for p in paths:
        assert p.startswith(str(installed.site)), f"{p} is not the installed package's (site-packages {installed.site})"
        assert (installed.site / p).exists(), p

"""Maps the repository's folders to one import name: common/ → odomlearn.common, services/ →
odomlearn.services, tools/ → odomlearn.tools, deploy/ → odomlearn.deploy (package data).
Everything else about the package is in pyproject.toml; this file only computes the package list,
so a new sub-package is picked up without editing a list."""

from setuptools import find_packages, setup

ROOTS = {
    "common": "odomlearn.common",
    "services": "odomlearn.services",
    "tools": "odomlearn.tools",
    "deploy": "odomlearn.deploy",
}
packages = [p for folder, name in ROOTS.items() for p in [name, *(f"{name}.{s}" for s in find_packages(folder))]]
setup(packages=packages, package_dir={name: folder for folder, name in ROOTS.items()})

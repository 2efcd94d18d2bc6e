"""Maps the repository's folders to one import name: common/ → odomlearn.common, services/ →
odomlearn.services, tools/ → odomlearn.tools, deploy/ → odomlearn.deploy (package data).
Everything else about the package is in pyproject.toml; this file only computes the package list,
so a new sub-package is picked up without editing a list."""

from setuptools import find_namespace_packages, find_packages, setup

ROOTS = {
    "common": "odomlearn.common",
    "services": "odomlearn.services",
    "tools": "odomlearn.tools",
    "deploy": "odomlearn.deploy",
}


def subpackages(folder: str) -> list[str]:
    """Code folders are packages with an __init__.py; deploy/'s sub-folders (robots/) hold data only,
    so they are listed as namespace packages, each with its own package-data in pyproject.toml."""
    if folder == "deploy":
        return find_namespace_packages(folder, exclude=["__pycache__", "*.__pycache__"])
    return find_packages(folder)


packages = [p for folder, name in ROOTS.items() for p in [name, *(f"{name}.{s}" for s in subpackages(folder))]]
setup(packages=packages, package_dir={name: folder for folder, name in ROOTS.items()})

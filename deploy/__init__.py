"""Launch and router configs, EKF tunings and robot descriptions, shipped as package data.

`path("supervisord.conf")` finds a file here both in the repository (editable install) and in an
installed wheel, where there is no repository to walk up from.
"""

from importlib.resources import files


def path(*parts: str) -> str:
    """Filesystem path of a file shipped in deploy/ (e.g. path("robots", "jackal.yaml"))."""
    return str(files(__name__).joinpath(*parts))

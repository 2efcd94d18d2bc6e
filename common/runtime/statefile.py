"""Small JSON state files a restarted service finds again (the inference service's odometry state).

Written atomically (a temporary file in the same folder, fsync, rename), so a kill -9 at any moment
leaves either the previous or the new file, never half of one. JSON, never pickle: what is read back
is validated by its owner before use.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from typing import Any


def save_json(path: str, obj: dict[str, Any]) -> None:
    """Writes obj to path atomically (finite floats only: NaN or inf raise ValueError)."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    data = json.dumps(obj, allow_nan=False, separators=(",", ":"))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".json", dir=folder)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def load_json(path: str, max_bytes: int = 16 * 1024 * 1024) -> dict[str, Any] | None:
    """The object saved at path, None if there is no file; ValueError (one line) if unreadable."""
    try:
        size = os.path.getsize(path)
    except FileNotFoundError:
        return None
    if size > max_bytes:
        raise ValueError(f"{path}: {size} bytes, more than {max_bytes}")
    try:
        with open(path) as f:
            obj = json.load(f, parse_constant=_no_constant)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: {' '.join(str(exc).split())[:200]}") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: not a JSON object")
    return obj


def _no_constant(name: str):
    raise ValueError(f"{name} is not a number")

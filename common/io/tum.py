"""TUM trajectory files (``timestamp x y z qx qy qz qw``), what evo_ape / evo_rpe read.

One writer for `odomlearn eval` and `odomlearn export`. Stamps are written from integer
nanoseconds exactly (a float of 1.7e18 ns keeps only ~0.2 µs); planar poses get z = 0 and the
quaternion of their yaw about z.
"""

from __future__ import annotations

import os
from collections.abc import Iterable

import numpy as np

from odomlearn.common.odometry.rotations import yaw_quaternion


def tum_stamp(ns: int) -> str:
    return f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


def tum_row(ns: int, x: float, y: float, z: float, qx: float, qy: float, qz: float, qw: float) -> str:
    return f"{tum_stamp(ns)} {x:.6f} {y:.6f} {z:.6f} {qx:.9f} {qy:.9f} {qz:.9f} {qw:.9f}"


def planar_rows(stamps_ns: Iterable[int], poses: np.ndarray) -> list[str]:
    """Rows for planar poses (N, 3) = (x, y, θ) at integer-ns stamps."""
    return [
        tum_row(int(ns), float(x), float(y), 0.0, *yaw_quaternion(float(th)))
        for ns, (x, y, th) in zip(stamps_ns, np.asarray(poses, dtype=float))
    ]


def seconds_to_ns(t: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(t, dtype=float) * 1e9).astype(np.int64)


def write_tum(path: str, rows: Iterable[str], comment: str = "") -> int:
    """Writes rows (already in increasing time) with a header comment; returns how many."""
    rows = list(rows)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        if comment:
            f.write(f"# {comment}\n")
        f.write("# timestamp x y z qx qy qz qw\n")
        f.write("".join(r + "\n" for r in rows))
    return len(rows)

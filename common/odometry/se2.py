"""SE(2) poses as (x, y, θ) arrays: composition, inverse, relative motion, integration.

Every function accepts a single pose of shape (3,) or a stack of shape (N, 3) and broadcasts.
Angles are wrapped to (-π, π] (as the metrics need them: docs/metrics.md).
"""

from __future__ import annotations

import math

import numpy as np

TWO_PI = 2.0 * np.pi
Pose = tuple[float, float, float]  # (x [m], y [m], θ [rad]) in plain floats


def wrap(angle):
    """Wrap angles to (-π, π]."""
    a = np.asarray(angle, dtype=float)
    w = np.mod(a + np.pi, TWO_PI) - np.pi  # [-π, π)
    return np.where(w == -np.pi, np.pi, w)


def matrix(pose) -> np.ndarray:
    """Homogeneous 3×3 matrix T(x) of a pose (or (N, 3, 3) for a stack)."""
    p = np.asarray(pose, dtype=float)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    m = np.zeros(p.shape[:-1] + (3, 3))
    m[..., 0, 0], m[..., 0, 1], m[..., 0, 2] = c, -s, p[..., 0]
    m[..., 1, 0], m[..., 1, 1], m[..., 1, 2] = s, c, p[..., 1]
    m[..., 2, 2] = 1.0
    return m


def from_matrix(m) -> np.ndarray:
    m = np.asarray(m, dtype=float)
    return np.stack([m[..., 0, 2], m[..., 1, 2], np.arctan2(m[..., 1, 0], m[..., 0, 0])], axis=-1)


def compose(a, b) -> np.ndarray:
    """a ⊞ b = T(a) T(b): apply motion b, expressed in frame a."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, wrap(a[..., 2] + b[..., 2])], axis=-1)


def inverse(a) -> np.ndarray:
    """T(a)⁻¹ as a pose."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = -(c * a[..., 0] + s * a[..., 1])
    y = -(-s * a[..., 0] + c * a[..., 1])
    return np.stack([x, y, wrap(-a[..., 2])], axis=-1)


def relative(a, b) -> np.ndarray:
    """T(a)⁻¹ T(b): pose b expressed in frame a (the δx of the paper when a = x_{n-1}, b = x_n)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap(b[..., 2] - a[..., 2])], axis=-1)


def integrate(start, deltas) -> np.ndarray:
    """Poses x_0 = start, x_n = x_{n-1} ⊞ δ_n; returns (N+1, 3) including the start."""
    deltas = np.asarray(deltas, dtype=float).reshape(-1, 3)
    out = np.empty((len(deltas) + 1, 3))
    out[0] = start
    x = np.asarray(start, dtype=float)
    # A loop over numpy scalars is slow; iterate over plain floats with math.
    px, py, pt = float(x[0]), float(x[1]), float(x[2])
    for i, (dx, dy, dt) in enumerate(deltas.tolist(), start=1):
        c, s = math.cos(pt), math.sin(pt)
        px, py = px + c * dx - s * dy, py + s * dx + c * dy
        pt = wrap_scalar(pt + dt)
        out[i] = (px, py, pt)
    return out


def wrap_scalar(angle: float) -> float:
    """wrap() for one Python float, without numpy overhead (hot paths)."""
    w = math.fmod(angle + math.pi, TWO_PI)
    if w < 0.0:
        w += TWO_PI
    w -= math.pi
    return math.pi if w == -math.pi else w


def as_tuple(pose) -> Pose:
    """One pose (x, y, θ) of any array-like as a tuple of plain floats (messages, per-sample paths)."""
    return (float(pose[0]), float(pose[1]), float(pose[2]))


def compose_scalar(a: Pose, b: Pose) -> Pose:
    """compose() for one pose of plain floats (per-sample integration in the services)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap_scalar(a[2] + b[2]))


def relative_scalar(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float, float]:
    """relative() for two poses of plain floats: pose b in the frame of pose a."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return (c * dx + s * dy, -s * dx + c * dy, wrap_scalar(b[2] - a[2]))

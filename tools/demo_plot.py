"""The demo's trajectory figure: VIO and every odometry of one drive, its VIO outages shaded.

Trajectories collects, on the launcher's own session, the fused samples (for the VIO labels) and
every odometry stream (validated like any other receiver does); plot() writes one PNG: the drive in
the plane (each outage's stretch of the VIO path highlighted), each source's position error against
VIO over time (outages shaded), and below them one zoomed panel per long outage (up to
``MAX_ZOOMS``): each source's path through the dark room, re-anchored on VIO where the outage began
(the open-loop ones are metres away by then; this is how each would have dead-reckoned that room),
VIO after it, the fused odometry's 95 % ellipse where the outage ended, and each source's error
there in the legend. matplotlib with the Agg backend: no display needed.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import numpy as np
import zenoh

from odomlearn.common.odometry.se2 import compose_scalar, relative_scalar
from odomlearn.common.wire import codec
from odomlearn.common.wire.keys import ODOM_NAMES, ODOM_SOURCES, Keys
from odomlearn.common.wire.messages import FusedSample, Odometry

log = logging.getLogger("odomlearn.launcher")
MAX_ZOOMS = 4  # zoomed outage panels (the longest ones)
CHI2_2D_95 = 5.991  # the 95 % ellipse of a 2-D Gaussian

STYLE = {
    "vio": dict(color="black", linewidth=1.6, label="VIO (reference)"),
    "fused": dict(color="tab:green", linewidth=1.3, label="fused"),
    "model": dict(color="tab:blue", linewidth=1.0, label="corrected (learned, open loop)"),
    "ekf": dict(color="tab:red", linewidth=1.0, label="EKF (open loop)"),
    "wheel": dict(color="tab:gray", linewidth=1.0, linestyle=":", label="wheel (open loop)"),
}


class Trajectories:
    """Poses by sample seq: VIO (valid labels), and each odometry source; None where missing."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.lock = threading.Lock()
        self.vio: dict[int, tuple[float, float, float]] = {}
        self.invalid: set[int] = set()  # samples without a valid VIO pose
        self.driven: dict[int, str] = {}  # seq → what drove the fused odometry
        self.fused_cov: dict[int, tuple[float, float, float]] = {}  # seq → the fused (σxx², σxy, σyy²)
        self.poses: dict[str, dict[int, tuple[float, float, float]]] = {s: {} for s in ODOM_SOURCES}
        self.rejected = 0
        self.stream: int | None = None
        self.subs = [session.declare_subscriber(keys.fused, self._on_sample)]
        self.subs += [session.declare_subscriber(keys.odom(s), self._odom_handler(s)) for s in ODOM_SOURCES]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            s = codec.decode(sample.payload.to_bytes(), str(sample.encoding), FusedSample)
        except codec.DecodeError:
            self.rejected += 1
            return
        with self.lock:
            if self.stream is not None and s.stream != self.stream:
                return  # one drive only: the first stream
            self.stream = s.stream
            pose = s.label_pose()
            if pose is None:
                self.invalid.add(s.seq)
            else:
                self.vio[s.seq] = pose

    def _odom_handler(self, src: str):
        def on(sample: zenoh.Sample) -> None:
            try:
                o = codec.decode(sample.payload.to_bytes(), str(sample.encoding), Odometry)
            except codec.DecodeError:
                self.rejected += 1
                return
            if o.source != src:
                self.rejected += 1
                return
            with self.lock:
                if self.stream is not None and o.stream != self.stream:
                    return
                self.poses[src][o.seq] = (o.pose.x, o.pose.y, o.pose.theta)
                if o.driven_by is not None:
                    self.driven[o.seq] = o.driven_by
                    c = o.covariance
                    self.fused_cov[o.seq] = (c[0], c[1], c[4])

        return on

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()

    def outages(self) -> list[tuple[int, int]]:
        """(first, last) seq of every stretch the fused odometry was not driven by VIO."""
        with self.lock:
            seqs = sorted(self.driven)
            out, start = [], None
            for q in seqs:
                dark = self.driven[q] != "vio"
                if dark and start is None:
                    start = q
                elif not dark and start is not None:
                    out.append((start, q - 1))
                    start = None
            if start is not None:
                out.append((start, seqs[-1]))
        return out


def _array(d: dict[int, tuple[float, float, float]]) -> np.ndarray:
    """(N, 4): seq, x, y, θ in seq order."""
    return np.array([(k, *d[k]) for k in sorted(d)], dtype=float).reshape(-1, 4)


def _broken(a: np.ndarray) -> np.ndarray:
    """Rows (seq, x, y, θ) with a NaN row wherever samples are missing, so lines do not bridge gaps."""
    if len(a) < 2:
        return a
    cut = np.flatnonzero(np.diff(a[:, 0]) > 1) + 1
    return np.insert(a, cut, np.nan, axis=0)


def save_npz(path: str, vio: dict, poses: dict) -> None:
    """The figure's data: per source (seq, x, y, θ) rows, VIO as "vio"."""
    arrays: dict[str, np.ndarray] = {"vio": _array(vio), **{s: _array(p) for s, p in poses.items()}}
    np.savez_compressed(path, allow_pickle=False, **arrays)


def plot(traj: Trajectories, path: str, title: str, dt: float = 0.04, min_outage_s: float = 5.0) -> str | None:
    """Writes the figure to path; returns it, or None (with a log line) if there is nothing to draw."""
    with traj.lock:
        vio = dict(traj.vio)
        poses = {s: dict(p) for s, p in traj.poses.items()}
        cov = dict(traj.fused_cov)
    save_npz(path.rsplit(".", 1)[0] + ".npz", vio, poses)
    if len(vio) < 2:
        log.warning("no trajectory figure: no VIO poses were received")
        return None
    long = [(a, b) for a, b in traj.outages() if (b - a + 1) * dt >= min_outage_s]
    return draw(vio, poses, cov, long, path, title, dt)


def draw(
    vio: dict, poses: dict, cov: dict, long: list[tuple[int, int]], path: str, title: str, dt: float = 0.04
) -> str:
    """The figure from the collected data: vio and poses[source] map seq → (x, y, θ), cov seq → the
    fused (σxx², σxy, σyy²), long the (first, last) seq of each outage to shade and zoom on."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seq0 = min(vio)
    zooms = sorted(sorted(long, key=lambda o: o[0] - o[1])[:MAX_ZOOMS])  # the longest, in time order
    fig = plt.figure(figsize=(15, 11.5 if zooms else 6.5), layout="constrained")
    top: Any = fig
    bottom: Any = None
    if zooms:
        rows: Any = fig.subfigures(2, 1, height_ratios=[6.5, 5.0])
        top, bottom = rows[0], rows[1]
    ax, ae = top.subplots(1, 2, gridspec_kw={"width_ratios": [1.0, 1.25]})
    v = _broken(_array(vio))
    ax.plot(v[:, 1], v[:, 2], **STYLE["vio"])
    fz = poses.get("fused", {})
    for i, (a, b) in enumerate(long):
        # What the fused odometry drove through each outage (VIO gave the system nothing there).
        seg = _array({k: p for k, p in fz.items() if a <= k <= b})
        ax.plot(seg[:, 1], seg[:, 2], color="gold", linewidth=9, alpha=0.45, solid_capstyle="round",
                label="VIO outages (fused path)" if i == 0 else None)  # fmt: skip
    for src in ("wheel", "ekf", "model", "fused"):
        arr = _broken(_array(poses.get(src, {})))
        if len(arr):
            ax.plot(arr[:, 1], arr[:, 2], **STYLE[src])
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m] (odom)")
    ax.set_ylabel("y [m] (odom)")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("trajectories in the odom frame", fontsize=10)
    # Position error against VIO over time (VIO known to the figure also where the system had none:
    # the simulator's labels are held during an outage, so errors there are against the held pose and
    # are not drawn).
    for src in ("wheel", "ekf", "model", "fused"):
        p = poses.get(src, {})
        rows = [(k, np.hypot(p[k][0] - vio[k][0], p[k][1] - vio[k][1]), 0.0, 0.0) for k in sorted(p) if k in vio]
        if rows:
            e = _broken(np.array(rows, dtype=float))
            e[e[:, 1] <= 0.0, 1] = np.nan  # exactly VIO's (the fused odometry following it): not on a log axis
            ae.plot((e[:, 0] - seq0) * dt / 60.0, e[:, 1], **{**STYLE[src], "linewidth": 0.9})
    for i, (a, b) in enumerate(long):
        ae.axvspan((a - seq0) * dt / 60.0, (b - seq0) * dt / 60.0, color="gold", alpha=0.35,
                   label="VIO outage" if i == 0 else None)  # fmt: skip
    ae.set_yscale("log")
    ae.set_ylim(bottom=1e-4)
    ae.set_xlabel("time [min]")
    ae.set_ylabel(f"position error against VIO [m] ({ODOM_NAMES['fused']}: 0 while VIO drives it, not drawn)")
    ae.legend(loc="upper left", fontsize=8)
    ae.set_title("position error (samples with a valid VIO pose)", fontsize=10)
    if bottom is not None:
        for az, (a, b) in zip(np.atleast_1d(bottom.subplots(1, len(zooms))), zooms):
            _zoom(az, vio, poses, cov, a, b, seq0, dt)
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _zoom(az, vio: dict, poses: dict, cov: dict, a: int, b: int, seq0: int, dt: float) -> None:
    """One outage (seqs a … b) close up: see the module docstring."""
    start = max((k for k in vio if k < a), default=None)  # the last VIO pose before the room
    end = min((k for k in vio if k > b), default=None)  # the first one after it
    if start is None:
        az.set_axis_off()
        return
    v = _broken(_array({k: p for k, p in vio.items() if start - 250 <= k <= (end or b) + 250}))
    az.plot(v[:, 1], v[:, 2], **{**STYLE["vio"], "label": "VIO (none inside the room)"})
    model, fz = poses.get("model", {}), poses.get("fused", {})
    tip = None  # the fused pose at the end before VIO corrects it: its last dark pose ⊕ the step it took
    if end is not None and b in fz and b in model and end in model:
        tip = compose_scalar(fz[b], relative_scalar(model[b], model[end]))  # its step is the corrected one's
    for src in ("wheel", "ekf", "model", "fused"):
        p = poses.get(src, {})
        if start not in p:
            continue
        last = b if src == "fused" else end if end in p else max((k for k in p if k <= b), default=start)
        # Re-anchored: VIO's pose at the start ⊕ the source's own motion since then.
        rows = [
            (k, *compose_scalar(vio[start], relative_scalar(p[start], p[k]))) for k in sorted(p) if start <= k <= last
        ]
        if src == "fused" and tip is not None:
            rows.append((end, *compose_scalar(vio[start], relative_scalar(p[start], tip))))
        path = np.array(rows)
        label = str(STYLE[src]["label"]).split(" (")[0]
        if end is not None and path[-1, 0] == end:
            e = float(np.hypot(path[-1, 1] - vio[end][0], path[-1, 2] - vio[end][1]))
            label += f": {e:.3f} m at the end"
        az.plot(path[:, 1], path[:, 2], **{**STYLE[src], "label": label})
        if src == "fused" and path[-1, 0] == end and b in cov:
            sxx, sxy, syy = cov[b]  # its last dead-reckoned covariance (at the end VIO has taken over)
            w, vec = np.linalg.eigh(np.array([[sxx, sxy], [sxy, syy]]))
            t = np.linspace(0, 2 * np.pi, 100)
            ring = vec @ (np.sqrt(np.maximum(w, 0.0) * CHI2_2D_95)[:, None] * np.array([np.cos(t), np.sin(t)]))
            az.plot(path[-1, 1] + ring[0], path[-1, 2] + ring[1], color="tab:green", linewidth=0.8, linestyle="--",
                    label="fused: 95 % ellipse at the end")  # fmt: skip
    az.set_aspect("equal", adjustable="datalim")
    az.set_xlabel("x [m]")
    az.set_title(
        f"outage at {(a - seq0) * dt / 60.0:.1f} min, {(b - a + 1) * dt:.0f} s: paths from its start", fontsize=9
    )
    az.legend(loc="best", fontsize=7)

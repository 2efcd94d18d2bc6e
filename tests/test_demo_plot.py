"""The demo's figure (tools/demo_plot.py) from collected data, without a router: the overview, the
error panel, and one zoomed panel per long outage with the sources re-anchored at its start."""

from __future__ import annotations

import math

import matplotlib

matplotlib.use("Agg")

from odomlearn.tools import demo_plot


def test_each_long_outage_gets_a_zoomed_panel_with_its_end_errors(tmp_path, monkeypatch):
    n, dt = 3000, 0.04
    circle = {k: (2 * math.cos(k * dt * 0.3), 2 * math.sin(k * dt * 0.3), k * dt * 0.3 + math.pi / 2) for k in range(n)}
    dark = [(1000, 1249), (2000, 2374)]
    vio = {k: p for k, p in circle.items() if not any(a <= k <= b for a, b in dark)}
    drift = lambda k, s: (circle[k][0] + s * k * 1e-3, circle[k][1] - s * k * 1e-3, circle[k][2])  # noqa: E731
    poses = {"fused": dict(circle), "model": {k: drift(k, 1) for k in circle}, "ekf": {k: drift(k, 2) for k in circle}}
    poses["wheel"] = {k: drift(k, 5) for k in circle}
    cov = {k: (4e-4, 1e-5, 2e-4) for k in circle}
    drawn = []
    real_zoom = demo_plot._zoom
    monkeypatch.setattr(demo_plot, "_zoom", lambda az, *a: (drawn.append(a[3:5]), real_zoom(az, *a))[1])
    path = demo_plot.draw(vio, poses, cov, dark, str(tmp_path / "t.png"), "test")
    assert drawn == dark and (tmp_path / "t.png").stat().st_size > 50_000
    # The legend of a zoom names each source's error at the end, re-anchored: the corrected path drifts
    # 1 mm per sample in x and y, so 250 samples of room give 0.354 m, whatever it had drifted before.
    fig_axes = []
    monkeypatch.setattr(demo_plot, "_zoom", lambda az, *a: (real_zoom(az, *a), fig_axes.append(az)))
    demo_plot.draw(vio, poses, cov, dark[:1], path, "test")
    labels = [t.get_text() for t in fig_axes[0].get_legend().get_texts()]
    assert any(lbl.startswith("corrected: 0.35") for lbl in labels), labels
    assert "fused: 95 % ellipse at the end" in labels

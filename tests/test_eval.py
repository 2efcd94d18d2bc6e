"""`odomlearn eval`: the quick run end to end, the test-set composition, the table aggregation."""

from __future__ import annotations

import csv
import json
import math
import re

import numpy as np
import pytest

from odomlearn.common.io.fused import from_arrays, write_fused
from odomlearn.tools.evaluation import datasets, report
from odomlearn.tools.evaluation.methods import DEFAULT_METHODS, METHODS, integrate_from_start, padded_windows
from odomlearn.tools.evaluation.report import OVERALL, SeqResult, aggregate, mean_std, table1


@pytest.fixture(scope="module")
def quick_report(tmp_path_factory):
    from odomlearn.tools.evaluation.cli import main

    out = tmp_path_factory.mktemp("eval")
    assert main(["--quick", "--out", str(out), "--no-progress", "--log-level", "WARNING"]) == 0
    return out


def test_quick_run_writes_the_report(quick_report):
    md = (quick_report / "report.md").read_text()
    assert "QUICK RUN" in md and "odomlearn eval --quick" in md
    # Table 1: every method of every group, with finite "mean ± std" cells.
    table = md.split("## Table 1")[1].split("\n## ")[0]
    rows = [r for r in table.splitlines() if r.startswith("|") and "±" in r]
    assert len(rows) == 4 * len(DEFAULT_METHODS)  # A, B, C, Overall
    for m in DEFAULT_METHODS:
        assert sum(f"| {METHODS[m]} |" in r or f"**{METHODS[m]}**" in r for r in rows) == 4, m
    for r in rows:
        cells = re.findall(r"(-?\d+\.\d+) ± (\d+\.\d+)", r)
        assert len(cells) == 4 and all(math.isfinite(float(a)) and math.isfinite(float(b)) for a, b in cells)
    assert "Overall (3 seq.)" in md and "Compared with the better of the two EKFs" in md and "ours | paper" in md
    assert "## What each method knows" in md and "## Goals" in md and "## What the bias handling changed" in md
    figures = ("fig5_trajectories.png", "fig6_errors_over_time.png", "fig4_se_histograms_B.png", "learning_curve.png")
    for png in figures + ("outage_errors.png",):
        p = quick_report / png
        assert p.exists() and p.stat().st_size > 10_000 and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"]({png})" in md


def test_quick_run_numbers_and_exports(quick_report):
    with open(quick_report / "per_sequence.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3 * len(DEFAULT_METHODS)
    for r in rows:
        for k in report.METRIC_KEYS:
            assert math.isfinite(float(r[k])) and float(r[k]) >= 0
    seqs = {r["sequence"] for r in rows}
    for s in seqs:
        for m in list(DEFAULT_METHODS) + ["vio"]:
            lines = [
                ln for ln in (quick_report / "traj" / s / f"{m}.tum").read_text().splitlines() if not ln.startswith("#")
            ]
            assert len(lines) > 900 and len(lines[0].split(" ")) == 8
    assert (quick_report / ".gitignore").read_text().split() == ["data/", "traj/"]
    assert any((quick_report / "data").glob("*.mcap"))


def test_quick_run_outage_protocol(quick_report):
    """results.json "outage": {seconds: {method: {median_xy, p90_xy, median_theta, p90_theta}}}."""
    res = json.loads((quick_report / "results.json").read_text())
    table = res["outage"]
    assert list(table) == ["30", "60", "120", "300"]
    for by in table.values():
        assert set(by) == {"wheel", "ekf", "ekf_stock", "prior", "online", "batch"}
        for v in by.values():
            assert set(v) == {"median_xy", "p90_xy", "median_theta", "p90_theta"}
            assert all(math.isfinite(x) and x >= 0 for x in v.values()) and v["p90_xy"] >= v["median_xy"]
    proto = res["outage_protocol"]
    assert proto["counts"] == {d: len(proto["trials"]) for d in table} and len(proto["trials"]) >= 3
    assert all(t["t0"] * 0.04 >= proto["config"]["warmup_s"] for t in proto["trials"])
    assert proto["online"][0]["steps"] > 0  # the learner continued on the session's own stream
    md = (quick_report / "report.md").read_text()
    assert "## Deployment protocol: VIO outages" in md and "](outage_errors.png)" in md


def test_aggregation_mean_std_by_hand():
    rows = [
        SeqResult("a1", "A", "ekf", 60, 1.0, 0.1, 0.01, 0.001),
        SeqResult("a2", "A", "ekf", 90, 2.0, 0.2, 0.03, 0.003),
        SeqResult("a3", "A", "ekf", 100, 3.0, 0.3, 0.05, 0.005),
        SeqResult("b1", "B", "ekf", 50, 5.0, 0.5, 0.07, 0.007),
    ]
    agg = aggregate(rows)
    assert list(agg) == ["A", "B", OVERALL]
    a = agg["A"]["ekf"]
    assert a["n"] == 3 and a["duration"] == 250
    assert a["mate_xy"] == pytest.approx((2.0, math.sqrt(2 / 3)))  # population std of 1, 2, 3
    assert a["se_xy"] == pytest.approx((0.03, math.sqrt(8e-4 / 3)))
    assert agg["B"]["ekf"]["mate_th"] == pytest.approx((0.5, 0.0))
    o = agg[OVERALL]["ekf"]  # all four sequences pooled, not the mean of the group means
    assert o["n"] == 4 and o["duration"] == 300
    assert o["mate_xy"] == pytest.approx((2.75, np.std([1, 2, 3, 5])))
    text = table1(agg)
    ekf = "EKF (careful: gyro ω, wheel vx)"
    assert f"| A (3 seq.) | 250 | {ekf} | 2.000 ± 0.816 | 0.200 ± 0.082 | 0.030 ± 0.016 | 0.003 ± 0.002 |" in text
    assert f"| Overall (4 seq.) | 300 | {ekf} | 2.750 ± 1.479 |" in text
    assert mean_std([1.0, float("nan"), 3.0]) == (2.0, 1.0)
    assert all(math.isnan(v) for v in mean_std([]))


def test_improvement_against_the_ekf():
    rows = [
        SeqResult("s", "A", "ekf", 60, 1.0, 0.5, 0.1, 0.05),
        SeqResult("s", "A", "online", 60, 0.4, 0.1, 0.08, 0.02),
    ]
    agg = aggregate(rows)
    assert report.change_vs(agg[OVERALL], "online") == pytest.approx((-60.0, -80.0, -20.0, -60.0))
    assert "−60.0 % on the position and −80.0 % on the orientation" in report.improvement_sentence(agg)


def test_default_test_set_matches_the_paper():
    specs = datasets.test_specs()
    assert len(specs) == 19
    for t, total, n in (("A", 998, 7), ("B", 668, 5), ("C", 802, 7)):
        ds = [s.n_samples * 0.04 for s in specs if s.test_type == t]
        assert len(ds) == n and sum(ds) == pytest.approx(total)
        assert all(60 <= d <= 280 for d in ds)
    seeds = [s.seed for s in specs]
    assert len(set(seeds)) == 19 and datasets.TRAINING_SEED not in seeds and min(seeds) >= 2000
    assert datasets.training_spec().n_samples == 156_579


def test_any_recording_can_be_a_test_sequence(tmp_path):
    n = 200
    t = 0.04 * np.arange(n)
    u = np.zeros((n, 8))
    u[:, 0] = u[:, 1] = 0.2
    u[:, 4] = 9.81
    label = np.stack([0.2 * t, np.zeros(n), np.zeros(n)], axis=1)
    valid = np.ones(n, dtype=bool)
    valid[:3] = False  # VIO not yet tracking: the methods start at the first valid pose
    path = tmp_path / "B07-corridor.mcap"
    write_fused(str(path), from_arrays(t, u, label, valid))
    seq = datasets.load_test(str(path))
    assert seq.test_type == "B" and seq.name == "B07-corridor" and len(seq) == n
    est = integrate_from_start(seq.data, np.tile([0.008, 0.0, 0.0], (n, 1)))
    assert len(est) == n - 3 and np.allclose(est[0], label[3]) and np.allclose(est[-1], label[-1])
    assert datasets.test_type_of({}, "/x/run3.mcap") == "other"
    assert datasets.test_type_of({"profile": "irregular"}, "/x/run3.mcap") == "C"


def test_padded_windows_end_at_each_sample():
    u = np.arange(5 * 8, dtype=float).reshape(5, 8)
    w = padded_windows(u, 3)
    assert w.shape == (5, 3, 8)
    assert np.array_equal(w[0], np.stack([u[0], u[0], u[0]])) and np.array_equal(w[4], u[2:5])

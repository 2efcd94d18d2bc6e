"""`odomlearn eval` on a user's own recordings: the label check's masks, data holes, outages, time windows.

The recordings are simulated drives written as fused MCAP files like `odomlearn import` writes them
(seq numbers on the 25 Hz grid, lost samples as missing seqs, the bag's source and grid in the
metadata), so the evaluation sees exactly what it sees for a real bag.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml

from odomlearn.common.io.fused import read_fused, read_metadata, to_arrays, write_fused
from odomlearn.common.learning.model import ModelConfig
from odomlearn.common.learning.online import LabelIntake
from odomlearn.common.odometry import metrics
from odomlearn.common.odometry.gyro_bias import GyroBiasEstimator
from odomlearn.common.odometry.label_check import label_masks
from odomlearn.common.sim.example_bag import make_example_bag
from odomlearn.common.sim.simulator import simulate
from odomlearn.common.wire.channels import DT
from odomlearn.common.wire.messages import FusedSample
from odomlearn.tools import bag_import
from odomlearn.tools.evaluation import datasets, outage
from odomlearn.tools.evaluation.methods import stream_pairs

LIMITS = (2.0, 4.0)
HOLE_S = 26.0  # a hole in every stream, as in a real recording whose logger stalled
STARTS = 4  # outage starts per test recording (each costs an online snapshot)


def _drive(seconds: float, seed: int):
    return simulate("session", seconds, seed=seed)


def _samples(tr, idx, labels=None):
    """FusedSamples of trace rows idx, with their own seq numbers and stamps (a hole: missing rows)."""
    labels = tr.label if labels is None else labels
    for i in idx:
        lab = tuple(float(v) for v in labels[i]) if tr.label_valid[i] else None
        yield FusedSample.from_row("jackal", 0, int(i), int(round(i * DT * 1e9)), tr.u[i], lab)


# ---------------------------------------------------------------------------------------------
# One implementation of the label rule: the array helper decides exactly as the online learner


def test_label_masks_equal_the_online_learners_decisions():
    tr = _drive(150.0, seed=11)
    n = len(tr)
    labels = tr.label.copy()
    a, b = int(60 / DT), int(80 / DT)  # VIO drifting in scale for 20 s, then a 0.5 m relocalisation jump
    rel = labels[a:b] - labels[a]
    labels[a:b] = labels[a] + np.concatenate([1.6 * rel[:, :2], rel[:, 2:]], axis=1)
    labels[b:, :2] += labels[b - 1, :2] - tr.label[b - 1, :2]
    labels[int(110 / DT) :, 0] += 0.5
    keep = np.ones(n, dtype=bool)
    keep[int(30 / DT) : int(30 / DT) + 8] = False  # 8 lost samples: the check restarts its stretches
    idx = np.flatnonzero(keep)
    samples = list(_samples(tr, idx, labels))
    cfg = ModelConfig()

    intake = LabelIntake(cfg, None, LIMITS)
    bias = GyroBiasEstimator()
    released, b_before = [], []
    for s in samples:
        b_before.append(bias.bias)
        released += intake.offer(s, bias)[1]

    data = to_arrays(samples)
    masks = label_masks(data.u, data.label, data.valid, seq=data.seq, t=data.t, limits=LIMITS, bias=GyroBiasEstimator())
    assert masks.bias is not None
    assert np.array_equal(masks.bias.applied, np.array(b_before))  # the same bias estimate, sample by sample
    assert masks.counts == dict(intake.check.counts)
    refused = sum(v for k, v in masks.counts.items() if k not in ("ok", "unknown"))
    assert refused > 100 and masks.counts.get("scale", 0) > 0 and masks.counts.get("jump", 0) > 0
    w, t = stream_pairs(data, cfg.T, masks.bias.compensated(data.u), keep=masks.taught)
    assert len(w) == len(released) > 0 and intake.rejected > 0
    assert np.allclose(w, np.stack([p[0] for p in released]), atol=1e-6)
    assert np.allclose(t, np.stack([p[1] for p in released]), atol=1e-6)
    # The refused stretch teaches nothing; the taken labels exclude its labels.
    assert not masks.taught[(data.seq >= a + 10) & (data.seq < b)].any()
    assert masks.taken.sum() < data.valid.sum()


# ---------------------------------------------------------------------------------------------
# Data holes: split, never integrated across; the outage protocol on the test recording


def test_split_at_holes_and_lost_samples(tmp_path):
    tr = _drive(20.0, seed=5)
    idx = np.concatenate([np.arange(0, 200), np.arange(210, 300)])
    path = tmp_path / "r.mcap"
    write_fused(str(path), _samples(tr, idx))
    seq = datasets.load_test(str(path))
    lost = datasets.lost_before(seq.data)
    assert lost.sum() == 10 and lost[200] == 10  # 0.4 s: bridged (that step covers 11 periods), not split
    pieces, holes, dropped = datasets.split_at_holes(seq, 0.5)
    assert [len(p) for p in pieces] == [290] and holes == [] and dropped == 0
    tr = _drive(60.0, seed=5)
    idx = np.concatenate([np.arange(0, 500), np.arange(500 + 650, len(tr))])
    write_fused(str(path), _samples(tr, idx))
    pieces, holes, dropped = datasets.split_at_holes(datasets.load_test(str(path)), 0.5)
    assert [len(p) for p in pieces] == [500, len(tr) - 1150] and [p.name for p in pieces] == ["r.1", "r.2"]
    assert (
        len(holes) == 1 and holes[0].gap_s == pytest.approx(HOLE_S) and holes[0].at_s == pytest.approx(500 * DT)
    )  # where it began
    assert pieces[1].data.t[0] == 0 and pieces[1].parent == "r"


def test_draw_trials_never_loops_without_a_valid_start():
    cfg = outage.RECORDINGS
    valid = np.ones(2000, dtype=bool)
    assert outage.fitting_durations(cfg, 2000) == (30, 60)
    lost = np.zeros(2000, dtype=np.int64)
    lost[::700] = 1  # a lost sample in every window of 60 s
    assert outage.draw_trials(cfg, 0, valid, lost, (30, 60)) == []
    trials = outage.draw_trials(cfg, 0, valid, None, (30, 60))
    assert len(trials) == cfg.per_session and all(125 <= t.t0 <= 2000 - 1 - 1500 for t in trials)


@pytest.fixture(scope="module")
def holed_eval(tmp_path_factory):
    """A 210 s drive, imported like a bag and cut in time: training = the first 70 s (20 s, a 26 s
    hole in every stream, 24 s), test = the rest (44 s, another 26 s hole, 70 s), same source and grid."""
    from odomlearn.tools.evaluation.cli import main

    root = tmp_path_factory.mktemp("recordings")
    tr = _drive(210.0, seed=21)
    n = len(tr)
    h = int(HOLE_S / DT)
    cut = int(70 / DT)
    train_idx = np.concatenate([np.arange(0, 500), np.arange(500 + h, cut)])
    test_idx = np.concatenate([np.arange(cut, cut + 1100), np.arange(cut + 1100 + h, n)])
    meta = {"source": "robot.bag", "grid_start_ns": "0"}
    write_fused(str(root / "train.mcap"), _samples(tr, train_idx), {**meta, "window_s": "0,70"})
    write_fused(str(root / "test.mcap"), _samples(tr, test_idx), {**meta, "window_s": "70,"})
    out = root / "report"
    argv = ["--train", str(root / "train.mcap"), "--test", str(root / "test.mcap"), "--out", str(out)]
    argv += ["--methods", "wheel", "ekf", "online", "--curve-every", "0", "--no-tum", "--no-progress"]
    argv += ["--outage-starts", str(STARTS), "--log-level", "WARNING"]
    assert main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    return tr, cut, h, res, (out / "report.md").read_text()


def test_no_method_integrates_across_a_hole(holed_eval):
    tr, cut, h, res, md = holed_eval
    assert [x["sequence"] for x in res["holes"]] == ["test"] and res["holes"][0]["gap_s"] == pytest.approx(HOLE_S)
    pieces = [t["name"] for t in res["tests"]]
    assert pieces == ["test.1", "test.2"]
    # What the robot drove during the hole: integrating across it would be off by about that.
    driven = float(metrics.path_length(tr.truth[cut + 1100 - 1 : cut + 1100 + h + 1])[-1])
    assert driven > 3.0
    for r in res["per_sequence"]:
        assert math.isfinite(r["mate_xy"]) and r["mate_xy"] < 0.25 * driven, r
    assert "Split at 1 data hole(s) longer than the bridge gap (0.5 s" in md and "test at 44.00 s (26.00 s lost)" in md
    # The training stream's hole: the EKF was tuned and the learner learned on both sides of it.
    assert res["fitted"]["ekf"]["n_windows"] >= 2 and res["fitted"]["online"]["steps"] > 0
    lab = res["labels_train"]
    assert lab["taken"] <= lab["valid"] and 0 < lab["taught"] <= lab["steps"]
    assert "label steps taught" in md


def test_outage_protocol_on_the_test_recording(holed_eval):
    _, _, _, res, md = holed_eval
    table, proto = res["outage"], res["outage_protocol"]
    assert list(table) == ["30", "60"]  # the 75 s piece holds 60 s outages, the 44 s one only 30 s
    assert proto["counts"] == {"30": 2 * STARTS, "60": STARTS}
    assert {n["session"]: n["durations"] for n in proto["too_short"]} == {
        "test.1": [60, 120, 300],
        "test.2": [120, 300],
    }
    for by in table.values():
        assert set(by) == {"wheel", "ekf", "prior", "online"}  # the prior is a row of the protocol always
        assert all(math.isfinite(v) and v >= 0 for r in by.values() for v in r.values())
    assert all(t["t0"] * DT >= outage.RECORDINGS.warmup_s for t in proto["trials"])
    assert all(o["steps"] > 0 for o in proto["online"])  # the learner went on learning on the recording
    assert all(s["continues"] for s in proto["sessions"]) and proto["against_truth"] is None
    assert "The same protocol on the 2 test recording(s)" in md and "Not run: test.1 (44 s): 60 s, 120 s, 300 s" in md
    assert "online median end-of-outage position error at 30 s below the better EKF's and the wheels'" in md


# ---------------------------------------------------------------------------------------------
# odomlearn import --start/--end: a time split of one bag


def test_import_time_window(tmp_path, capsys):
    ex = make_example_bag(tmp_path / "bag", "mcap", 12.0, seed=2)
    tm = tmp_path / "map.yaml"
    tm.write_text(yaml.safe_dump(ex.topic_map))
    parts = {}
    for name, window in (("a", ["--end", "5"]), ("b", ["--start", "5"])):
        dst = tmp_path / f"{name}.mcap"
        assert bag_import.main([str(ex.path), "--topic-map", str(tm), "-o", str(dst), *window]) == 0
        parts[name] = to_arrays(read_fused(str(dst)))
        assert read_metadata(str(dst))["window_s"] == ("0,5" if name == "a" else "5,")
    out = capsys.readouterr().out
    assert "the window to 5 s" in out and "the window from 5 s" in out
    a, b = parts["a"], parts["b"]
    assert len(a) == 125 and a.seq[-1] + 1 == b.seq[0]  # no sample shared, none lost between
    assert bag_import.main([str(ex.path), "--topic-map", str(tm), "-o", str(tmp_path / "c.mcap"), "--start", "50"]) == 2
    assert "no fused sample in the window [50, end) s" in capsys.readouterr().err


def test_a_missing_recording_is_one_line(tmp_path, capsys):
    from odomlearn.tools.evaluation.cli import main

    argv = ["--train", str(tmp_path / "none.mcap"), "--test", str(tmp_path), "--out", str(tmp_path / "r")]
    with pytest.raises(SystemExit) as exc:
        main(argv + ["--log-level", "WARNING"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"odomlearn eval: error: {tmp_path / 'none.mcap'}: no such file")
    assert not (tmp_path / "r").exists()  # nothing written before the check


def test_the_ekf_starts_a_recording_cut_in_motion_at_speed():
    """A test part cut from a drive in mid-turn: the EKF's velocity state comes from its first sample
    (as in tune_ekf's windows and the outage protocol), so its heading does not lag the turn."""
    from odomlearn.common.odometry.ekf import EkfNoise
    from odomlearn.tools.evaluation import methods, report

    tr = simulate("round", 30.0, seed=4)
    cut = int(10 / DT)
    data = to_arrays(_samples(tr, np.arange(cut, cut + int(5 / DT))))
    assert abs(data.u[0, 7]) > 0.2  # turning when the recording starts
    inp = methods.sequence_inputs(data)
    ekf = methods.EkfModel(EkfNoise(), 0.0, 0.5634, {}, "bias_compensated", "careful")
    _, gt, est = report.evaluation_pairs(data, methods.ekf_trajectory(inp, ekf))
    assert np.max(np.abs(est[:25, 2] - gt[:25, 2])) < 0.01  # the first second

"""What a lying VIO teaches the online learner, with and without the label check.

A simulated teleop drive (seed 1) is learned online as the trainer does (OnlineLearner, the
service's code path). After `--clean` minutes of healthy labels the VIO lies: for 40 s its motion is
scaled by 1.6 (a VIO drifting in scale, or a forger's plausible labels), then, after 60 s of healthy
labels, it freezes for 30 s (the same pose repeated while the wheels turn) — common/io/label_faults.
The learner's snapshot before the first fault, 64 s after it (the next snapshot the trainer would
publish: every 50 steps of 32 pairs) and 64 s after the freeze each predict an independent 5-minute
drive (seed 99). Reported per snapshot: the model's path ratio, Σ|predicted δ_xy| / Σ|true δ_xy| over
every sample of that drive (1 for a model that learned the true motion), and how many labelled
windows recorded while the robot moved inside each fault window were learned.

    python benchmarks/label_faults.py [--clean 10] [--seed 1]

Goal (docs/reliability.md): with the check, the path ratio after 40 s of 1.6× labels stays within
5 % of before; a frozen VIO for 30 s teaches nothing.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from odomlearn.common.io.label_faults import LabelFault, LabelFaults
from odomlearn.common.learning.config import ModelConfig
from odomlearn.common.learning.online import OnlineConfig, OnlineLearner
from odomlearn.common.learning.predictor import Predictor
from odomlearn.common.learning.windowing import make_windows
from odomlearn.common.odometry.gyro_bias import estimate_bias
from odomlearn.common.odometry.label_check import LabelCheckConfig
from odomlearn.common.odometry.robot import default_robot
from odomlearn.common.sim.simulator import simulate
from odomlearn.common.wire.channels import DT
from odomlearn.common.wire.messages import FusedSample

SNAPSHOT_S = 50 * 32 * DT  # the trainer publishes every 50 steps of 32 pairs: 64 s of labelled data


def path_ratio(snap, cfg: ModelConfig, drive) -> float:
    track = estimate_bias(drive.u, drive.label[:, 2], drive.label_valid)
    w = make_windows(track.compensated(drive.u), cfg.T)
    d = Predictor.from_snapshot(snap, expected=cfg, backend="onnx").predict_batch(w)
    true = np.linalg.norm(np.diff(drive.truth[:, :2], axis=0), axis=1)[cfg.T - 2 :]
    return float(np.sum(np.hypot(d[:, 0], d[:, 1])) / np.sum(true))


def run(check: bool, clean_s: float, seed: int, train, evaluate) -> dict:
    robot = default_robot()
    lim = robot.limits
    cfg = ModelConfig.for_robot(robot)
    learner = OnlineLearner(
        cfg,
        OnlineConfig(seed=0),
        check=LabelCheckConfig(enabled=check),
        limits=None if lim is None else (lim.v_max, lim.w_max),
    )
    scale = LabelFault(clean_s, 40.0, "scale", 1.6)
    freeze = LabelFault(clean_s + 100.0, 30.0, "freeze")
    faults = LabelFaults([scale, freeze])
    at = {"before": clean_s, "after 1.6x": scale.start + SNAPSHOT_S, "after freeze": freeze.start + SNAPSHOT_S}
    snaps, taught = {}, {"scale": 0, "freeze": 0}
    moving = np.abs(0.5 * (train.u[:, 0] + train.u[:, 1])) > 0.05
    hold = learner.intake.hold
    for i in range(len(train)):
        t = float(train.t[i])
        lab = tuple(float(v) for v in train.label[i]) if train.label_valid[i] else None
        lab = faults.label(t, lab)
        before = len(learner.pending)
        learner.add(FusedSample.from_row("r", 0, i, int(round((i + 1) * DT * 1e9)), train.u[i], lab))
        if len(learner.pending) > before:  # a pair released now was recorded `hold` samples ago
            k = i - hold
            for f, name in ((scale, "scale"), (freeze, "freeze")):
                if f.start <= k * DT < f.end and moving[k]:
                    taught[name] += 1
        learner.train_available()
        for name, when in at.items():
            if name not in snaps and t >= when:
                snaps[name] = learner.snapshot("r", len(snaps) + 1)
    ratios = {name: path_ratio(s, cfg, evaluate) for name, s in snaps.items()}
    moving_in = {
        name: int(np.sum(moving[int(f.start / DT) : int(f.end / DT)]))
        for f, name in ((scale, "scale"), (freeze, "freeze"))
    }
    return {"ratios": ratios, "taught": taught, "moving": moving_in, "labels": dict(learner.intake.check.counts)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clean", type=float, default=10.0, help="minutes of healthy labels before the faults")
    ap.add_argument("--seed", type=int, default=1, help="simulator seed of the training drive")
    args = ap.parse_args()
    clean_s = 60.0 * args.clean
    t0 = time.perf_counter()
    train = simulate("teleop", clean_s + 200.0, seed=args.seed)
    evaluate = simulate("teleop", 300.0, seed=99)
    for check in (False, True):
        r = run(check, clean_s, args.seed, train, evaluate)
        b = r["ratios"]["before"]
        line = ", ".join(f"{k} {v:.4f} ({100 * (v / b - 1):+.1f} %)" for k, v in r["ratios"].items())
        print(f"label check {'on ' if check else 'off'}: path ratio {line}")
        print(
            f"    moving labelled windows learned inside the 1.6x stretch: {r['taught']['scale']} of "
            f"{r['moving']['scale']}, inside the freeze: {r['taught']['freeze']} of {r['moving']['freeze']}; "
            f"verdicts {r['labels']}"
        )
    print(f"({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()

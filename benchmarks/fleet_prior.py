"""A new robot's first minutes: started from a fleet prior (`odomlearn trainer --init-from`) or from scratch.

For each new robot (a simulator seed): a donor robot of the same description (another seed) is
learned online for `--donor-minutes`, as the trainer does, and checkpointed. The new robot then
drives `--minutes` of teleop, learned online twice from its first sample, side by side: from
scratch, and from the donor's checkpoint (OnlineLearner.init_from). Its corrected odometry is what
inference would have published live: each step predicted by the snapshot out before it (a snapshot
every 50 optimiser steps, as the trainer publishes; before the first one, inference's kinematic
fallback, the gyro-wheel prior), its gyro compensated by the learner's own bias estimator, as the
snapshots carry. Scored against the simulator's truth over the whole stretch: SE_xy over 1, 2, 4 m
segments and the open-loop m-ATE_xy.

    python benchmarks/fleet_prior.py [--seeds 1 2 3] [--minutes 5] [--donor-minutes 30] [--json FILE]

About a minute a seed. Results: docs/fleet.md.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile

import numpy as np
from learner_steadiness import predictor_of  # the published model with its chosen heading, in one place

from odomlearn.common.learning.config import ModelConfig
from odomlearn.common.learning.online import OnlineConfig, OnlineLearner
from odomlearn.common.learning.predictor import Predictor
from odomlearn.common.learning.prior import prior_of
from odomlearn.common.odometry import se2
from odomlearn.common.odometry.gyro_bias import compensate
from odomlearn.common.odometry.metrics import mate, segment_error
from odomlearn.common.odometry.robot import default_robot
from odomlearn.common.sim.simulator import JackalSimulator
from odomlearn.common.wire.messages import FusedSample

log = logging.getLogger("benchmark.fleet_prior")
PUBLISH_EVERY = 50  # optimiser steps between snapshots: the trainer's default
DONOR_SEED = 500  # donors are seeds 500 + k: never a new robot's


def _published(learner: OnlineLearner) -> Predictor:
    return predictor_of(learner, learner.published_model())  # what a snapshot of it predicts


def _sample(i: int, u: np.ndarray, label: np.ndarray, valid: bool) -> FusedSample:
    lab = tuple(float(v) for v in label) if valid else None
    return FusedSample.from_row("jackal", 1, i, i * 40_000_000 + 1, u, lab)


def live_corrected(learner: OnlineLearner, tr, cfg: ModelConfig, fresh_snapshot: bool) -> tuple[np.ndarray, int]:
    """(N, 3) the step inference publishes at each sample, and the sample of the first snapshot."""
    T = cfg.T
    rows = np.zeros((len(tr), tr.u.shape[1]), dtype=np.float32)
    steps = np.zeros((len(tr), 3))
    pred = _published(learner) if fresh_snapshot else None  # a prior is out before the first sample
    first = 0 if pred is not None else -1
    last_pub = 0
    for i in range(len(tr)):
        assert learner.bias is not None
        rows[i] = compensate(tr.u[i], learner.bias.bias)
        if i >= T - 1:
            w = rows[i - T + 1 : i + 1][None]
            steps[i] = pred.predict_batch(w)[0] if pred is not None else prior_of(cfg, w)[0]
        learner.add(_sample(i, tr.u[i], tr.label[i], bool(tr.label_valid[i])))
        while learner.ready():
            learner.step()
            if learner.steps - last_pub >= PUBLISH_EVERY:
                last_pub = learner.steps
                pred = _published(learner)
                first = i if first < 0 else first
    return steps, first


def run_seed(seed: int, minutes: float, donor_minutes: float, workdir: str) -> dict:
    cfg = ModelConfig.for_robot(default_robot())
    donor = OnlineLearner(cfg, OnlineConfig(seed=seed))
    dtr = JackalSimulator("teleop", DONOR_SEED + seed).run(donor_minutes * 60.0)
    for i in range(len(dtr)):
        donor.add(_sample(i, dtr.u[i], dtr.label[i], bool(dtr.label_valid[i])))
        donor.train_available()
    path = os.path.join(workdir, f"donor{seed}.ckpt")
    donor.save_checkpoint(path, version=1)
    tr = JackalSimulator("teleop", seed).run(minutes * 60.0)
    out: dict = {"seed": seed, "donor_seed": DONOR_SEED + seed, "donor_steps": donor.steps}
    for arm in ("scratch", "fleet_prior"):
        learner = OnlineLearner(cfg, OnlineConfig(seed=seed))
        if arm == "fleet_prior":
            learner.init_from(path)
        d, first = live_corrected(learner, tr, cfg, fresh_snapshot=arm == "fleet_prior")
        T = cfg.T
        est = se2.integrate(tr.truth[T - 2], d[T - 1 :])
        gt = tr.truth[T - 2 :]
        se_xy, se_th = segment_error(gt, est, (1.0, 2.0, 4.0))
        m_xy, m_th = mate(gt, est)
        out[arm] = {
            "se_xy": float(se_xy),
            "se_theta": float(se_th),
            "mate_xy": float(m_xy),
            "mate_theta": float(m_th),
            "first_model_s": None if first < 0 else first * 0.04,
            "steps": learner.steps,
        }
        log.info("seed %d %s: %s", seed, arm, out[arm])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--minutes", type=float, default=5.0, help="the new robot's first minutes")
    ap.add_argument("--donor-minutes", type=float, default=30.0, help="the donor robot's training drive")
    ap.add_argument("--json", help="write every figure here")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    with tempfile.TemporaryDirectory() as d:
        results = [run_seed(s, args.minutes, args.donor_minutes, d) for s in args.seeds]
    print(f"\na new robot's first {args.minutes:g} min (corrected odometry as published live, vs truth):")
    print(f"{'seed':>4} {'arm':>12} {'SE_xy':>7} {'SE_θ':>7} {'m-ATE_xy':>8} {'first model':>11}")
    for r in results:
        for arm in ("scratch", "fleet_prior"):
            a = r[arm]
            first = "-" if a["first_model_s"] is None else f"{a['first_model_s']:.0f} s"
            print(f"{r['seed']:>4} {arm:>12} {a['se_xy']:>7.4f} {a['se_theta']:>7.4f} {a['mate_xy']:>8.3f} {first:>11}")
    for key in ("se_xy", "mate_xy"):
        s = np.median([r["scratch"][key] for r in results])
        f = np.median([r["fleet_prior"][key] for r in results])
        print(f"median {key}: scratch {s:.4f}, fleet prior {f:.4f} ({100 * (f - s) / s:+.1f} %)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "results": results}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""`odomlearn tune-ekf`: tune the EKF baseline's noise on training data only, write a JSON file.

By default the training data is the simulator's random teleoperation (a seed distinct from every
test and demo seed); the result is what deploy/ekf_jackal.json holds.
"""

from __future__ import annotations

import argparse
import json
import logging
import time

from odomlearn.common.runtime import zconf
from odomlearn.common.odometry.ekf import DEFAULT_TRACK_EFF, tune_ekf

log = logging.getLogger("odomlearn.tune_ekf")
TRAINING_SEED = 1000  # never used by a test sequence or the demo


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="odomlearn tune-ekf", description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("-o", "--output", default="deploy/ekf_jackal.json", help="JSON file to write")
    p.add_argument("--duration", type=float, default=1800.0, help="seconds of simulated teleoperation")
    p.add_argument("--seed", type=int, default=TRAINING_SEED, help="simulator seed of the training drive")
    p.add_argument("--track-eff", type=float, default=DEFAULT_TRACK_EFF, help="effective track width [m]")
    p.add_argument("--log-level", default="INFO")
    return p


def tune_to_dict(u, labels, valid, track_eff: float, source: dict) -> dict:
    noise, report = tune_ekf(u, labels, valid, track_eff=track_eff)
    return {"noise": noise.to_dict(), "track_eff": track_eff, "gyro_bias": float(report["gyro_bias"]),
            "source": source,
            "tuning": {k: report[k] for k in ("default_score", "best_score", "n_windows", "seconds") if k in report}}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    zconf.setup_logging(args.log_level)
    from odomlearn.common.sim.simulator import SIMULATOR_VERSION, simulate

    t0 = time.monotonic()
    trace = simulate("teleop", args.duration, seed=args.seed)
    log.info("simulated %d samples in %.1f s; tuning", len(trace.t), time.monotonic() - t0)
    out = tune_to_dict(trace.u, trace.label, trace.label_valid, args.track_eff,
                       {"kind": "simulator", "profile": "teleop", "seed": args.seed, "duration_s": args.duration,
                        "simulator_version": SIMULATOR_VERSION})
    with open(args.output, "w") as f:
        json.dump(out, f, indent=2)
        f.write("\n")
    log.info("wrote %s (score %.4f → %.4f)", args.output, out["tuning"].get("default_score", float("nan")),
             out["tuning"].get("best_score", float("nan")))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

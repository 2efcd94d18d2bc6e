"""`odomlearn demo` over several seeds: one drive is one sample, so how do the methods rank over five?

Runs the demo (its defaults: 30 simulated minutes of teleop at 8×, two dark rooms, every service a
real process over the embedded router) once per seed, one after the other, and prints each seed's
corrected, EKF and wheel rows of the final metrics table, each dark room's fused and corrected
end-of-outage errors, then the medians over the seeds and on how many seeds the corrected odometry
beats the EKF per column. A figure, not a test.

    python benchmarks/demo_seeds.py [--seeds 1 2 3 4 5] [--duration 1800] [--speed 8] [--json FILE]

About 5 minutes a seed. Results: docs/model.md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from demo_load import COLUMNS, OUTAGE, ROW  # the demo's output format, parsed in one place

SOURCES = ("corrected", "ekf", "wheel", "fused")


def run(seed: int, args) -> dict:
    run_dir = Path(tempfile.mkdtemp(prefix=f"demo-seed{seed}-"))
    cmd = [sys.executable, "-m", "odomlearn.tools.cli", "demo", "--seed", str(seed), "--run-dir", str(run_dir)]
    cmd += ["--duration", str(args.duration), "--speed", str(args.speed)]
    t0 = time.monotonic()
    p = subprocess.run(cmd, capture_output=True, text=True)
    (run_dir / "demo.out").write_text(p.stdout)
    if p.returncode != 0:
        raise SystemExit(f"seed {seed}: demo exited {p.returncode}:\n{p.stderr[-3000:]}")
    rows = {m.group(1): [float(x) for x in m.groups()[1:5]] for m in ROW.finditer(p.stdout)}
    outages = [[float(x) for x in m.groups()[1:]] for m in OUTAGE.finditer(p.stdout)]
    keep = next((ln.strip() for ln in p.stdout.splitlines() if "keep up" in ln or "kept up" in ln), "")
    return {"seed": seed, "rows": rows, "outages": outages, "keep": keep, "wall_s": time.monotonic() - t0}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--duration", type=float, default=1800.0, help="simulated seconds (the demo's default)")
    ap.add_argument("--speed", type=float, default=8.0, help="playback speed (the demo's default)")
    ap.add_argument("--json", help="write every figure here")
    args = ap.parse_args()
    res = []
    for seed in args.seeds:
        print(f"seed {seed}: running the demo ...", flush=True)
        r = run(seed, args)
        res.append(r)
        print(f"seed {seed} ({r['wall_s']:.0f} s; {r['keep']})")
        print(f"    {'source':10s} " + " ".join(f"{c:>9s}" for c in COLUMNS))
        for src in SOURCES:
            if src in r["rows"]:
                print(f"    {src:10s} " + " ".join(f"{v:9.3f}" for v in r["rows"][src]))
        for i, o in enumerate(r["outages"], 1):
            print(
                f"    dark room {i}: {o[0]:.1f} s, fused {o[2]:.3f} m / {o[3]:.3f} rad, "
                f"corrected {o[4]:.3f} m / {o[5]:.3f} rad"
            )
    print(f"\nmedian over seeds {', '.join(str(s) for s in args.seeds)}:")
    print(f"    {'source':10s} " + " ".join(f"{c:>9s}" for c in COLUMNS))
    for src in SOURCES:
        vals = [r["rows"][src] for r in res if src in r["rows"]]
        if vals:
            print(f"    {src:10s} " + " ".join(f"{v:9.3f}" for v in np.median(np.array(vals), axis=0)))
    wins = [sum(r["rows"]["corrected"][c] < r["rows"]["ekf"][c] for r in res) for c in range(len(COLUMNS))]
    counts = ", ".join(f"{c} {w}/{len(res)}" for c, w in zip(COLUMNS, wins))
    print(f"    corrected below the EKF on {counts} seeds")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "results": res}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

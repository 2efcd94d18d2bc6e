"""`odomlearn demo` on a quiet machine and beside CPU hogs, side by side in one run.

Runs the demo (its defaults unless given: 30 simulated minutes at 8×, two dark rooms) once with the
machine as it is and once with `--hogs` busy-looping processes beside it (two on a 2-core machine:
load average ≥ 4 with the demo's own processes), then prints, for each run, the corrected and fused
rows of the final table, each dark room's end-of-outage errors, the demo's keep-up line, inference's
sample counters (every received sample integrated?) and the load average, and the loaded/quiet
ratio of every figure. A figure, not a test: these machines are shared.

    python benchmarks/demo_load.py [--duration 1800] [--speed 8] [--hogs 2] [--order quiet,loaded]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROW = re.compile(r"^(corrected|wheel|ekf|fused)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+(\d+)\s+(\d+)$", re.M)
OUTAGE = re.compile(
    r"^  outage (\d+): +([\d.]+) s, +([\d.]+) m driven: fused ([\d.]+)/([\d.]+), .*corrected ([\d.]+)/([\d.]+)", re.M
)
SAMPLES = re.compile(r"samples admitted=(\d+) integrated=(\d+) late=(\d+) unpublished=(\d+) shed=(\d+)")
COLUMNS = ("SE_xy", "SE_th", "mATE_xy", "mATE_th")


def hog(stop) -> None:
    """One core's worth of busy work until stop is set."""
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x = (x * 1103515245 + 12345) & 0x7FFFFFFF


def run_demo(label: str, args, hogs: int) -> dict:
    stop = mp.Event()
    procs = [mp.Process(target=hog, args=(stop,), daemon=True) for _ in range(hogs)]
    for p in procs:
        p.start()
    time.sleep(2.0 if hogs else 0.0)
    run_dir = Path(tempfile.mkdtemp(prefix=f"demo-{label}-"))
    cmd = [
        sys.executable,
        "-m",
        "odomlearn.tools.cli",
        "demo",
        "--duration",
        str(args.duration),
        "--speed",
        str(args.speed),
    ]
    cmd += ["--run-dir", str(run_dir), "--no-ros2"] if args.no_ros2 else ["--run-dir", str(run_dir)]
    load0 = os.getloadavg()[0]
    t0 = time.monotonic()
    loads = []
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as p:
        while p.poll() is None:
            time.sleep(5.0)
            loads.append(os.getloadavg()[0])
        out, err = p.communicate()
    wall = time.monotonic() - t0
    stop.set()
    for q in procs:
        q.join(5)
    (run_dir / "demo.out").write_text(out)  # the whole table, as `make demo` prints it
    if p.returncode != 0:
        raise SystemExit(f"{label}: demo exited {p.returncode}:\n{err[-3000:]}")
    rows = {m.group(1): tuple(float(x) for x in m.groups()[1:5]) for m in ROW.finditer(out)}
    outages = [tuple(float(x) for x in m.groups()[1:]) for m in OUTAGE.finditer(out)]
    keep = next((ln for ln in out.splitlines() if "keep up" in ln or "kept up" in ln), "(no keep-up line)")
    inf = (run_dir / "inference.log").read_text()
    samples = SAMPLES.findall(inf)
    return {
        "label": label,
        "rows": rows,
        "outages": outages,
        "keep": keep.strip(),
        "samples": tuple(int(x) for x in samples[-1]) if samples else None,
        "wall": wall,
        "load": (load0, max(loads, default=load0)),
        "run_dir": str(run_dir),
    }


def show(r: dict) -> None:
    print(f"--- {r['label']}: wall {r['wall']:.0f} s, load average {r['load'][0]:.1f} at start, max {r['load'][1]:.1f}")
    print(f"    {'source':10s} " + " ".join(f"{c:>9s}" for c in COLUMNS))
    for src in ("corrected", "fused"):
        if src in r["rows"]:
            print(f"    {src:10s} " + " ".join(f"{v:9.3f}" for v in r["rows"][src]))
    for i, o in enumerate(r["outages"], 1):
        dur, dist, fxy, fth, cxy, cth = o
        print(f"    outage {i}: {dur:.1f} s, {dist:.1f} m: fused {fxy:.3f} m / {fth:.3f} rad, ", end="")
        print(f"corrected {cxy:.3f} m / {cth:.3f} rad")
    if r["samples"]:
        a, i, late, unpublished, shed = r["samples"]
        print(
            f"    inference: admitted {a}, integrated {i} ({'all' if a == i else 'NOT all'}), late {late}, "
            f"unpublished {unpublished}, shed {shed}"
        )
    print(f"    {r['keep']}")
    print(f"    run directory {r['run_dir']}")


def ratios(q: dict, lo: dict) -> None:
    print("--- loaded / quiet (1.00 = the same; goal: corrected and fused within 20 %)")
    for src in ("corrected", "fused"):
        a, b = q["rows"].get(src), lo["rows"].get(src)
        if a and b:
            print(f"    {src:10s} " + " ".join(f"{(y / x if x else float('nan')):9.2f}" for x, y in zip(a, b)))
    for i, (a, b) in enumerate(zip(q["outages"], lo["outages"]), 1):
        rxy, rth = (b[2] / a[2] if a[2] else float("nan")), (b[3] / a[3] if a[3] else float("nan"))
        print(f"    outage {i} fused end error xy {rxy:.2f}, θ {rth:.2f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=1800.0, help="simulated seconds (the demo's default)")
    ap.add_argument("--speed", type=float, default=8.0, help="playback speed (the demo's default)")
    ap.add_argument("--hogs", type=int, default=2, help="busy-looping processes beside the loaded run")
    ap.add_argument("--order", default="quiet,loaded", help="which run first (quiet,loaded or loaded,quiet)")
    ap.add_argument("--no-ros2", action="store_true", help="without the ROS 2 outputs")
    args = ap.parse_args()
    res = {}
    for label in args.order.split(","):
        print(f"running the demo {label} ...", flush=True)
        res[label] = run_demo(label, args, args.hogs if label == "loaded" else 0)
        show(res[label])
    ratios(res["quiet"], res["loaded"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

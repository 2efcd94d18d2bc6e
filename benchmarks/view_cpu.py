"""What `odomlearn view` costs beside a running system, and what it costs the system. Prints figures.

Starts `odomlearn up` (simulated Jackal at 1×: 25 Hz, four odometry sources, the samples, 1 Hz
metrics) with the view beside it (`--view`, web viewer served, `--save` on, no browser connected),
waits `--warmup` seconds, then measures the view process's CPU time over `--seconds` (user + system,
from psutil) and reads every service's shed counter from `odomlearn status` at the end. With
`--hogs N`, N busy-looping processes run beside it (the machine as a shared one is).

    python benchmarks/view_cpu.py [--seconds 60] [--warmup 20] [--hogs 0]

One line per figure: `view_cpu_25hz: X % of one core over N s (...)` and `shed: ...`.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import re
import signal
import subprocess
import sys
import tempfile
import time

import psutil

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

from demo_load import hog  # noqa: E402

ODOMLEARN = [sys.executable, "-m", "odomlearn.tools.cli"]
SHED = re.compile(r"^  (\w+)\s+yes\s+\d+\s+(\d+)", re.M)


def view_process(up: psutil.Process, timeout: float = 60.0) -> psutil.Process:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for p in up.children(recursive=True):
            try:
                if "odomlearn.tools.view" in " ".join(p.cmdline()):
                    return p
            except psutil.Error:
                continue
        time.sleep(0.5)
    raise SystemExit("the view did not start (see the up log)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="measuring window")
    ap.add_argument("--warmup", type=float, default=20.0, help="seconds after the view starts, not measured")
    ap.add_argument("--hogs", type=int, default=0, help="busy-looping processes beside it")
    args = ap.parse_args(argv)
    stop = mp.Event()
    hogs = [mp.Process(target=hog, args=(stop,), daemon=True) for _ in range(args.hogs)]
    for h in hogs:
        h.start()
    with tempfile.TemporaryDirectory() as tmp:
        rrd = os.path.join(tmp, "view.rrd")
        cmd = [*ODOMLEARN, "up", "--view", "--view-args", f"--viewer web --save {rrd}"]
        with open(os.path.join(tmp, "up.log"), "w") as log:
            up = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, start_new_session=True)
        try:
            view = view_process(psutil.Process(up.pid))
            time.sleep(args.warmup)
            load0 = os.getloadavg()[0]
            t0, c0 = time.monotonic(), sum(view.cpu_times()[:2])
            time.sleep(args.seconds)
            wall, cpu = time.monotonic() - t0, sum(view.cpu_times()[:2]) - c0
            load1 = os.getloadavg()[0]
            done = subprocess.run(
                [*ODOMLEARN, "status", "--timeout", "5"], capture_output=True, text=True, cwd=ROOT, timeout=90
            )
            status = done.stdout + done.stderr
            mem = view.memory_info().rss / 1e6
        finally:
            os.killpg(up.pid, signal.SIGINT)
            up.wait(60)
            stop.set()
        size = os.path.getsize(rrd) / 1e6 if os.path.exists(rrd) else 0.0
    print(
        f"view_cpu_25hz: {100.0 * cpu / wall:.1f} % of one core over {wall:.0f} s "
        f"(load {load0:.1f} → {load1:.1f}, {args.hogs} hogs, resident {mem:.0f} MB, .rrd {size:.1f} MB)"
    )
    shed = {name: int(n) for name, n in SHED.findall(status)}
    print("shed: " + (", ".join(f"{k} {v}" for k, v in shed.items()) or f"no status ({status.strip()[:200]})"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

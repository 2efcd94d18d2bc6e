"""`odomlearn status [--robot NAME|'*']`: one screen for an operator.

Which services are alive (liveliness tokens), what each has counted (accepted, rejected by reason,
shed, gaps), the snapshot each runs and its latency — `ros2 node list` — and, measured for
--window seconds, the rate of every stream — `ros2 topic hz`. For a wildcard (`--robot '*'`): one
line per robot first (services alive, the model inference runs, samples shed, model latency, the
corrected and fused SE_xy, time in outage), the worst first; `--detail` adds every robot's table.
"""

from __future__ import annotations

import collections
import sys
import threading
import time

import msgpack
import zenoh

from odomlearn.common.runtime import cli, zconf
from odomlearn.common.runtime.client import replies


def gather(session: zenoh.Session, prefix: str, robot: str, timeout: float = 2.0) -> dict:
    """{robot: {service: {"alive": bool, "status": dict | None}}} for one robot or a wildcard. The status
    query ends as soon as every service with a liveliness token has answered (a flood of queryables that
    never answer costs nothing then), else after timeout."""
    out: dict[str, dict[str, dict]] = collections.defaultdict(dict)
    for r in session.liveliness().get(f"{prefix}/{robot}/alive/*", timeout=timeout):
        if r.ok is not None:
            parts = str(r.ok.key_expr).split("/")
            out[parts[-3]][parts[-1]] = {"alive": True, "status": None}
    waiting = {(rb, name) for rb, services in out.items() for name in services}
    expected = bool(waiting)
    for sample in replies(session, f"{prefix}/{robot}/status/*", timeout):
        parts = str(sample.key_expr).split("/")
        try:
            body = msgpack.unpackb(sample.payload.to_bytes(), raw=False, strict_map_key=False)
        except Exception:  # a status answer is informative only: a bad one is shown as such
            body = {"counters": {"status:unreadable": 1}}
        out[parts[-3]].setdefault(parts[-1], {"alive": False})["status"] = body
        waiting.discard((parts[-3], parts[-1]))
        if expected and not waiting:
            break
    return out


def rates(session: zenoh.Session, prefix: str, robot: str, window: float) -> dict[tuple[str, str], float]:
    """Messages per second on every data key of the robot(s), counted for window seconds."""
    counts: collections.Counter[tuple[str, str]] = collections.Counter()
    lock = threading.Lock()
    n = len(prefix.split("/"))

    def on(sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        with lock:
            counts[(parts[n], "/".join(parts[n + 1 :]))] += 1

    subs = [
        session.declare_subscriber(f"{prefix}/{robot}/{k}", on)
        for k in ("sensors/fused", "odom/*", "metrics/se", "model/weights")
    ]
    time.sleep(window)  # counting messages over a fixed window is the measurement itself
    for s in subs:
        s.undeclare()
    with lock:
        return {k: v / window for k, v in counts.items()}


def summarize(counters: dict[str, int]) -> dict[str, str]:
    acc = sum(v for k, v in counters.items() if k.endswith(":accepted"))
    rej = {
        k.split(":rejected:", 1)[0] + "." + k.split(":rejected:", 1)[1]: v
        for k, v in counters.items()
        if ":rejected:" in k
    }
    shed = sum(v for k, v in counters.items() if k.endswith(":shed"))
    gaps = sum(v for k, v in counters.items() if k.endswith("gaps"))
    missing = sum(v for k, v in counters.items() if k.endswith("missing"))
    dropped = sum(v for k, v in counters.items() if ":dropped:" in k or "discarded" in k)
    return {
        "accepted": str(acc),
        "rejected": " ".join(f"{k}={v}" for k, v in sorted(rej.items())) or "0",
        "shed": str(shed + dropped),
        "gaps": f"{gaps} ({missing})",
    }


def snapshot_of(status: dict) -> str:
    snap = status.get("snapshot")
    if isinstance(snap, dict) and "version" in snap:
        s = f"v{snap['version']}"
        if snap.get("lineage"):
            s += f" {snap.get('trainer', status.get('trainer_key', ''))[:8]}/{snap['lineage'][:8]}"
        return s
    if status.get("model_unloaded"):
        return f"unloaded v{status['model_unloaded'].get('version')}"
    if "model_version" in status:
        return "none" if status["model_version"] < 0 else f"v{status['model_version']}"
    return "-"


def latency_of(status: dict) -> str:
    lat = status.get("model_latency")
    if isinstance(lat, dict) and lat.get("p50_ms") is not None:
        return f"{lat['p50_ms']:.2f}/{lat['p99_ms']:.2f} ms"
    return "-"


def render(state: dict, hz: dict[tuple[str, str], float], window: float) -> str:
    lines = []
    for robot in sorted(state):
        lines.append(f"robot {robot}")
        head = ("service", "alive", "accepted", "shed", "gaps(missing)", "snapshot", "model p50/p99", "rejected")
        rows = [head]
        for name in sorted(state[robot]):
            entry = state[robot][name]
            st = entry.get("status") or {}
            c = summarize(st.get("counters", {}))
            rows.append(
                (
                    name,
                    "yes" if entry.get("alive") else "NO",
                    c["accepted"],
                    c["shed"],
                    c["gaps"],
                    snapshot_of(st),
                    latency_of(st),
                    c["rejected"],
                )
            )
        widths = [max(len(r[i]) for r in rows) for i in range(len(head) - 1)]
        for r in rows:
            lines.append("  " + "  ".join(v.ljust(w) for v, w in zip(r[:-1], widths)) + "  " + r[-1])
        topics = sorted((k, v) for (rb, k), v in hz.items() if rb == robot)
        shown = ", ".join(f"{k} {v:.1f} Hz" for k, v in topics) or "nothing"
        lines.append(f"  streams over {window:g} s: {shown}")
    return "\n".join(lines) if lines else "no odomlearn service answered"


SERVICES = ("sensor_bridge", "trainer", "inference", "metrics")  # a robot's four; a recorder is optional


def _num(x) -> float | None:
    return float(x) if isinstance(x, (int, float)) and x == x else None


def fleet_rows(state: dict) -> list[dict]:
    """One row per robot, the worst first: fewest services alive, then most samples shed, then the
    highest corrected SE_xy."""
    rows = []
    for robot, services in state.items():
        alive = [n for n in SERVICES if services.get(n, {}).get("alive")]
        shed = sum(int(summarize((e.get("status") or {}).get("counters", {}))["shed"]) for e in services.values())
        inf = services.get("inference", {}).get("status") or {}
        met = services.get("metrics", {}).get("status") or {}
        se_all = met.get("se_xy")
        se: dict = se_all if isinstance(se_all, dict) else {}
        rows.append(
            {
                "robot": robot,
                "alive": alive,
                "missing": [n for n in SERVICES if n not in alive],
                "model": snapshot_of(inf).split(" ")[0] if inf else "-",
                "shed": shed,
                "latency": latency_of(inf),
                "se_corrected": _num(se.get("model")),  # the corrected odometry's source name (keys.ODOM_NAMES)
                "se_fused": _num(se.get("fused")),
                "outage_s": _num(met.get("outage_s")),
            }
        )
    rows.sort(key=lambda r: (-len(r["missing"]), -r["shed"], -(r["se_corrected"] or 0.0), r["robot"]))
    return rows


def render_fleet(state: dict) -> str:
    def f(x: float | None, fmt: str) -> str:
        return "-" if x is None else format(x, fmt)

    head = ("robot", "alive", "model", "shed", "model p50/p99", "SE_xy corrected", "SE_xy fused", "outage")
    rows = [head]
    for r in fleet_rows(state):
        alive = f"{len(r['alive'])}/{len(SERVICES)}" + (f" (no {', '.join(r['missing'])})" if r["missing"] else "")
        rows.append(
            (
                r["robot"],
                alive,
                r["model"],
                str(r["shed"]),
                r["latency"],
                f(r["se_corrected"], ".3f"),
                f(r["se_fused"], ".3f"),
                "-" if r["outage_s"] is None else f"{r['outage_s']:.1f} s",
            )
        )
    widths = [max(len(row[i]) for row in rows) for i in range(len(head))]
    return "\n".join("  ".join(v.ljust(w) for v, w in zip(row, widths)).rstrip() for row in rows)


def build_parser():
    p = cli.parser("odomlearn status", __doc__.splitlines()[0].split(": ", 1)[1])
    p.add_argument("--window", type=float, default=2.0, help="seconds to measure stream rates (0: skip)")
    p.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for answers")
    p.add_argument("--detail", action="store_true", help="with a wildcard --robot: every robot's table too")
    return p


def main(argv: list[str] | None = None) -> int:
    args = cli.parse_args(build_parser(), argv, zenoh_log="off")  # connect() says what a refusal means
    with cli.connect(zconf.config(args.mode, connect=args.connect, file=args.config, wait_for_router=False)) as s:
        state = gather(s, args.prefix, args.robot, args.timeout)
        hz = rates(s, args.prefix, args.robot, args.window) if args.window > 0 else {}
    if "*" in args.robot and state:
        print(render_fleet(state))
        if args.detail:
            print("\n" + render(state, hz, args.window))
    else:
        print(render(state, hz, args.window))
    return 0 if state else 1


if __name__ == "__main__":
    sys.exit(main())

"""`odomlearn import`: a ROS 1 / ROS 2 bag → a fused 25 Hz MCAP stream (common/io/fused.py format).

    odomlearn import BAG --propose > topic_map.yaml     # proposed mapping, what is missing
    odomlearn import BAG --topic-map topic_map.yaml -o fused.mcap
    odomlearn import BAG --topic-map topic_map.yaml -o test.mcap --start 90   # a time window only
    odomlearn import --make-example-bag example_bag     # a simulated Jackal bag with real quirks

Without --topic-map the proposal is printed (YAML on stdout) and used when it is complete.
A bad bag or map ends with one line on stderr and exit code 2. See docs/bags.md.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np
import yaml

from odomlearn.common.io import bags
from odomlearn.common.io.bags import BagError
from odomlearn.common.io.fused import FusedWriter
from odomlearn.common.odometry.robot import RobotDescription
from odomlearn.common.runtime import cli
from odomlearn.common.sim.example_bag import DEFECTS, LABEL_TOPICS, make_example_bag, with_defects
from odomlearn.common.wire.channels import DT

log = logging.getLogger("odomlearn.import")


# ----------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = cli.tool_parser("odomlearn import", __doc__.splitlines()[0])
    p.add_argument("path", nargs="?", help="ROS 2 bag folder, .mcap/.db3 file, or ROS 1 .bag file")
    p.add_argument("-o", "--output", help="fused MCAP file to write")
    p.add_argument("--topic-map", metavar="FILE", help="YAML or TOML topic map (default: the proposal)")
    p.add_argument("--propose", action="store_true", help="print the proposed topic map (YAML) and exit")
    p.add_argument("--robot", default="jackal", help="robot name in the samples")
    p.add_argument(
        "--start",
        type=float,
        default=None,
        metavar="S",
        help="write only the samples from S seconds after the first fused sample (the time of the log's gap lines)",
    )
    p.add_argument(
        "--end", type=float, default=None, metavar="S", help="write only the samples before S seconds (same clock)"
    )
    p.add_argument(
        "--no-check",
        action="store_true",
        help="import even what the physical consistency checks refuse (an inverted axis, swapped wheels, ...)",
    )
    cli.add_robot_description(p)
    g = p.add_argument_group("example bag")
    g.add_argument(
        "--make-example-bag",
        metavar="PATH",
        help="write a simulated Jackal bag with real-robot quirks to PATH and exit",
    )
    g.add_argument(
        "--example-format",
        choices=tuple(LABEL_TOPICS),
        default="mcap",
        help="mcap / db3: ROS 2 bag folder; bag: ROS 1 file",
    )
    g.add_argument("--example-duration", type=float, default=300.0, help="seconds of driving")
    g.add_argument("--example-seed", type=int, default=0, help="simulator seed")
    g.add_argument(
        "--example-defect",
        action="append",
        choices=tuple(DEFECTS),
        metavar="NAME",
        help="give the example bag a defect a real recording has (repeatable): "
        + "; ".join(f"{k}: {v[1]}" for k, v in DEFECTS.items()),
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = cli.parse_args(build_parser(), argv)
    try:
        return _run(args, cli.robot_from(args))
    except BagError as exc:
        print(f"odomlearn import: error: {exc}", file=sys.stderr)
        return 2


def _run(args, robot: RobotDescription) -> int:
    if args.make_example_bag:
        dest = Path(args.make_example_bag)
        if args.example_format == "bag" and dest.suffix != ".bag":
            dest = dest.with_suffix(".bag")
        if dest.exists():
            raise BagError(f"{dest} exists already, not overwriting")
        quirks = with_defects(args.example_defect or [])
        ex = make_example_bag(dest, args.example_format, args.example_duration, args.example_seed, quirks=quirks)
        defects = f", with {', '.join(args.example_defect)}" if args.example_defect else ""
        print(
            f"wrote {dest}: {args.example_duration:g} s of simulated Jackal driving ({args.example_format}{defects}); "
            f"the true topic map (compare with --propose):"
        )
        print(yaml.safe_dump(ex.topic_map, sort_keys=False, default_flow_style=None).rstrip())
        return 0
    if not args.path:
        raise BagError("give a bag PATH (or --make-example-bag PATH)")
    if not args.propose and not args.output:
        raise BagError("give -o OUTPUT.mcap (or --propose to only print the proposed topic map)")
    start, end = args.start, args.end
    if (start is not None and not start >= 0) or (end is not None and not end > (start or 0.0)):
        raise BagError(f"--start {start} / --end {end}: need 0 ≤ start < end (seconds after the first fused sample)")
    if args.propose:
        with bags.open_bag(args.path) as bag:
            prop = bags.propose(bag, robot)
        sys.stdout.write(prop.yaml())
        for m in prop.missing:
            print(f"odomlearn import: missing: {m}", file=sys.stderr)
        return 0 if prop.complete and not prop.blocking else 2
    fused, tm, desc = bags.fuse_bag(
        args.path, args.topic_map, robot, sys.stdout, "odomlearn import", log, check=not args.no_check
    )
    meta = {
        "source": str(args.path),
        "bag": desc,
        "topic_map": yaml.safe_dump(tm.model_dump(mode="json"), sort_keys=False),
        **fused.summary.as_dict(),
    }
    # The whole bag was fused (and checked: the consistency checks see all of it); a window keeps
    # the samples whose grid time is in [start, end) and their original seq numbers, so two windows
    # of one bag are a time split that never shares a sample.
    t = fused.seq * DT
    keep = np.ones(len(fused), dtype=bool)
    if start is not None:
        keep &= t >= start - 1e-9
    if end is not None:
        keep &= t < end - 1e-9
    if not keep.any():
        raise BagError(f"no fused sample in the window [{start or 0:g}, {end if end is not None else 'end'}) s")
    if start is not None or end is not None:
        meta["window_s"] = f"{start or 0.0:g},{'' if end is None else f'{end:g}'}"
    with FusedWriter(args.output, metadata=meta) as w:
        for s, k in zip(fused.samples(args.robot), keep):
            if k:
                w.write(s)
    span = (f" from {start or 0:g} s" if start is not None else "") + (f" to {end:g} s" if end is not None else "")
    print(
        f"wrote {args.output}: {int(keep.sum())} samples ({fused.summary.n_grid * DT:.1f} s on the 25 Hz grid"
        + (f", the window{span}" if span else "")
        + f"), {int(fused.valid[keep].sum())} with a valid label"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

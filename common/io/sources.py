"""Where fused samples come from: each source yields rows (t [s], u[8], label (x, y, θ) | None)."""

from __future__ import annotations

import logging
from collections.abc import Iterator

import numpy as np

from odomlearn.common.io.fusion import Row
from odomlearn.common.odometry import se2
from odomlearn.common.odometry.robot import RobotDescription
from odomlearn.common.sim.simulator import JackalParams, JackalSimulator

log = logging.getLogger(__name__)


def sim_rows(
    profile: str = "teleop",
    seed: int = 0,
    duration_s: float | None = None,
    chunk_s: float = 60.0,
    robot: RobotDescription | None = None,
    **params,
) -> Iterator[Row]:
    """The simulated robot, generated a chunk at a time (forever when duration_s is None); robot gives
    the simulator's nominal calibration (default: the Jackal's); params are further JackalParams
    fields (e.g. vio_outages)."""
    if robot is not None:
        params["robot"] = robot
    sim = JackalSimulator(profile=profile, seed=seed, params=JackalParams(**params) if params else None)
    done = 0.0
    while duration_s is None or done < duration_s - 1e-9:
        n = chunk_s if duration_s is None else min(chunk_s, duration_s - done)
        trace = sim.run(n)
        done += n
        for i in range(len(trace.t)):
            lab = se2.as_tuple(trace.label[i]) if trace.label_valid[i] else None
            yield float(trace.t[i]), trace.u[i], lab


class RecordedSource:
    """A finite recording on the 25 Hz grid: (seq, row) pairs, seq the grid index of the sample.

    Skipped samples (sensor gaps) leave holes in seq; the bridge publishes those numbers unchanged
    so that downstream services count the gap instead of seeing invented data.
    """

    def __init__(self, items: list[tuple[int, Row]], start_ns: int, description: str) -> None:
        self.items, self.start_ns, self.description = items, start_ns, description

    def __len__(self) -> int:
        return len(self.items)

    def rows(self, duration_s: float | None = None) -> Iterator[tuple[int, Row]]:
        for seq, row in self.items:
            if duration_s is not None and row[0] > duration_s + 1e-9:
                break
            yield seq, row


def bag_source(
    path: str, topic_map: str | None, robot: RobotDescription, out=None, check: bool = True
) -> RecordedSource:
    """A ROS 1/ROS 2 bag fused to 25 Hz and checked (bags.BagError on any problem, a physically
    inconsistent one included). Without a topic map the proposal is printed to out (YAML) and used
    when complete."""
    import sys

    from odomlearn.common.io.bags import fuse_bag

    fused, _, desc = fuse_bag(
        path, topic_map, robot, out or sys.stdout, "odomlearn bridge", logging.getLogger("odomlearn.bridge"), check
    )
    return RecordedSource(list(fused.rows()), fused.summary.grid_start_ns, desc)


def mcap_source(path: str, robot: RobotDescription | None = None, check: bool = True) -> RecordedSource:
    """A fused MCAP stream (odomlearn import, or the fused channel of odomlearn record), checked for
    physical consistency like a bag when a robot description is given."""
    from odomlearn.common.io.bags import BagError, check_fused
    from odomlearn.common.io.fused import read_fused, to_arrays

    try:
        samples = list(read_fused(path))
    except (OSError, ValueError) as exc:
        raise BagError(f"{path}: {exc}") from None
    except Exception as exc:  # the mcap reader raises its own types on corrupt files
        raise BagError(f"{path}: not a readable fused MCAP file: {' '.join(str(exc).split())[:200]}") from None
    if not samples:
        raise BagError(f"{path}: no fused samples on /odomlearn/fused")
    if check and robot is not None:
        check_fused(to_arrays(samples), None, robot, path, logging.getLogger("odomlearn.bridge"))
    start, seq0 = samples[0].stamp, samples[0].seq
    items = []
    for s in samples:
        items.append((s.seq - seq0, ((s.stamp - start) * 1e-9, np.array(s.u()), s.label_pose())))
    return RecordedSource(items, start, f"{path} ({len(samples)} fused samples)")

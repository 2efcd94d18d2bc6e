"""Where fused samples come from: each source yields rows (t [s], u[8], label (x, y, θ) | None)."""

from __future__ import annotations

import logging
from typing import Iterator

import numpy as np

from .simulator import JackalSimulator

log = logging.getLogger(__name__)
Row = tuple[float, np.ndarray, tuple[float, float, float] | None]


def sim_rows(profile: str = "teleop", seed: int = 0, duration_s: float | None = None,
             chunk_s: float = 60.0) -> Iterator[Row]:
    """The simulated Jackal, generated a chunk at a time (forever when duration_s is None)."""
    sim = JackalSimulator(profile=profile, seed=seed)
    done = 0.0
    while duration_s is None or done < duration_s - 1e-9:
        n = chunk_s if duration_s is None else min(chunk_s, duration_s - done)
        trace = sim.run(n)
        done += n
        for i in range(len(trace.t)):
            lab = tuple(float(v) for v in trace.label[i]) if trace.label_valid[i] else None
            yield float(trace.t[i]), trace.u[i], lab

"""The evaluation data: one training stream and a test set of sequences, all fused MCAP recordings.

By default both come from the simulator (common/sim/simulator.py) and are recorded with
common/io/fused.py into a cache folder, so a second run reads instead of simulating. Any recorded
fused MCAP (e.g. a real bag converted by `odomlearn import`) can replace either: the evaluation only
ever sees FusedSamples read back from MCAP files.

Default test set (the paper's Table 1 composition): 19 sequences of 60–280 s,
A round 7 sequences = 998 s, B infinite-shaped 5 = 668 s, C irregular 7 = 802 s (2468 s in all).
Seeds: training 1000 (as `odomlearn tune-ekf`), test sequence i (0-based, in the order below)
test_seed + i, i.e. 2000–2018: distinct from the training seed and from each other.
"""

from __future__ import annotations

import glob
import logging
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from odomlearn.common.io.fused import (
    FusedArrays,
    check_rate,
    from_arrays,
    read_fused,
    read_metadata,
    to_arrays,
    write_fused,
)
from odomlearn.common.wire.channels import DT
from odomlearn.common.wire.messages import FusedSample

log = logging.getLogger("odomlearn.eval.data")

TRAINING_SEED = 1000  # the seed tools/tune_ekf.py uses; never a test seed
TEST_SEED = 2000
TRAIN_SAMPLES = 156_579  # the paper's training stream
QUICK_TRAIN_SAMPLES = 4_500  # 3 minutes at 25 Hz

TYPE_PROFILES = {"A": "round", "B": "infinite", "C": "irregular"}
PROFILE_TYPES = {v: k for k, v in TYPE_PROFILES.items()}
TYPE_NAMES = {"A": "round", "B": "infinite-shaped", "C": "irregular"}

#: (test type, durations [s]): sums 998, 668 and 802 s as in the paper's Table 1; 60–280 s each.
#: B's first sequence is 60 s long: it is the one of the trajectory figures (the paper's Fig. 5
#: shows "about 60 s" of infinite-shaped driving).
FULL_TEST_SET: tuple[tuple[str, tuple[int, ...]], ...] = (
    ("A", (60, 90, 110, 128, 150, 180, 280)),
    ("B", (60, 100, 128, 160, 220)),
    ("C", (60, 80, 100, 112, 130, 140, 180)),
)
QUICK_TEST_SET: tuple[tuple[str, tuple[int, ...]], ...] = (("A", (40,)), ("B", (40,)), ("C", (40,)))


@dataclass
class TestSequence:
    name: str
    test_type: str  # "A", "B", "C" or another group name for imported recordings
    path: str
    data: FusedArrays
    meta: dict[str, str] = field(default_factory=dict)
    parent: str = ""  # the recording this piece was split from at a data hole ("" if it was not split)
    continues: bool = False  # a later window of the training recording (same bag and grid: the same power-up)

    @property
    def duration(self) -> float:
        """Seconds covered by the samples (N · DT for a 25 Hz stream)."""
        return len(self.data) * DT

    def __len__(self) -> int:
        return len(self.data)


@dataclass
class TrainingStream:
    path: str
    samples: list[FusedSample]  # in recording order: what the online learner consumes
    data: FusedArrays
    meta: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class SimSpec:
    """One simulated recording: what goes into the file name and the MCAP metadata."""

    name: str
    profile: str
    seed: int
    n_samples: int
    test_type: str = ""

    def metadata(self) -> dict[str, str]:
        from odomlearn.common.sim.simulator import SIMULATOR_VERSION

        return {
            "source": "simulator",
            "name": self.name,
            "profile": self.profile,
            "seed": str(self.seed),
            "n_samples": str(self.n_samples),
            "duration_s": f"{self.n_samples * DT:g}",
            "simulator_version": SIMULATOR_VERSION,
            "test_type": self.test_type,
            "written_by": "odomlearn eval",
        }


def training_spec(n_samples: int = TRAIN_SAMPLES, seed: int = TRAINING_SEED) -> SimSpec:
    return SimSpec(f"train_teleop_s{seed}_n{n_samples}", "teleop", seed, n_samples)


def test_specs(test_set=FULL_TEST_SET, seed: int = TEST_SEED) -> list[SimSpec]:
    specs: list[SimSpec] = []
    for test_type, durations in test_set:
        for k, d in enumerate(durations, start=1):
            s = seed + len(specs)
            prof = TYPE_PROFILES[test_type]
            specs.append(SimSpec(f"{test_type}{k:02d}_{prof}_s{s}_{d}s", prof, s, int(round(d / DT)), test_type))
    return specs


def _cached_ok(path: str, spec: SimSpec) -> bool:
    if not os.path.exists(path):
        return False
    try:
        meta = read_metadata(path)
    except Exception as exc:  # a torn file from an interrupted run
        log.warning("cache %s unreadable (%s): regenerating", path, exc)
        return False
    want = spec.metadata()
    keys = ("profile", "seed", "n_samples", "simulator_version")
    if any(meta.get(k) != want[k] for k in keys):
        log.info(
            "cache %s is for %s, want %s: regenerating",
            path,
            {k: meta.get(k) for k in keys},
            {k: want[k] for k in keys},
        )
        return False
    return True


def ensure_simulated(spec: SimSpec, folder: str, regenerate: bool = False, progress: bool = True) -> str:
    """Path of the MCAP recording of `spec` in `folder`, simulating and writing it if needed."""
    from odomlearn.common.sim.simulator import simulate

    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, spec.name + ".mcap")
    if not regenerate and _cached_ok(path, spec):
        return path
    # Half a sample of margin against rounding of duration / DT; keep exactly n_samples (the
    # simulator is chunk-invariant, so the first n samples do not depend on the margin).
    trace = simulate(spec.profile, (spec.n_samples + 0.5) * DT, seed=spec.seed)
    n = spec.n_samples
    if len(trace.t) < n:
        raise RuntimeError(f"simulator gave {len(trace.t)} samples for {spec.name}, expected {n}")
    samples = from_arrays(trace.t[:n], trace.u[:n], trace.label[:n], trace.label_valid[:n], robot="jackal")
    tmp = path + ".tmp"
    write_fused(
        tmp,
        tqdm(
            samples,
            total=n,
            desc=f"record {spec.name}",
            unit="sample",
            leave=False,
            disable=not progress,
            mininterval=1.0,
        ),
        spec.metadata(),
    )
    os.replace(tmp, path)  # a crash never leaves a half-written cache entry under the real name
    return path


def load_training(path: str, progress: bool = True) -> TrainingStream:
    meta = read_metadata(path)
    total = int(meta["n_samples"]) if meta.get("n_samples", "").isdigit() else None
    samples = list(
        tqdm(
            read_fused(path),
            total=total,
            desc="read training stream",
            unit="sample",
            disable=not progress,
            mininterval=1.0,
        )
    )
    if not samples:
        raise ValueError(f"{path}: no fused samples")
    data = to_arrays(samples)
    check_rate(data)
    log.info(
        "training stream %s: %d samples (%.0f s), %d with a valid label",
        path,
        len(data),
        len(data) * DT,
        int(data.valid.sum()),
    )
    return TrainingStream(path, samples, data, meta)


def test_type_of(meta: dict[str, str], path: str) -> str:
    """A, B, C from the metadata (test_type, else the simulator profile), else from a file name
    starting with A/B/C followed by a digit, '_' or '-'; 'other' if none applies."""
    if meta.get("test_type"):
        return meta["test_type"]
    if meta.get("profile") in PROFILE_TYPES:
        return PROFILE_TYPES[meta["profile"]]
    m = re.match(r"([ABC])[\d_\-]", os.path.basename(path))
    return m.group(1) if m else "other"


def load_test(path: str) -> TestSequence:
    meta = read_metadata(path)
    data = to_arrays(read_fused(path))
    if len(data) < 2:
        raise ValueError(f"{path}: fewer than 2 samples")
    if not data.valid.any():
        raise ValueError(f"{path}: no valid label: nothing to evaluate against")
    check_rate(data)
    name = meta.get("name") or os.path.splitext(os.path.basename(path))[0]
    return TestSequence(name, test_type_of(meta, path), path, data, meta)


def continues(train: TrainingStream, test: TestSequence) -> bool:
    """Whether a test recording is a later window of the training recording: imported from the same
    bag onto the same grid (`odomlearn import --start/--end`), its samples after the training's. Then
    it is the same power-up of the robot, and the gyro-bias estimate carries over."""
    same = all(train.meta.get(k) and train.meta.get(k) == test.meta.get(k) for k in ("source", "grid_start_ns"))
    return bool(same and len(train.data) and len(test.data) and int(test.data.seq[0]) > int(train.data.seq[-1]))


def samples_of(data: FusedArrays, robot: str = "eval") -> Iterator[FusedSample]:
    """The FusedSamples of a recording held as arrays (its own seq numbers and stamps): what the
    online learner consumes."""
    for i in range(len(data)):
        lab = (float(data.label[i, 0]), float(data.label[i, 1]), float(data.label[i, 2])) if data.valid[i] else None
        yield FusedSample.from_row(robot, 0, int(data.seq[i]), int(round(data.t[i] * 1e9)), data.u[i], lab)


def lost_before(data: FusedArrays) -> np.ndarray:
    """(N,) samples lost just before each sample (0 for the first): from the seq numbers, or from the
    stamps where they say more (a recording whose seq runs on across a hole in time)."""
    lost = np.zeros(len(data), dtype=np.int64)
    if len(data) > 1:
        by_seq = np.diff(data.seq) - 1
        by_time = np.rint(np.diff(data.t) / DT).astype(np.int64) - 1
        lost[1:] = np.maximum(np.maximum(by_seq, by_time), 0)
    return lost


@dataclass(frozen=True)
class Hole:
    """A data hole longer than the bridge gap in a test recording, where it was split."""

    sequence: str  # the recording
    at_s: float  # [s] from the recording's first sample to where the hole began
    gap_s: float  # [s] of lost samples (or a restarted stream: seq numbers that did not increase)
    restarted: bool = False


def split_at_holes(seq: TestSequence, max_gap_s: float) -> tuple[list[TestSequence], list[Hole], int]:
    """The pieces of a test recording between its data holes longer than max_gap_s (and restarts of
    its seq numbers), so that no method integrates across one: each piece starts again from its own
    first valid label. Returns (pieces, holes, pieces dropped: fewer than 2 samples or no valid label)."""
    d = seq.data
    lost = lost_before(d)
    restart = np.zeros(len(d), dtype=bool)
    restart[1:] = np.diff(d.seq) <= 0
    cut = np.flatnonzero((lost * DT > max_gap_s + 1e-9) | restart)
    if len(cut) == 0:
        return [seq], [], 0
    holes = [Hole(seq.name, float(d.t[i - 1]) + DT, float(lost[i] * DT), bool(restart[i])) for i in cut]
    pieces, dropped = [], 0
    bounds = [0, *cut.tolist(), len(d)]
    for k, (a, b) in enumerate(zip(bounds[:-1], bounds[1:]), start=1):
        if b - a < 2 or not d.valid[a:b].any():
            dropped += 1
            continue
        part = FusedArrays(t=d.t[a:b] - d.t[a], u=d.u[a:b], label=d.label[a:b], valid=d.valid[a:b], seq=d.seq[a:b])
        pieces.append(TestSequence(f"{seq.name}.{k}", seq.test_type, seq.path, part, seq.meta, seq.name, seq.continues))
    for h in holes:
        log.warning(
            "%s: %s at %.2f s: split there (no method integrates across a hole longer than %g s)",
            seq.name,
            "a restarted stream" if h.restarted else f"a hole of {h.gap_s:.2f} s",
            h.at_s,
            max_gap_s,
        )
    return pieces, holes, dropped


def expand_test_paths(items: list[str]) -> list[str]:
    paths: list[str] = []
    for it in items:
        if os.path.isdir(it):
            found = sorted(glob.glob(os.path.join(it, "*.mcap")))
            if not found:
                raise ValueError(f"no .mcap file in {it}")
            paths += found
        elif os.path.isfile(it):
            paths.append(it)
        else:
            raise ValueError(f"test input {it} is neither a file nor a folder")
    return paths

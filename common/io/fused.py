"""Fused streams on disk (MCAP) and in memory (arrays), one format for every tool.

MCAP layout: one channel, topic ``/odomlearn/fused``, message encoding ``json``, schema
``odomlearn.FusedSample`` (encoding ``jsonschema``, the pydantic model's JSON Schema), one message
per 25 Hz sample with log_time = publish_time = the sample stamp [ns]. JSON + JSON Schema is what
Foxglove plots without a plugin; zstd chunks keep a 156k-sample stream at a few MB. A metadata
record named ``odomlearn`` says where the stream came from (simulator profile, seed, version…).
Reading validates every message with pydantic, like a message from the network.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from odomlearn.common.wire.channels import DT
from odomlearn.common.wire.messages import FusedSample

log = logging.getLogger(__name__)
FUSED_TOPIC = "/odomlearn/fused"
SCHEMA_NAME = "odomlearn.FusedSample"
METADATA_NAME = "odomlearn"


def register_fused_channel(writer: Writer, with_schema: bool = True) -> int:
    """The fused channel on an MCAP writer (this file's FusedWriter, or a recorder's multi-topic file).

    without a schema: JSON messages with schema id 0, for readers that reject JSON Schema (rosbags).
    """
    schema = 0
    if with_schema:
        schema = writer.register_schema(SCHEMA_NAME, "jsonschema", json.dumps(FusedSample.model_json_schema()).encode())
    return writer.register_channel(FUSED_TOPIC, "json", schema, metadata={"schema_version": FusedSample.schema_id()})


def add_fused(writer: Writer, channel: int, s: FusedSample) -> None:
    writer.add_message(
        channel, log_time=s.stamp, publish_time=s.stamp, sequence=s.seq % 2**32, data=s.model_dump_json().encode()
    )


class FusedWriter:
    """Appends FusedSamples to an MCAP file; use as a context manager."""

    def __init__(self, path: str, metadata: dict[str, str] | None = None) -> None:
        self._f = open(path, "wb")  # noqa: SIM115 (closed in close())
        self._w = Writer(self._f, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="odomlearn")
        self._ch = register_fused_channel(self._w)
        if metadata:
            self._w.add_metadata(METADATA_NAME, {k: str(v) for k, v in metadata.items()})
        self.count = 0

    def write(self, s: FusedSample) -> None:
        add_fused(self._w, self._ch, s)
        self.count += 1

    def close(self) -> None:
        self._w.finish()
        self._f.close()

    def __enter__(self) -> FusedWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_fused(path: str, samples: Iterable[FusedSample], metadata: dict[str, str] | None = None) -> int:
    with FusedWriter(path, metadata) as w:
        for s in samples:
            w.write(s)
        return w.count


def read_fused(path: str, topic: str = FUSED_TOPIC) -> Iterator[FusedSample]:
    """Every sample of the file, validated; raises ValueError naming the first bad message."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        for i, (_schema, _channel, message) in enumerate(reader.iter_messages(topics=[topic])):
            try:
                yield FusedSample.model_validate_json(message.data)
            except ValueError as exc:
                raise ValueError(f"{path}: message {i} on {topic} is not a valid FusedSample: {exc}") from None


def read_metadata(path: str) -> dict[str, str]:
    with open(path, "rb") as f:
        for m in make_reader(f).iter_metadata():
            if m.name == METADATA_NAME:
                return dict(m.metadata)
    return {}


@dataclass
class FusedArrays:
    """A fused stream as arrays: what the offline evaluation and the EKF tuning work on."""

    t: np.ndarray  # (N,) s since the first sample
    u: np.ndarray  # (N, 8) CHANNELS order
    label: np.ndarray  # (N, 3); rows of invalid labels hold the last valid pose (or 0)
    valid: np.ndarray  # (N,) bool
    seq: np.ndarray  # (N,) int

    def __len__(self) -> int:
        return len(self.t)


def to_arrays(samples: Iterable[FusedSample]) -> FusedArrays:
    rows = list(samples)
    n = len(rows)
    u = np.array([s.u() for s in rows], dtype=np.float64).reshape(n, 8)
    label = np.zeros((n, 3))
    valid = np.zeros(n, dtype=bool)
    last = np.zeros(3)
    for i, s in enumerate(rows):
        if s.label_valid and s.label is not None:
            last = np.array([s.label.x, s.label.y, s.label.theta])
            valid[i] = True
        label[i] = last
    stamps = np.array([s.stamp for s in rows], dtype=np.int64)
    t = (stamps - stamps[0]) * 1e-9 if n else np.zeros(0)
    return FusedArrays(t=t, u=u, label=label, valid=valid, seq=np.array([s.seq for s in rows], dtype=np.int64))


def from_arrays(
    t: np.ndarray,
    u: np.ndarray,
    label: np.ndarray,
    valid: np.ndarray,
    *,
    robot: str = "jackal",
    stream: int = 0,
    start_ns: int = 0,
) -> Iterator[FusedSample]:
    """Samples of a recording held as arrays (e.g. a SimTrace: trace.t, trace.u, trace.label, trace.label_valid)."""
    for i in range(len(t)):
        lab = tuple(label[i]) if valid[i] else None
        yield FusedSample.from_row(robot, stream, i, start_ns + int(round(t[i] * 1e9)), u[i], lab)


def check_rate(arr: FusedArrays, tolerance: float = 0.25) -> None:
    """Raises ValueError if the stream is not a 25 Hz sequence (what the model was built for)."""
    if len(arr) > 1:
        dt = np.diff(arr.t)
        if np.median(dt) < DT * (1 - tolerance) or np.median(dt) > DT * (1 + tolerance):
            raise ValueError(f"median sample period {np.median(dt) * 1e3:.1f} ms, expected {DT * 1e3:.0f} ms")

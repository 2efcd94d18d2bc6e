"""The messages on the wire, as pydantic models: every network input is validated against these.

Payloads are msgpack maps of these fields (see common/codec.py and docs/messages.md); the schema
name and version travel in the Zenoh encoding, e.g. ``application/msgpack;FusedSample/v1``.
Floats must be finite everywhere (``allow_inf_nan=False``) and physically plausible where a bound
is cheap to state: a NaN or a 1e30 never reaches the model.
"""

from __future__ import annotations

import math
from typing import Annotated, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from odomlearn.common.wire.keys import ODOM_SOURCES, check_chunk

# Generous physical bounds for a ground robot; anything beyond is a broken sensor or a forgery.
Speed = Annotated[float, Field(ge=-20.0, le=20.0)]  # m/s
Accel = Annotated[float, Field(ge=-200.0, le=200.0)]  # m/s²
Rate = Annotated[float, Field(ge=-50.0, le=50.0)]  # rad/s
Coord = Annotated[float, Field(ge=-1e6, le=1e6)]  # m
Angle = Annotated[float, Field(ge=-10.0, le=10.0)]  # rad; producers send wrapped angles
NonNeg = Annotated[int, Field(ge=0, le=2**63 - 1)]
OdomSource = Literal[ODOM_SOURCES]  # type: ignore[valid-type]  # "model", "wheel", "ekf" (keys.ODOM_NAMES)
Metric = Annotated[float, Field(ge=0.0, le=1e9)] | None  # None while not enough data


class Message(BaseModel):
    """Base of every wire message: strict, finite, unknown fields rejected."""

    # strict: a string or a boolean is never coerced into a number (v_l "0.1", seq true are rejected);
    # an integer is still accepted where a float is expected (JSON and msgpack encoders write 0, not 0.0).
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True, strict=True)
    SCHEMA: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 4096

    @classmethod
    def schema_id(cls) -> str:
        return f"{cls.SCHEMA}/v{cls.VERSION}"

    @field_validator("robot", check_fields=False)
    @classmethod
    def _robot_is_key_chunk(cls, v: str) -> str:
        return check_chunk(v, "robot")


STRICT = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True, strict=True)


class Pose2D(BaseModel):
    model_config = STRICT
    x: Coord
    y: Coord
    theta: Angle


class FusedSample(Message):
    """One 25 Hz sample: wheel velocities and IMU in base_link (REP-103), optional VIO label."""

    SCHEMA: ClassVar[str] = "FusedSample"
    robot: str
    stream: NonNeg = 0  # random per publisher start: a new stream restarts the sequence check
    seq: NonNeg
    stamp: NonNeg  # sensor time, ns
    v_l: Speed
    v_r: Speed
    ax: Accel
    ay: Accel
    az: Accel
    wx: Rate
    wy: Rate
    wz: Rate
    label: Pose2D | None = None  # VIO pose in the odom frame (start pose = origin)
    label_valid: bool = False

    @model_validator(mode="after")
    def _label_present_if_valid(self) -> FusedSample:
        if self.label_valid and self.label is None:
            raise ValueError("label_valid is true but no label pose is given")
        return self

    def label_pose(self) -> tuple[float, float, float] | None:
        """The label as (x, y, θ), or None when it is not valid."""
        if not self.label_valid or self.label is None:
            return None
        return (self.label.x, self.label.y, self.label.theta)

    def u(self) -> tuple[float, ...]:
        """The 8 model channels in common.channels.CHANNELS order."""
        return (self.v_l, self.v_r, self.ax, self.ay, self.az, self.wx, self.wy, self.wz)

    @classmethod
    def from_row(
        cls, robot: str, stream: int, seq: int, stamp: int, u, label: tuple[float, float, float] | None
    ) -> FusedSample:
        """From the 8 channels in CHANNELS order and an optional label pose (None = invalid)."""
        return cls(
            robot=robot,
            stream=stream,
            seq=seq,
            stamp=stamp,
            v_l=float(u[0]),
            v_r=float(u[1]),
            ax=float(u[2]),
            ay=float(u[3]),
            az=float(u[4]),
            wx=float(u[5]),
            wy=float(u[6]),
            wz=float(u[7]),
            label=None if label is None else Pose2D(x=float(label[0]), y=float(label[1]), theta=float(label[2])),
            label_valid=label is not None,
        )


DTYPES = {"<f4": 4, "<f8": 8}


class Tensor(BaseModel):
    model_config = STRICT
    name: Annotated[str, Field(min_length=1, max_length=200)]
    dtype: Literal["<f4", "<f8"]
    shape: Annotated[list[Annotated[int, Field(ge=0, le=1 << 24)]], Field(max_length=8)]
    data: bytes

    @model_validator(mode="after")
    def _length_matches_shape(self) -> Tensor:
        n = math.prod(self.shape) * DTYPES[self.dtype]
        if n != len(self.data):
            raise ValueError(f"tensor {self.name}: {len(self.data)} bytes, shape {self.shape} needs {n}")
        return self


FloatList = list[Annotated[float, Field(ge=-1e9, le=1e9)]]


class Normalization(BaseModel):
    """Model input/target standardisation: x_norm = (x − mean) / std."""

    model_config = STRICT
    input_mean: Annotated[FloatList, Field(min_length=1, max_length=64)]
    input_std: Annotated[FloatList, Field(min_length=1, max_length=64)]
    target_mean: Annotated[FloatList, Field(min_length=3, max_length=3)]
    target_std: Annotated[FloatList, Field(min_length=3, max_length=3)]

    @model_validator(mode="after")
    def _consistent(self) -> Normalization:
        if len(self.input_mean) != len(self.input_std):
            raise ValueError("input_mean and input_std differ in length")
        if min(self.input_std + self.target_std) <= 0.0:
            raise ValueError("standard deviations must be positive")
        return self


class WeightSnapshot(Message):
    """A complete, self-describing model: architecture, normalisation, raw tensors, a probe, checksum.

    v2 added the probe: raw input windows and the δx the trainer's torch model gave on them, which a
    receiver reproduces with its own backend before using the model (common/learning/snapshot.py).
    v3 added the trainer's identity (key id, lineage) and its Ed25519 signature over every other field
    (common/wire/signing.py): a field added later is signed without more code.
    """

    SCHEMA: ClassVar[str] = "WeightSnapshot"
    VERSION: ClassVar[int] = 3
    MAX_BYTES: ClassVar[int] = 8 * 1024 * 1024
    robot: str
    version: NonNeg  # increases with every published snapshot
    step: NonNeg  # optimiser steps taken
    samples_seen: NonNeg
    created: NonNeg  # wall clock, ns
    arch: dict[str, int | float | str]
    norm: Normalization
    tensors: Annotated[list[Tensor], Field(min_length=1, max_length=1000)]
    probe: Tensor  # (P, T, C) "<f4": raw windows (common/learning/snapshot.probe_windows)
    probe_output: Tensor  # (P, 3) "<f8": δx [m, m, rad] of the trainer's torch model on the probe
    checksum: Annotated[str, Field(pattern=r"^sha256:[0-9a-f]{64}$")]
    trainer: Annotated[str, Field(pattern=r"^([0-9a-f]{16})?$")] = ""  # signer's key id ("" unsigned)
    lineage: Annotated[str, Field(pattern=r"^([0-9a-f]{16})?$")] = ""  # training run: versions count within it
    signature: Annotated[bytes, Field(min_length=64, max_length=64)] | None = None  # Ed25519


class Odometry(Message):
    """An odometry estimate in the odom frame (nav_msgs/Odometry-like, planar)."""

    SCHEMA: ClassVar[str] = "Odometry"
    robot: str
    stream: NonNeg = 0  # stream id of the FusedSample it was computed from
    seq: NonNeg  # seq of that FusedSample
    stamp: NonNeg  # ns, stamp of that sample
    source: OdomSource
    fallback: bool = False  # model stream only: true while no snapshot is loaded (wheel odometry)
    model_version: int = Field(default=-1, ge=-1)
    pose: Pose2D
    delta: Pose2D  # this step's δx in the previous pose's frame
    covariance: Annotated[FloatList, Field(min_length=9, max_length=9)] | None = None  # (x, y, θ) row-major
    frame_id: str = "odom"
    child_frame_id: str = "base_link"


class SourceMetrics(BaseModel):
    model_config = STRICT
    se_xy: Metric = None  # m, rolling window
    se_theta: Metric = None  # rad, rolling window
    mate_xy: Metric = None  # m, since start
    mate_theta: Metric = None  # rad, since start
    n_window: NonNeg = 0  # poses in the rolling window
    n_segments: NonNeg = 0  # segments averaged in the rolling SE
    n_total: NonNeg = 0  # poses since start (m-ATE)


class MetricsReport(Message):
    SCHEMA: ClassVar[str] = "MetricsReport"
    MAX_BYTES: ClassVar[int] = 65536
    robot: str
    seq: NonNeg
    stamp: NonNeg  # ns, sensor time of the newest sample used
    window_s: Annotated[float, Field(gt=0, le=1e6)]
    segment_lengths: Annotated[list[Annotated[float, Field(gt=0, le=1e5)]], Field(min_length=1, max_length=32)]
    sources: dict[OdomSource, SourceMetrics]
    model_version: int = Field(default=-1, ge=-1)

"""The messages on the wire, as pydantic models: every network input is validated against these.

Payloads are msgpack maps of these fields (see common/wire/codec.py and docs/messages.md); the schema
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
OdomSource = Literal[ODOM_SOURCES]  # type: ignore[valid-type]  # "model", "wheel", "ekf", "fused" (keys.ODOM_NAMES)
DrivenBy = Literal["vio", "learned", "wheel"]  # what moves the fused odometry (common/odometry/fused.py)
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
        """The 8 model channels in common/wire/channels.CHANNELS order."""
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


#: Largest variances a covariance may state: positions within the Coord bound, a heading beyond
#: π² is simply unknown (producers cap it there, common/odometry/error_model.cap_heading).
MAX_VAR_XY = 1e12  # m²
MAX_VAR_THETA = 10.0  # rad²


def check_covariance(values: list[float]) -> list[float]:
    """A 3×3 (x, y, θ) covariance, row-major: symmetric, variances within bounds, positive
    semi-definite (every principal minor ≥ 0, to rounding). Plain floats: every receiver runs this on
    every odometry message."""
    xx, xy, xt, yx, yy, yt, tx, ty, tt = values
    for a, b in ((xy, yx), (xt, tx), (yt, ty)):
        if abs(a - b) > 1e-9 * max(abs(a), abs(b)) + 1e-15:
            raise ValueError("covariance is not symmetric")
    if xx < 0.0 or yy < 0.0 or tt < 0.0:
        raise ValueError("covariance has a negative variance")
    if xx > MAX_VAR_XY or yy > MAX_VAR_XY or tt > MAX_VAR_THETA:
        raise ValueError(f"covariance variances beyond {MAX_VAR_XY:g} m² / {MAX_VAR_THETA:g} rad²")
    s = max(xx, yy, tt, 1e-6)  # scale of the rounding tolerance
    m2 = (xx * yy - xy * xy, xx * tt - xt * xt, yy * tt - yt * yt)
    det = xx * (yy * tt - yt * yt) - xy * (xy * tt - yt * xt) + xt * (xy * yt - yy * xt)
    if min(m2) < -1e-9 * s * s or det < -1e-9 * s * s * s:
        raise ValueError("covariance is not positive semi-definite")
    return values


Covariance3 = Annotated[list[Annotated[float, Field(ge=-MAX_VAR_XY, le=MAX_VAR_XY)]], Field(min_length=9, max_length=9)]


class Odometry(Message):
    """An odometry estimate in the odom frame (nav_msgs/Odometry-like, planar). v2: every source
    carries a pose covariance; the fused source says what drives it, since when VIO is missing, and
    the correction still pending."""

    SCHEMA: ClassVar[str] = "Odometry"
    VERSION: ClassVar[int] = 2
    robot: str
    stream: NonNeg = 0  # stream id of the FusedSample it was computed from
    seq: NonNeg  # seq of that FusedSample
    stamp: NonNeg  # ns, stamp of that sample
    source: OdomSource
    fallback: bool = False  # model: this step's δ came from the wheels; fused: driven by the wheels
    model_version: int = Field(default=-1, ge=-1)
    pose: Pose2D
    delta: Pose2D  # this step's motion in the previous pose's frame (fused: without the correction)
    covariance: Covariance3  # (x, y, θ) row-major, of the pose in odom
    driven_by: DrivenBy | None = None  # fused only: vio, learned or wheel
    vio_age: Annotated[float, Field(ge=0.0, le=1e7)] | None = None  # fused only: s since the last good VIO pose
    correction_pending: Pose2D | None = None  # fused only, while VIO drives it: fused − VIO still to remove
    frame_id: str = "odom"
    child_frame_id: str = "base_link"

    @field_validator("covariance")
    @classmethod
    def _covariance(cls, v: list[float]) -> list[float]:
        return check_covariance(v)

    @model_validator(mode="after")
    def _fields_of_the_source(self) -> Odometry:
        fused = self.source == "fused"
        if fused != (self.driven_by is not None):
            raise ValueError("driven_by is set exactly on fused odometry")
        if not fused and (self.vio_age is not None or self.correction_pending is not None):
            raise ValueError("vio_age and correction_pending belong to fused odometry")
        if fused and (self.driven_by == "vio") != (self.correction_pending is not None):
            raise ValueError("correction_pending is given exactly while VIO drives the fused odometry")
        if fused and self.driven_by == "vio" and self.vio_age != 0.0:
            raise ValueError("a VIO-driven fused pose has vio_age 0")
        if fused and self.fallback != (self.driven_by == "wheel"):
            raise ValueError("fused odometry is a fallback exactly when the wheels drive it")
        if self.fallback and self.source not in ("model", "fused"):
            raise ValueError("only the corrected and the fused odometry have a fallback")
        return self


class SourceMetrics(BaseModel):
    model_config = STRICT
    se_xy: Metric = None  # m, rolling window
    se_theta: Metric = None  # rad, rolling window
    mate_xy: Metric = None  # m, since start
    mate_theta: Metric = None  # rad, since start
    n_window: NonNeg = 0  # poses in the rolling window
    n_segments: NonNeg = 0  # segments averaged in the rolling SE
    n_total: NonNeg = 0  # poses since start (m-ATE)


class OutageError(BaseModel):
    """One source's error against the first VIO pose after an outage."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)
    xy: Annotated[float, Field(ge=0.0, le=1e7)]  # m
    theta: Annotated[float, Field(ge=0.0, le=math.pi)]  # rad, |wrapped|
    nees: Metric = None  # (x, y, θ) error² normalised by the source's covariance (3 DOF)


class OutageReport(BaseModel):
    """One VIO outage as the fused odometry lived it: not driven by VIO from start to end."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)
    start: NonNeg  # ns, stamp of its first sample not driven by VIO
    end: NonNeg  # ns, stamp of the first VIO pose after it
    duration_s: Annotated[float, Field(ge=0.0, le=1e7)]
    distance_m: Annotated[float, Field(ge=0.0, le=1e7)]  # driven meanwhile (fused odometry's path)
    errors: dict[OdomSource, OutageError]  # at `end`


class MetricsReport(Message):
    """v2: the fused source, and the outages (time in outage, the error of every source at each end)."""

    SCHEMA: ClassVar[str] = "MetricsReport"
    VERSION: ClassVar[int] = 2
    MAX_BYTES: ClassVar[int] = 65536
    robot: str
    seq: NonNeg
    stamp: NonNeg  # ns, sensor time of the newest sample used
    window_s: Annotated[float, Field(gt=0, le=1e6)]
    segment_lengths: Annotated[list[Annotated[float, Field(gt=0, le=1e5)]], Field(min_length=1, max_length=32)]
    sources: dict[OdomSource, SourceMetrics]
    model_version: int = Field(default=-1, ge=-1)
    outage_s: Annotated[float, Field(ge=0.0, le=1e9)] = 0.0  # time the fused odometry was not driven by VIO
    n_outages: NonNeg = 0  # outages that ended, any length
    outage_min_s: Annotated[float, Field(ge=0.0, le=1e6)] = 0.0  # outages listed are at least this long
    outages: Annotated[list[OutageReport], Field(max_length=64)] = []  # the latest, oldest first

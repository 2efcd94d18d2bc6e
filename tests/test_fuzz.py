"""Property-based fuzzing of the codec and every wire message (hypothesis).

Properties: any bytes, any msgpack value and any one-field mutation of a valid message either decode
to a message whose every float is finite and within its bounds, or raise DecodeError with a known
reason — never another exception; valid messages round-trip exactly; no string or boolean is ever
coerced into a number.
"""

from __future__ import annotations

import math

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from odomlearn.common.wire import codec
from odomlearn.common.wire.messages import (
    FusedSample,
    MetricsReport,
    Normalization,
    Odometry,
    OutageError,
    OutageReport,
    Pose2D,
    SourceMetrics,
    Tensor,
    WeightSnapshot,
)

MODELS = (FusedSample, Odometry, MetricsReport, WeightSnapshot)
REASONS = {"too_large", "wrong_schema", "not_msgpack", "not_a_map", "invalid"}
FUZZ = settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])

robot = st.sampled_from(["jackal", "r", "husky_2", "a.b-c"])
u63 = st.integers(0, 2**63 - 1)


def fl(lo: float, hi: float):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


pose = st.builds(Pose2D, x=fl(-1e6, 1e6), y=fl(-1e6, 1e6), theta=fl(-10, 10))
fused = st.builds(
    FusedSample,
    robot=robot,
    stream=u63,
    seq=u63,
    stamp=u63,
    v_l=fl(-20, 20),
    v_r=fl(-20, 20),
    ax=fl(-200, 200),
    ay=fl(-200, 200),
    az=fl(-200, 200),
    wx=fl(-50, 50),
    wy=fl(-50, 50),
    wz=fl(-50, 50),
    label=pose,
    label_valid=st.booleans(),
)


@st.composite
def covariance(draw) -> list[float]:
    """A valid (x, y, θ) covariance: A Aᵀ of a random matrix, within the variance bounds."""
    a = [draw(fl(-1e3, 1e3)) for _ in range(6)] + [draw(fl(-1.0, 1.0)) for _ in range(3)]
    A = [a[0:3], a[3:6], a[6:9]]  # the θ row small: its variance stays below π²
    return [sum(A[i][k] * A[j][k] for k in range(3)) for i in range(3) for j in range(3)]


@st.composite
def odometry(draw) -> Odometry:
    source = draw(st.sampled_from(["model", "wheel", "ekf", "fused"]))
    fused = source == "fused"
    driven = draw(st.sampled_from(["vio", "learned", "wheel"])) if fused else None
    return Odometry(
        robot=draw(robot),
        stream=draw(u63),
        seq=draw(u63),
        stamp=draw(u63),
        source=source,
        fallback=driven == "wheel" if fused else (draw(st.booleans()) and source == "model"),
        model_version=draw(st.integers(-1, 2**40)),
        pose=draw(pose),
        delta=draw(pose),
        covariance=draw(covariance()),
        driven_by=driven,
        vio_age=(0.0 if driven == "vio" else draw(fl(0, 1e7))) if fused else None,
        correction_pending=draw(pose) if driven == "vio" else None,
    )


metric = st.none() | fl(0, 1e9)
report = st.builds(
    MetricsReport,
    robot=robot,
    seq=u63,
    stamp=u63,
    window_s=fl(1e-3, 1e6),
    segment_lengths=st.lists(fl(1e-3, 1e5), min_size=1, max_size=4),
    sources=st.dictionaries(
        st.sampled_from(["model", "wheel", "ekf", "fused"]),
        st.builds(SourceMetrics, se_xy=metric, se_theta=metric, mate_xy=metric, mate_theta=metric, n_total=u63),
        max_size=4,
    ),
    model_version=st.integers(-1, 2**40),
    outage_s=fl(0, 1e9),
    n_outages=u63,
    outages=st.lists(
        st.builds(
            OutageReport,
            start=u63,
            end=u63,
            duration_s=fl(0, 1e7),
            distance_m=fl(0, 1e7),
            errors=st.dictionaries(
                st.sampled_from(["model", "wheel", "ekf", "fused"]),
                st.builds(OutageError, xy=fl(0, 1e7), theta=fl(0, math.pi), nees=metric),
                max_size=4,
            ),
        ),
        max_size=3,
    ),
)


@st.composite
def snapshot(draw):
    n = draw(st.integers(1, 4))
    tensors = []
    for i in range(n):
        shape = draw(st.lists(st.integers(0, 3), min_size=1, max_size=3))
        k = math.prod(shape)
        tensors.append(
            Tensor(name=f"t{i}", dtype="<f4", shape=shape, data=draw(st.binary(min_size=4 * k, max_size=4 * k)))
        )
    c = draw(st.integers(1, 8))
    return WeightSnapshot(
        robot=draw(robot),
        version=draw(u63),
        step=draw(u63),
        samples_seen=draw(u63),
        created=draw(u63),
        arch=draw(st.dictionaries(st.sampled_from(["arch", "T", "F", "x"]), st.integers(-5, 5) | st.text(max_size=5))),
        norm=Normalization(input_mean=[0.0] * c, input_std=[1.0] * c, target_mean=[0.0] * 3, target_std=[1.0] * 3),
        tensors=tensors,
        probe=Tensor(name="probe", dtype="<f4", shape=[1, 2, c], data=draw(st.binary(min_size=8 * c, max_size=8 * c))),
        probe_output=Tensor(name="probe_output", dtype="<f8", shape=[1, 3], data=bytes(24)),
        checksum="sha256:" + draw(st.binary(min_size=32, max_size=32)).hex(),
        trainer=draw(st.sampled_from(["", "0123456789abcdef"])),
        lineage=draw(st.sampled_from(["", "fedcba9876543210"])),
        signature=draw(st.none() | st.binary(min_size=64, max_size=64)),
    )


STRATEGY = {FusedSample: fused, Odometry: odometry(), MetricsReport: report, WeightSnapshot: snapshot()}

json_like = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=20)
    | st.binary(max_size=40),
    lambda kids: st.lists(kids, max_size=5) | st.dictionaries(st.text(max_size=10), kids, max_size=5),
    max_leaves=30,
)


def check_decoded(msg) -> None:
    """Whatever decodes is finite everywhere (the bounds themselves are pydantic's job)."""
    for v in _leaves(msg.model_dump()):
        if isinstance(v, float):
            assert math.isfinite(v)


def _leaves(obj):
    if isinstance(obj, dict):
        for v in obj.values():
            yield from _leaves(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _leaves(v)
    else:
        yield obj


def decode_or_reason(payload: bytes, cls):
    try:
        msg = codec.decode(payload, codec.encoding_for(cls), cls)
    except codec.DecodeError as exc:
        assert exc.reason in REASONS
        return None
    check_decoded(msg)
    return msg


@pytest.mark.parametrize("cls", MODELS, ids=lambda c: c.SCHEMA)
@FUZZ
@given(data=st.data())
def test_round_trip(cls, data):
    msg = data.draw(STRATEGY[cls])
    assert codec.decode(codec.encode(msg), codec.encoding_for(cls), cls) == msg


@pytest.mark.parametrize("cls", MODELS, ids=lambda c: c.SCHEMA)
@FUZZ
@given(payload=st.binary(max_size=300))
def test_any_bytes(cls, payload):
    decode_or_reason(payload, cls)


@pytest.mark.parametrize("cls", MODELS, ids=lambda c: c.SCHEMA)
@FUZZ
@given(obj=json_like)
def test_any_msgpack_value(cls, obj):
    decode_or_reason(msgpack.packb(obj, use_bin_type=True), cls)


@pytest.mark.parametrize("cls", MODELS, ids=lambda c: c.SCHEMA)
@FUZZ
@given(data=st.data())
def test_one_field_mutated(cls, data):
    d = data.draw(STRATEGY[cls]).model_dump()
    field = data.draw(st.sampled_from(sorted(d)))
    d[field] = data.draw(json_like)
    decode_or_reason(msgpack.packb(d, use_bin_type=True), cls)


NUMERIC = {
    FusedSample: ["stream", "seq", "stamp", "v_l", "v_r", "ax", "ay", "az", "wx", "wy", "wz"],
    Odometry: ["stream", "seq", "stamp", "model_version"],
    MetricsReport: ["seq", "stamp", "window_s"],
    WeightSnapshot: ["version", "step", "samples_seen", "created"],
}


@pytest.mark.parametrize("cls", MODELS, ids=lambda c: c.SCHEMA)
@FUZZ
@given(data=st.data())
def test_no_coercion_into_numbers(cls, data):
    """v_l "0.1", seq "5", seq true: rejected (docs/messages.md: wrong types are rejected)."""
    d = data.draw(STRATEGY[cls]).model_dump()
    field = data.draw(st.sampled_from(NUMERIC[cls]))
    d[field] = data.draw(st.booleans() | st.just(str(d[field])) | st.just("1"))
    with pytest.raises(codec.DecodeError) as e:
        codec.decode(msgpack.packb(d, use_bin_type=True), None, cls)
    assert e.value.reason == "invalid"


@FUZZ
@given(data=st.data())
def test_nested_numbers_are_strict_too(data):
    d = data.draw(odometry()).model_dump()
    d["pose"]["x"] = data.draw(st.booleans() | st.just("0.5"))
    with pytest.raises(codec.DecodeError):
        codec.decode(msgpack.packb(d, use_bin_type=True), None, Odometry)


def test_integers_are_still_numbers():
    """Strict does not mean fussy: 0 where 0.0 is expected is a number (JSON/msgpack writers do that)."""
    d = FusedSample.from_row("r", 1, 2, 3, [0.1] * 8, None).model_dump()
    d.update(v_l=0, az=10)
    assert codec.decode(msgpack.packb(d), None, FusedSample).az == 10.0

"""Codec round trips and rejection of every kind of bad payload."""

import math

import msgpack
import numpy as np
import pytest

from odomlearn.common.learning.model import ModelConfig, build_model
from odomlearn.common.learning.normalization import Normalizer
from odomlearn.common.learning.snapshot import SnapshotError, from_snapshot, to_snapshot
from odomlearn.common.wire import codec
from odomlearn.common.wire.messages import (
    FusedSample,
    MetricsReport,
    OutageError,
    OutageReport,
    Pose2D,
    SourceMetrics,
    WeightSnapshot,
)
from tests.conftest import make_fused as fused
from tests.conftest import make_odom


def snapshot(version=1) -> WeightSnapshot:
    cfg = ModelConfig()
    norm = Normalizer(np.zeros(8, np.float32), np.ones(8, np.float32), np.zeros(3, np.float32), np.ones(3, np.float32))
    return to_snapshot(build_model(cfg), cfg, norm, robot="jackal", version=version, step=10, samples_seen=320)


def roundtrip(msg):
    data = codec.encode(msg)
    return codec.decode(data, codec.encoding_for(type(msg)), type(msg))


def test_round_trip_every_message():
    odo = make_odom(fallback=True, pose=Pose2D(x=1, y=2, theta=3), covariance=[0.0] * 9)
    rep = MetricsReport(
        robot="jackal",
        seq=1,
        stamp=9,
        window_s=60,
        segment_lengths=[1.0, 2.0],
        sources={"model": SourceMetrics(se_xy=0.1, n_total=3), "wheel": SourceMetrics()},
        outage_s=12.5,
        n_outages=2,
        outage_min_s=5.0,
        outages=[
            OutageReport(
                start=1,
                end=2,
                duration_s=60.0,
                distance_m=12.0,
                errors={"fused": OutageError(xy=0.2, theta=0.03, nees=2.1), "wheel": OutageError(xy=1.0, theta=0.2)},
            )
        ],
    )
    fz = make_odom(source="fused", driven_by="vio", vio_age=0.0, correction_pending=Pose2D(x=0.1, y=0, theta=0.01))
    for msg in (fused(), fused(label=None, label_valid=False), odo, fz, rep, snapshot()):
        assert roundtrip(msg) == msg


def test_payload_is_plain_msgpack_map():
    """Any Zenoh client with a msgpack library can read a sample without our code."""
    obj = msgpack.unpackb(codec.encode(fused()))
    assert obj["v_r"] == 0.25 and obj["label"] == {"x": 1.0, "y": 2.0, "theta": 0.5}
    assert codec.encoding_for(FusedSample) == "application/msgpack;FusedSample/v1"


@pytest.mark.parametrize(
    "payload,reason",
    [
        (b"\xc1not msgpack", "not_msgpack"),
        (msgpack.packb([1, 2, 3]), "not_a_map"),
        (msgpack.packb({"robot": "jackal"}), "invalid"),  # missing fields
        (msgpack.packb({**fused().model_dump(), "extra": 1}), "invalid"),
        (msgpack.packb({**fused().model_dump(), "v_l": math.nan}), "invalid"),
        (msgpack.packb({**fused().model_dump(), "wz": math.inf}), "invalid"),
        (msgpack.packb({**fused().model_dump(), "ax": 1e12}), "invalid"),
        (msgpack.packb({**fused().model_dump(), "seq": -1}), "invalid"),
        (msgpack.packb({**fused().model_dump(), "robot": "a/b"}), "invalid"),
        (msgpack.packb({**fused().model_dump(), "label": None, "label_valid": True}), "invalid"),
        (msgpack.packb({**fused().model_dump(), "v_l": "fast"}), "invalid"),
        (msgpack.ExtType(5, b"x") and msgpack.packb(msgpack.ExtType(5, b"xx")), "not_msgpack"),
        (b"\x00" * (10 * 1024 * 1024), "too_large"),
    ],
)
def test_rejections(payload, reason):
    with pytest.raises(codec.DecodeError) as e:
        codec.decode(payload, None, FusedSample)
    assert e.value.reason == reason


def test_wrong_schema_in_encoding():
    with pytest.raises(codec.DecodeError) as e:
        codec.decode(codec.encode(fused()), "application/msgpack;Odometry/v1", FusedSample)
    assert e.value.reason == "wrong_schema"
    with pytest.raises(codec.DecodeError):
        codec.decode(codec.encode(fused()), "application/msgpack;FusedSample/v2", FusedSample)


def test_snapshot_round_trip_restores_identical_outputs():
    cfg = ModelConfig()
    model = build_model(cfg, seed=3)
    norm = Normalizer(
        np.arange(8, dtype=np.float32), np.full(8, 2, np.float32), np.zeros(3, np.float32), np.ones(3, np.float32)
    )
    snap = roundtrip(to_snapshot(model, cfg, norm, robot="jackal", version=2, step=5, samples_seen=9))
    loaded, cfg2, norm2 = from_snapshot(snap, cfg)
    import torch

    x = torch.randn(4, 10, 8)
    model.eval()
    assert torch.equal(model(x), loaded(x)) and cfg2 == cfg
    np.testing.assert_array_equal(norm2.input_mean, norm.input_mean)


def test_forged_snapshots_are_rejected():
    snap = snapshot()
    t0 = snap.tensors[0]
    flipped = bytes([t0.data[0] ^ 1]) + t0.data[1:]
    forged = snap.model_copy(update={"tensors": [t0.model_copy(update={"data": flipped})] + snap.tensors[1:]})
    with pytest.raises(SnapshotError) as e:
        from_snapshot(forged)
    assert e.value.reason == "bad_checksum"
    with pytest.raises(SnapshotError) as e:
        from_snapshot(snap.model_copy(update={"version": 99}))
    assert e.value.reason == "bad_checksum"
    with pytest.raises(SnapshotError) as e:
        from_snapshot(snap, ModelConfig(F=32))
    assert e.value.reason == "architecture_mismatch"


def test_tensor_length_must_match_shape():
    obj = msgpack.unpackb(codec.encode(snapshot()))
    obj["tensors"][0]["data"] = obj["tensors"][0]["data"][:-4]
    with pytest.raises(codec.DecodeError) as e:
        codec.decode(msgpack.packb(obj, use_bin_type=True), None, WeightSnapshot)
    assert e.value.reason == "invalid"

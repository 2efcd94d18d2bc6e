"""Garbage on every key the services subscribe to: they keep running, count it, and stay finite."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
import zenoh

from odomlearn.common.learning.snapshot import SnapshotError, from_snapshot
from odomlearn.common.wire import codec
from odomlearn.common.wire.keys import ODOM_SOURCES, Keys
from odomlearn.common.wire.messages import FusedSample, Odometry, WeightSnapshot
from tests.conftest import alive, make_fused, make_odom, start_core, status, wait_for

pytestmark = pytest.mark.integration


def good_fused(robot: str) -> dict:
    return make_fused(robot=robot, stream=1, seq=10**9, stamp=10**18).model_dump()


def good_odom(robot: str, source: str) -> dict:
    return make_odom(robot=robot, seq=10**9, stamp=10**18, source=source).model_dump()


def replaced(d: dict, path: str, value) -> dict:
    """A copy of d with d[a][b]… = value for path "a.b…"."""
    head, _, rest = path.partition(".")
    return {**d, head: replaced(d[head], rest, value) if rest else value}


def garbage(base: dict, schema: str, required: str, number: str, version: int = 1) -> list[tuple[bytes, str | None]]:
    """Every kind of bad payload, each with the encoding it is put with."""
    enc = f"application/msgpack;{schema}/v{version}"
    pack = lambda d: msgpack.packb(d, use_bin_type=True)  # noqa: E731
    missing = {k: v for k, v in base.items() if k != required}
    return [
        (b"this is not msgpack \xc1\xc1", enc),
        (pack({**base}), "application/msgpack;SomethingElse/v1"),  # wrong schema
        (pack({**base}), "text/plain"),
        (pack(missing), enc),
        (pack(replaced(base, number, math.nan)), enc),
        (pack(replaced(base, number, math.inf)), enc),
        (pack(replaced(base, number, -math.inf)), enc),
        (pack([1.0] * 1000), enc),  # wrong shape: an array, not a map
        (pack({**base, "robot": 12}), enc),
        (b"\x00" * (10 * 1024 * 1024), enc),  # 10 MB
        (pack({"robot": base.get("robot"), "x": [1] * 50}), enc),
    ]


def forged_snapshots(robot: str, good: WeightSnapshot) -> list[bytes]:
    d = good.model_dump()
    bad_sum = dict(d, checksum="sha256:" + "0" * 64)
    t = dict(d["tensors"][0])
    t["data"] = np.full(len(t["data"]) // 4, np.nan, dtype="<f4").tobytes()
    nan_weights = dict(d, tensors=[t] + d["tensors"][1:], version=d["version"] + 1000)
    short = dict(d["tensors"][1])
    short["data"] = short["data"][:-4]
    wrong_len = dict(d, tensors=[d["tensors"][0], short] + d["tensors"][2:])
    arch = dict(d, arch=dict(d["arch"], F=7))
    return [msgpack.packb(x, use_bin_type=True) for x in (bad_sum, nan_weights, wrong_len, arch)]


def test_garbage_everywhere(services, client):
    keys = Keys(robot=services.robot)
    robot = services.robot
    snaps: list[WeightSnapshot] = []

    def on_weights(sample):  # the test's own garbage arrives here too: keep only real snapshots
        try:
            snap = codec.decode(sample.payload.to_bytes(), str(sample.encoding), WeightSnapshot)
            from_snapshot(snap)
            snaps.append(snap)
        except (codec.DecodeError, SnapshotError):
            pass

    sub = client.declare_subscriber(keys.weights, on_weights)
    raw_fused: list[bytes] = []
    sub2 = client.declare_subscriber(keys.fused, lambda s: raw_fused.append(s.payload.to_bytes()))
    start_core(services)
    wait_for(lambda: {"trainer", "inference", "metrics"} <= alive(client, keys), 60, what="services up")
    services.start("sensor_bridge", "--duration", "240", "--speed", "12", "--seed", "5")
    wait_for(lambda: len(snaps) >= 1, 60, what="a first snapshot")

    targets = [(keys.fused, garbage(good_fused(robot), "FusedSample", "seq", "wz"))]
    targets += [
        (keys.odom(s), garbage(good_odom(robot, s), "Odometry", "seq", "pose.x", Odometry.VERSION))
        for s in ODOM_SOURCES
    ]
    # The v2 fields: absurd, inconsistent or non-finite covariance and fused-only fields.
    enc2 = codec.encoding_for(Odometry)
    pack = lambda d: msgpack.packb(d, use_bin_type=True)  # noqa: E731
    fz = good_odom(robot, "fused")
    targets += [
        (
            keys.odom("fused"),
            [
                (pack({**fz, "covariance": [1.0, 0, 0, 0, -1.0, 0, 0, 0, 1.0]}), enc2),  # negative variance
                (pack({**fz, "covariance": [1.0, 2.0, 0, 2.0, 1.0, 0, 0, 0, 1.0]}), enc2),  # not PSD
                (pack({**fz, "covariance": [1.0, 0.5, 0, 0, 1.0, 0, 0, 0, 1.0]}), enc2),  # not symmetric
                (pack({**fz, "covariance": [math.nan] * 9}), enc2),
                (pack({**fz, "covariance": None}), enc2),  # v2: required
                (pack({**fz, "driven_by": "gps"}), enc2),
                (pack({**fz, "driven_by": None}), enc2),  # fused needs it
                (pack({**fz, "vio_age": -1.0}), enc2),
                (pack({**fz, "vio_age": math.inf}), enc2),
                (pack({**fz, "driven_by": "vio"}), enc2),  # VIO-driven without correction_pending
                (pack({**good_odom(robot, "fused"), "source": "fused", "fallback": True}), enc2),  # learned ≠ wheel
                (pack({**fz, "correction_pending": {"x": 1e9, "y": 0, "theta": 0}}), enc2),
            ],
        )
    ]
    targets += [
        (
            keys.weights,
            garbage(snaps[-1].model_dump(), "WeightSnapshot", "checksum", "norm.input_std")
            + [(p, codec.encoding_for(WeightSnapshot)) for p in forged_snapshots(robot, snaps[-1])],
        )
    ]
    n_bad: dict[str, int] = {}
    n_bad_odom = {s: 0 for s in ODOM_SOURCES}
    for key, payloads in targets:
        for s in ODOM_SOURCES:
            if key == keys.odom(s):
                n_bad_odom[s] += len(payloads)
        for payload, enc in payloads:  # BLOCK: none is dropped on the way, each one must be counted
            client.put(
                key,
                payload,
                encoding=zenoh.Encoding(enc) if enc else None,
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
        n_bad[key] = len(payloads)
    # Duplicates and out-of-order samples: replays of old samples of the live stream.
    for payload in raw_fused[:3]:
        client.put(
            keys.fused,
            payload,
            encoding=zenoh.Encoding(codec.encoding_for(FusedSample)),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )

    def rejected(service: str, prefix: str) -> int:
        c = status(client, keys, service)["counters"]
        return sum(v for k, v in c.items() if k.startswith(prefix) and ":rejected:" in k)

    wait_for(lambda: rejected("trainer", "fused") >= n_bad[keys.fused] + 3, 20, what="trainer rejections")
    wait_for(lambda: rejected("inference", "fused") >= n_bad[keys.fused] + 3, 20, what="inference fused rejections")
    wait_for(lambda: rejected("inference", "weights") >= n_bad[keys.weights], 20, what="inference weight rejections")
    wait_for(lambda: rejected("metrics", "fused") >= n_bad[keys.fused] + 3, 20, what="metrics fused rejections")
    for s in ODOM_SOURCES:
        wait_for(lambda s=s: rejected("metrics", f"odom/{s}") >= n_bad_odom[s], 20, what=f"metrics odom/{s} rejections")
    for service in ("trainer", "inference", "metrics"):
        c = status(client, keys, service)["counters"]
        assert c.get("fused:rejected:out_of_order", 0) >= 3, (service, c)
    inf = status(client, keys, "inference")["counters"]
    assert inf.get("weights:rejected:bad_signature", 0) >= 2, inf  # the real signature no longer fits
    assert inf.get("fused:rejected:too_large", 0) >= 1, inf  # the 10 MB payload, at least

    # Everyone is still alive and still working: new snapshots keep coming and stay finite.
    n = len(snaps)
    wait_for(lambda: len(snaps) > n + 1, 60, what="training to go on")
    for name in ("trainer", "inference", "metrics"):
        assert services.alive(name), services.log(name)[-3000:]
    for t in snaps[-1].tensors:
        assert np.isfinite(np.frombuffer(t.data, dtype=t.dtype)).all()
    assert {"trainer", "inference", "metrics"} <= alive(client, keys)
    sub.undeclare()
    sub2.undeclare()
    codes = services.stop_all()
    assert all(c == 0 for c in codes.values()), codes

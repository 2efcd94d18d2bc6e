"""Fusion of asynchronous streams onto the 25 Hz grid (common/io/fusion.py, docs/bags.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from odomlearn.common.io.fusion import GRID_NS, FusionConfig, FusionError, Streams, clean, fuse
from odomlearn.common.odometry import se2

E = 1_700_000_000 * 10**9  # a multiple of 40 ms
S = 10**9


def smooth(t_s: np.ndarray, k: int) -> np.ndarray:
    """A smooth test signal per channel k (slow enough that 40 ms interpolation is accurate)."""
    return np.sin(0.7 * t_s + k) * (1 + 0.1 * k)


def make(duration=10.0, imu_hz=200.0, wheel_hz=50.0, label_hz=30.0, jitter=0.0, seed=0) -> tuple[Streams, dict]:
    rng = np.random.default_rng(seed)
    ti = np.arange(0, duration, 1 / imu_hz)
    tw = np.arange(0, duration, 1 / wheel_hz)
    tl = np.arange(0, duration, 1 / label_hz)

    def st(t):
        return E + np.round((t + rng.normal(0, jitter, len(t))) * 1e9).astype(np.int64)

    imu = np.stack([smooth(ti, k) for k in range(6)], axis=1)
    wheel = np.stack([smooth(tw, 6), smooth(tw, 7)], axis=1)
    lab = np.stack([0.3 * tl, np.sin(0.2 * tl), se2.wrap(0.9 * tl)], axis=1)  # yaw wraps around ±π
    return Streams(st(ti), imu, st(tw), wheel, st(tl), lab), dict(ti=ti, tw=tw, tl=tl)


def test_regular_streams_reproduce_interval_means():
    streams, _ = make(jitter=0.0)
    f = fuse(streams)
    assert f.summary.n_grid == f.summary.n_published == len(f)
    assert np.all(np.diff(f.stamp_ns) == GRID_NS) and np.all(f.stamp_ns % GRID_NS == 0)
    t = (f.stamp_ns - E) * 1e-9
    # IMU: the plain mean of the 8 samples in (t − 40 ms, t].
    for i in (5, 50, 200):
        inside = (streams.imu_t > f.stamp_ns[i] - GRID_NS) & (streams.imu_t <= f.stamp_ns[i])
        assert inside.sum() == 8
        np.testing.assert_allclose(f.u[i, 2:], streams.imu[inside].mean(axis=0), atol=1e-12)
    # Wheels at 50 Hz land on the grid: exact; labels at 30 Hz interpolated.
    np.testing.assert_allclose(f.u[:, 0], smooth(t, 6), atol=1e-12)
    assert f.valid.all()
    truth = np.stack([0.3 * t, np.sin(0.2 * t), 0.9 * t], axis=1)
    rel = se2.relative(truth[0], truth)
    err = f.label - rel
    err[:, 2] = se2.wrap(err[:, 2])
    assert np.abs(err).max() < 2e-4


@pytest.mark.parametrize(
    "imu_hz,wheel_hz,label_hz", [(50, 10, 2), (100, 20, 5), (150, 30, 15), (400, 100, 200), (333, 77, 60)]
)
def test_rates_and_jitter(imu_hz, wheel_hz, label_hz):
    streams, _ = make(duration=12.0, imu_hz=imu_hz, wheel_hz=wheel_hz, label_hz=label_hz, jitter=0.5e-3, seed=imu_hz)
    cfg = FusionConfig(label_gap_s=max(0.2, 2.5 / label_hz), wheel_gap_s=max(0.2, 2.5 / wheel_hz))
    f = fuse(streams, cfg)
    t = (f.stamp_ns - E) * 1e-9
    # No sample skipped with these rates (a 50 Hz IMU has 2 per interval).
    assert f.summary.n_published == f.summary.n_grid
    # IMU ≈ the signal's mean over the interval within the resolution of a period (from the second
    # sample: the signal starts at t = 0, so the first interval is only partly measured).
    for k in range(6):
        ref = np.array([smooth(np.linspace(a - 0.04, a, 41), k).mean() for a in t])
        assert np.abs(f.u[1:, 2 + k] - ref[1:]).max() < 0.7 * (1 + 0.1 * k) / imu_hz + 2e-3
    # Wheels: interpolation error (tiny at these rates) plus stamp jitter × slope (4σ · 0.77).
    assert np.abs(f.u[:, 0] - smooth(t, 6)).max() < 0.5 * (1 / wheel_hz) ** 2 + 4 * 0.5e-3 * 0.77 + 2e-4
    assert f.valid.mean() > 0.95


def test_imu_gap_skips_samples_and_leaves_a_seq_gap():
    streams, _ = make()
    keep = ~((streams.imu_t > E + 3 * S) & (streams.imu_t <= E + 3 * S + 200_000_000))  # 200 ms without IMU
    streams.imu_t, streams.imu = streams.imu_t[keep], streams.imu[keep]
    f = fuse(streams)
    assert f.summary.skipped == {"imu": 5}
    seq = list(f.seq)
    assert len(seq) == f.summary.n_grid - 5 and seq == sorted(seq)
    missing = sorted(set(range(seq[0], seq[-1] + 1)) - set(seq))
    assert missing == [76, 77, 78, 79, 80]  # grid times 3.04 … 3.20 s: intervals with no IMU stamp
    gaps = [g for g in f.summary.gaps if g.kind == "imu"]
    assert len(gaps) == 1 and gaps[0].n == 5
    assert any("imu gap" in line for line in f.summary.lines())


def test_wheel_gap_threshold():
    streams, _ = make()
    drop = (streams.wheel_t > E + 2 * S) & (streams.wheel_t < E + 2 * S + 150_000_000)  # 170 ms span
    drop2 = (streams.wheel_t > E + 6 * S) & (streams.wheel_t < E + 6 * S + 400_000_000)  # 420 ms span
    streams.wheel_t, streams.wheel = streams.wheel_t[~(drop | drop2)], streams.wheel[~(drop | drop2)]
    f = fuse(streams, FusionConfig(wheel_gap_s=0.2))
    wheel_gaps = [g for g in f.summary.gaps if g.kind == "wheel"]
    assert len(wheel_gaps) == 1  # the 170 ms gap is bridged by interpolation, the 420 ms one is not
    assert wheel_gaps[0].start_ns > E + 6 * S and f.summary.skipped["wheel"] == wheel_gaps[0].n
    t = (f.stamp_ns - E) * 1e-9
    near = (t > 2.0) & (t < 2.15)
    assert near.any() and np.abs(f.u[near, 0] - smooth(t[near], 6)).max() < 5e-3


def test_label_gap_is_invalid_never_invented():
    streams, _ = make()
    keep = ~((streams.label_t > E + 4 * S) & (streams.label_t < E + 6 * S))  # 2 s gap
    keep &= ~((streams.label_t > E + 8 * S) & (streams.label_t < E + 8 * S + 100_000_000))  # 0.1 s gap
    streams.label_t, streams.label = streams.label_t[keep], streams.label[keep]
    f = fuse(streams, FusionConfig(label_gap_s=0.2))
    t = (f.stamp_ns - E) * 1e-9
    assert not f.valid[(t > 4.0) & (t < 6.0)].any()
    assert f.valid[(t > 7.9) & (t < 8.2)].all()  # a short gap is interpolated
    assert np.all(f.label[~f.valid] == 0.0)
    assert f.summary.n_published == f.summary.n_grid  # labels never skip a sample
    lg = [g for g in f.summary.gaps if g.kind == "label"]
    assert len(lg) == 1 and 1.9 < lg[0].duration_s < 2.1


def test_yaw_interpolates_on_the_shorter_arc():
    streams, _ = make()
    # Labels 0.1 s apart crossing ±π: +3.1 → −3.1 must pass through π, not through 0.
    streams.label_t = np.array([E, E + 100_000_000, E + 200_000_000, E + 9 * S], dtype=np.int64)
    streams.label = np.array([[0, 0, 3.0], [0, 0, 3.1], [0, 0, -3.1], [0, 0, -3.1]])
    f = fuse(streams, FusionConfig(label_gap_s=0.15))
    i = int(np.flatnonzero(f.stamp_ns == E + 160_000_000)[0])
    assert f.valid[i]
    # relative to the first label (yaw 3.0): 3.1 + 0.6·(2π − 6.2) − 3.0
    assert f.label[i, 2] == pytest.approx(se2.wrap_scalar(3.1 + 0.6 * (2 * math.pi - 6.2) - 3.0), abs=1e-9)
    assert abs(f.label[i, 2]) < 0.3


def test_duplicates_out_of_order_conflicts_non_finite_are_cleaned_and_counted():
    streams, _ = make()
    ref = fuse(streams)
    n = len(streams.imu_t)
    perm = np.arange(n)
    perm[[100, 101]] = perm[[101, 100]]  # one swapped pair
    perm[[1500, 1503]] = perm[[1503, 1500]]  # and one further apart
    imu_t, imu = streams.imu_t[perm], streams.imu[perm]
    imu_t = np.concatenate([imu_t, imu_t[[10, 20]]])  # two exact duplicates
    imu = np.concatenate([imu, imu[[10, 20]]])
    imu_t = np.concatenate([imu_t, imu_t[[30]]])  # a conflict: same stamp, other values
    imu = np.concatenate([imu, imu[[30]] + 1.0])
    imu_t = np.concatenate([imu_t, [E + 5 * S + 1]])  # a NaN reading
    imu = np.concatenate([imu, np.full((1, 6), np.nan)])
    streams.imu_t, streams.imu = imu_t, imu
    f = fuse(streams)
    st = f.summary.streams["imu"]
    assert (st.duplicates, st.conflicts, st.non_finite) == (2, 1, 1)
    assert st.out_of_order >= 2 and st.kept == n
    np.testing.assert_array_equal(f.u, ref.u)
    line = st.line()
    assert "duplicates 2" in line and "conflicts 1" in line


def test_clean_keeps_first_of_conflicting_stamps():
    t, v, st = clean(np.array([3, 1, 1, 2, 1]), np.array([[3.0], [1.0], [1.0], [2.0], [9.0]]), "x")
    assert list(t) == [1, 2, 3] and list(v[:, 0]) == [1.0, 2.0, 3.0]
    assert (st.duplicates, st.conflicts, st.out_of_order) == (1, 1, 4)


def test_labels_relative_to_first_valid_label():
    streams, _ = make()
    world = np.array([5.0, -3.0, 2.0])
    streams.label = se2.compose(world, streams.label)
    f_world = fuse(streams)
    streams2, _ = make()
    f_ref = fuse(streams2)
    err = f_world.label - f_ref.label
    err[:, 2] = se2.wrap(err[:, 2])
    assert np.abs(err).max() < 1e-9
    assert np.allclose(f_world.label[0], 0.0)


def test_no_overlap_and_empty_streams_are_errors():
    streams, _ = make()
    with pytest.raises(FusionError, match="do not overlap"):
        fuse(Streams(streams.imu_t, streams.imu, streams.wheel_t + 100 * S, streams.wheel))
    with pytest.raises(FusionError, match="no usable IMU"):
        fuse(Streams(streams.imu_t[:0], streams.imu[:0], streams.wheel_t, streams.wheel))


def test_no_labels_all_invalid_and_samples_build():
    streams, _ = make()
    f = fuse(Streams(streams.imu_t, streams.imu, streams.wheel_t, streams.wheel))
    assert len(f) > 0 and not f.valid.any()
    s = next(f.samples("jackal", 7))
    assert s.stream == 7 and not s.label_valid and s.stamp == int(f.stamp_ns[0])
    seq, (t, u, lab) = next(f.rows())
    assert seq == 0 and t == 0.0 and lab is None and len(u) == 8


@pytest.mark.parametrize("imu_hz", [15.0, 20.0, 30.0])
def test_slow_imu_and_10_hz_wheels_are_interpolated_not_skipped(imu_hz):
    """A 20 Hz IMU used to skip every fifth grid sample as an 'imu gap' (no stamp in its interval);
    slower-than-grid sensors are interpolated, so nothing is skipped and no window breaks."""
    streams, _ = make(duration=12.0, imu_hz=imu_hz, wheel_hz=10.0, label_hz=30.0, jitter=1e-3, seed=int(imu_hz))
    f = fuse(streams)
    assert f.summary.skipped == {} and f.summary.n_published == f.summary.n_grid
    assert list(f.seq) == list(range(len(f)))
    t = (f.stamp_ns - E) * 1e-9
    for k in range(6):  # the interval mean of the signal, within the interpolation error of a period
        ref = np.array([smooth(np.linspace(a - 0.04, a, 41), k).mean() for a in t])
        assert np.abs(f.u[:, 2 + k] - ref).max() < 0.7 * (1 + 0.1 * k) / imu_hz + 2e-3
    # 10 Hz wheels are interpolated (0.1 s apart, within the 0.2 s default wheel_gap_s).
    assert np.abs(f.u[:, 0] - smooth(t, 6)).max() < 0.5 * 0.49 * 0.1**2 + 4e-3


def test_slow_imu_true_gap_beyond_the_limit_still_skips():
    streams, _ = make(duration=10.0, imu_hz=20.0, wheel_hz=10.0)
    keep = ~((streams.imu_t > E + 4 * S) & (streams.imu_t < E + 4 * S + 250_000_000))  # 300 ms between messages
    streams.imu_t, streams.imu = streams.imu_t[keep], streams.imu[keep]
    f = fuse(streams, FusionConfig(imu_gap_s=0.1))
    assert set(f.summary.skipped) == {"imu"}
    gaps = [g for g in f.summary.gaps if g.kind == "imu"]
    assert len(gaps) == 1 and 7 <= gaps[0].n <= 9  # (4.0 s, 4.3 s] and the intervals touching it
    assert fuse(streams, FusionConfig(imu_gap_s=0.35)).summary.skipped == {}  # a raised limit bridges it


def test_fast_imu_lost_message_is_interpolated_within_the_limit():
    streams, _ = make(duration=6.0, imu_hz=25.0)  # one stamp per interval: a lost one empties its interval
    drop = np.flatnonzero(streams.imu_t > E + 3 * S)[0]
    keep = np.ones(len(streams.imu_t), bool)
    keep[drop] = False
    streams.imu_t, streams.imu = streams.imu_t[keep], streams.imu[keep]
    f = fuse(streams)
    assert f.summary.skipped == {}


@pytest.mark.parametrize("jitter", [0.0, 0.5e-3])
def test_live_fusion_equals_batch_fusion(jitter):
    """The live path (the ROS 2 source) runs fuse() on a sliding window: the same samples as the
    recording fused whole, whatever the message chunking."""
    from odomlearn.common.io.fusion import LiveFusion

    streams, _ = make(duration=8.0, imu_hz=200.0, wheel_hz=50.0, label_hz=30.0, jitter=jitter, seed=5)
    keep = ~((streams.label_t > E + 3 * S) & (streams.label_t < E + 4 * S))  # a VIO outage
    streams.label_t, streams.label = streams.label_t[keep], streams.label[keep]
    ref = fuse(streams)
    live = LiveFusion(FusionConfig(), has_labels=True)
    events = sorted(
        [(int(t), "imu", v) for t, v in zip(streams.imu_t, streams.imu)]
        + [(int(t), "wheels", v) for t, v in zip(streams.wheel_t, streams.wheel)]
        # labels arrive 30 ms late
        + [(int(t) + 30_000_000, "labels", v, int(t)) for t, v in zip(streams.label_t, streams.label)],
        key=lambda e: e[0],
    )
    parts = []
    for i, ev in enumerate(events):
        live.add(ev[1], ev[3] if ev[1] == "labels" else ev[0], ev[2])
        if i % 37 == 0:
            f = live.step()
            if f is not None and len(f):
                parts.append(f)
    seq = np.concatenate([p.seq for p in parts])
    n = len(seq)
    assert n > len(ref) - 15  # the tail waits for data after it
    np.testing.assert_array_equal(seq, ref.seq[:n])
    np.testing.assert_array_equal(np.concatenate([p.stamp_ns for p in parts]), ref.stamp_ns[:n])
    np.testing.assert_allclose(np.concatenate([p.u for p in parts]), ref.u[:n], atol=1e-4 if jitter else 1e-12)
    np.testing.assert_array_equal(np.concatenate([p.valid for p in parts]), ref.valid[:n])
    np.testing.assert_allclose(np.concatenate([p.label for p in parts]), ref.label[:n], atol=1e-9)
    assert live.counts.published == n and sum(live.counts.late.values()) == 0

"""Windows and δx targets, offline and streaming, agree with each other and with SE(2) by hand."""

import numpy as np

from odomlearn.common.learning.windowing import LabelledStream, make_targets, make_windows, training_pairs
from odomlearn.common.odometry import se2
from odomlearn.common.wire.messages import FusedSample, Pose2D


def test_target_is_motion_in_previous_robot_frame():
    # Robot at (1, 1) heading +90°, moves 0.1 m forward and turns 0.2 rad: world motion is +y.
    labels = np.array([[1.0, 1.0, np.pi / 2], [1.0, 1.1, np.pi / 2 + 0.2]])
    deltas, mask = make_targets(labels, np.array([True, True]))
    np.testing.assert_allclose(deltas[1], [0.1, 0.0, 0.2], atol=1e-12)
    assert mask.tolist() == [False, True]


def test_targets_integrate_back_to_labels():
    rng = np.random.default_rng(0)
    labels = se2.integrate([0.3, -0.2, 2.0], rng.normal([0.01, 0, 0.02], 0.01, size=(50, 3)))
    deltas, _ = make_targets(labels, np.ones(len(labels), bool))
    np.testing.assert_allclose(se2.integrate(labels[0], deltas[1:]), labels, atol=1e-9)


def test_windows_end_at_their_sample():
    u = np.arange(40, dtype=np.float32).reshape(20, 2)
    w = make_windows(u, 10)
    assert w.shape == (11, 10, 2)
    np.testing.assert_array_equal(w[0], u[:10])
    np.testing.assert_array_equal(w[-1], u[-10:])


def test_invalid_labels_are_skipped():
    n = 30
    u = np.random.default_rng(1).normal(size=(n, 8))
    labels = np.cumsum(np.full((n, 3), 0.01), axis=0)
    valid = np.ones(n, bool)
    valid[15] = False  # kills the pairs of samples 15 and 16
    X, Y = training_pairs(u, labels, valid, 10)
    assert len(X) == (n - 9) - 2


def _samples(u, labels, valid, seqs):
    for i, s in enumerate(seqs):
        lab = Pose2D(x=labels[i, 0], y=labels[i, 1], theta=labels[i, 2])
        yield FusedSample(
            robot="r",
            seq=s,
            stamp=s + 1,
            v_l=u[i, 0],
            v_r=u[i, 1],
            ax=u[i, 2],
            ay=u[i, 3],
            az=u[i, 4],
            wx=u[i, 5],
            wy=u[i, 6],
            wz=u[i, 7],
            label=lab,
            label_valid=bool(valid[i]),
        )


def test_stream_matches_offline_pairs():
    n = 40
    rng = np.random.default_rng(2)
    u = rng.normal(size=(n, 8)).astype(np.float32)
    labels = se2.integrate([0, 0, 0], rng.normal(0.01, 0.01, size=(n - 1, 3)))
    valid = rng.random(n) > 0.1
    X, Y = training_pairs(u, labels, valid, 10)
    stream = LabelledStream(10)
    pairs = [p for p in map(stream.push, _samples(u, labels, valid, range(n))) if p is not None]
    assert len(pairs) == len(X)
    np.testing.assert_allclose(np.stack([p[0] for p in pairs]), X, atol=1e-6)
    np.testing.assert_allclose(np.stack([p[1] for p in pairs]), Y, atol=1e-6)


def test_stream_restarts_window_after_a_gap():
    n = 25
    u = np.zeros((n, 8), np.float32)
    labels = np.zeros((n, 3))
    seqs = list(range(12)) + list(range(13, 26))  # sample 12 never arrived
    stream = LabelledStream(10)
    got = [p is not None for p in map(stream.push, _samples(u, labels, np.ones(n, bool), seqs))]
    # The first window is full at index 9; after the gap, 10 more samples are needed.
    assert got.index(True) == 9 and not any(got[12:21]) and got[21]

"""Windows of the last T samples and δx targets from consecutive labels — offline and streaming.

Sample n's window is u[n-T+1 .. n] (oldest first) and its target is δx_n = T(l_{n-1})⁻¹ T(l_n)
from the labels (notes/metrics-and-baselines.md). A pair exists only when labels n-1 and n are
both valid and the T samples are consecutive: windows across a gap or without labels are skipped.
"""

from __future__ import annotations

import numpy as np

from odomlearn.common.odometry import se2
from odomlearn.common.wire.channels import N_CHANNELS
from odomlearn.common.wire.messages import FusedSample

DEFAULT_T = 10


def make_windows(u: np.ndarray, T: int = DEFAULT_T) -> np.ndarray:
    """(N, C) → (N-T+1, T, C) view; row i is the window that ends at sample i+T-1."""
    u = np.ascontiguousarray(u, dtype=np.float32)
    if len(u) < T:
        return np.empty((0, T, u.shape[1]), dtype=np.float32)
    return np.lib.stride_tricks.sliding_window_view(u, T, axis=0).transpose(0, 2, 1)


def make_targets(labels: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """δx_n for every n (row 0 is zero) and the mask of n whose labels n-1 and n are both valid."""
    labels = np.asarray(labels, dtype=float)
    valid = np.asarray(valid, dtype=bool)
    deltas = np.zeros_like(labels)
    deltas[1:] = se2.relative(labels[:-1], labels[1:])
    mask = np.zeros(len(labels), dtype=bool)
    mask[1:] = valid[1:] & valid[:-1]
    return deltas, mask


def training_pairs(
    u: np.ndarray, labels: np.ndarray, valid: np.ndarray, T: int = DEFAULT_T
) -> tuple[np.ndarray, np.ndarray]:
    """All (window, target) pairs of one continuous recording, in time order."""
    windows = make_windows(u, T)
    deltas, mask = make_targets(labels, valid)
    keep = mask[T - 1 :]
    return np.ascontiguousarray(windows[keep]), deltas[T - 1 :][keep].astype(np.float32)


class StreamWindow:
    """The last T samples of a live stream; restarts when a sample is missing (seq gap)."""

    def __init__(self, T: int = DEFAULT_T, channels: int = N_CHANNELS) -> None:
        self.T = T
        self.buf = np.zeros((T, channels), dtype=np.float32)
        self.count = 0
        self.last_seq: int | None = None

    def push(self, seq: int, u) -> np.ndarray | None:
        """Adds a sample; returns the full (T, C) window ending at it, or None while filling."""
        if self.last_seq is not None and seq != self.last_seq + 1:
            self.count = 0
        self.last_seq = seq
        self.buf[:-1] = self.buf[1:]
        self.buf[-1] = u
        self.count = min(self.count + 1, self.T)
        return self.buf.copy() if self.count == self.T else None

    def reset(self) -> None:
        self.count, self.last_seq = 0, None


class LabelledStream:
    """Streaming training pairs: the same rule as training_pairs(), one FusedSample at a time."""

    def __init__(self, T: int = DEFAULT_T) -> None:
        self.window = StreamWindow(T)
        self.prev_label: tuple[int, np.ndarray] | None = None  # (seq, pose) of the last valid label

    def push(self, s: FusedSample, u=None) -> tuple[np.ndarray, np.ndarray] | None:
        """u: the sample's channels as the model sees them (bias-compensated), default s.u()."""
        w = self.window.push(s.seq, s.u() if u is None else u)
        pair = None
        if s.label_valid and s.label is not None:
            pose = np.array([s.label.x, s.label.y, s.label.theta])
            if w is not None and self.prev_label is not None and self.prev_label[0] == s.seq - 1:
                pair = (w, se2.relative(self.prev_label[1], pose).astype(np.float32))
            self.prev_label = (s.seq, pose)
        else:
            self.prev_label = None
        return pair

"""Model ⇄ WeightSnapshot: raw little-endian tensors plus a checksum, never pickle.

The checksum (sha256) covers every field but itself, in a canonical byte layout, so a snapshot
altered in transit or forged without the trainer's code is rejected before it reaches a model.
"""

from __future__ import annotations

import hashlib
import json
import time

import numpy as np
import torch

from odomlearn.common.learning.model import ModelConfig, build_model
from odomlearn.common.learning.normalization import Normalizer
from odomlearn.common.wire.messages import Tensor, WeightSnapshot


class SnapshotError(ValueError):
    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def checksum(
    robot: str, version: int, step: int, samples_seen: int, created: int, arch: dict, norm: dict, tensors: list[Tensor]
) -> str:
    h = hashlib.sha256()
    head = dict(
        robot=robot, version=version, step=step, samples_seen=samples_seen, created=created, arch=arch, norm=norm
    )
    h.update(json.dumps(head, sort_keys=True, separators=(",", ":")).encode())
    for t in tensors:
        h.update(json.dumps([t.name, t.dtype, t.shape]).encode())
        h.update(t.data)
    return "sha256:" + h.hexdigest()


def to_snapshot(
    model: torch.nn.Module,
    cfg: ModelConfig,
    norm: Normalizer,
    *,
    robot: str,
    version: int,
    step: int,
    samples_seen: int,
) -> WeightSnapshot:
    tensors = [
        Tensor(name=k, dtype="<f4", shape=list(v.shape), data=v.detach().cpu().numpy().astype("<f4").tobytes())
        for k, v in model.state_dict().items()
    ]
    arch, nm = cfg.to_dict(), norm.to_message()
    created = time.time_ns()
    return WeightSnapshot(
        robot=robot,
        version=version,
        step=step,
        samples_seen=samples_seen,
        created=created,
        arch=arch,
        norm=nm,
        tensors=tensors,
        checksum=checksum(robot, version, step, samples_seen, created, arch, nm.model_dump(), tensors),
    )


def from_snapshot(
    snap: WeightSnapshot, expected: ModelConfig | None = None
) -> tuple[torch.nn.Module, ModelConfig, Normalizer]:
    """Rebuilds the model; raises SnapshotError on a bad checksum, architecture or tensor set."""
    want = checksum(
        snap.robot,
        snap.version,
        snap.step,
        snap.samples_seen,
        snap.created,
        snap.arch,
        snap.norm.model_dump(),
        snap.tensors,
    )
    if want != snap.checksum:
        raise SnapshotError("bad_checksum", f"snapshot v{snap.version}")
    try:
        cfg = ModelConfig.from_dict(dict(snap.arch))
    except (TypeError, ValueError) as exc:
        raise SnapshotError("bad_architecture", str(exc)) from None
    if expected is not None and cfg != expected:
        raise SnapshotError("architecture_mismatch", f"got {cfg}, expected {expected}")
    if len(snap.norm.input_mean) != cfg.C:
        raise SnapshotError("bad_normalization", f"{len(snap.norm.input_mean)} input channels, model has {cfg.C}")
    try:
        model = build_model(cfg, seed=None)
    except ValueError as exc:
        raise SnapshotError("bad_architecture", str(exc)) from None
    state = model.state_dict()
    given = {t.name: t for t in snap.tensors}
    if set(given) != set(state):
        raise SnapshotError(
            "tensor_mismatch",
            f"missing {sorted(set(state) - set(given))[:3]}, unexpected {sorted(set(given) - set(state))[:3]}",
        )
    new = {}
    for name, ref in state.items():
        t = given[name]
        if tuple(t.shape) != tuple(ref.shape):
            raise SnapshotError("tensor_mismatch", f"{name}: shape {t.shape}, expected {list(ref.shape)}")
        arr = np.frombuffer(t.data, dtype=t.dtype).reshape(t.shape).astype(np.float32)
        if not np.isfinite(arr).all():
            raise SnapshotError("non_finite", name)
        new[name] = torch.from_numpy(arr.copy())
    model.load_state_dict(new)
    model.eval()
    return model, cfg, Normalizer.from_message(snap.norm)

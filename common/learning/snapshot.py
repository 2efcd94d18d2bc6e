"""Model ⇄ WeightSnapshot: raw little-endian tensors, a probe, and a checksum; never pickle.

The checksum (sha256) covers every field but itself and the signature, in a canonical byte layout:
it catches a snapshot damaged in transit or on disk, not a forgery (anyone can recompute it).
Authenticity is the trainer's Ed25519 signature over every field but the signature
(common/wire/signing.py, signed(); checked by TrustStore.verify before a consumer calls verify()).

The probe: a few fixed raw windows (probe_windows) and the δx the trainer's torch model computed on
them (through common/learning/predictor.Predictor, normalisation and prior included). Whoever loads
the snapshot, with whichever backend, must reproduce those δx to PROBE_TOLERANCE before using it
(Predictor.from_snapshot), so an inference process without torch still checks itself against torch.

verify() needs no torch: it is what the robot's inference runs. to_snapshot() and from_snapshot()
work with torch models and import torch-dependent code only when called.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import BaseModel

from odomlearn.common.learning.config import ModelConfig, compatible, tensor_shapes
from odomlearn.common.learning.normalization import Normalizer
from odomlearn.common.wire.messages import Tensor, WeightSnapshot
from odomlearn.common.wire.signing import Signer

if TYPE_CHECKING:
    import torch

PROBE_WINDOWS = 4  # raw windows in a snapshot's probe
MAX_PROBE_WINDOWS = 64  # a receiver refuses more (bad_probe)
PROBE_SEED = 12  # the probe's windows are drawn with this seed around the snapshot's input statistics
PROBE_TOLERANCE = 1e-5  # max |δx − δx_torch| [m, rad] a loaded backend may show on the probe


class SnapshotError(ValueError):
    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def _put(h, data: bytes) -> None:
    h.update(len(data).to_bytes(8, "little"))
    h.update(data)


def _digest(h, value: Any) -> None:
    if isinstance(value, Tensor):
        _put(h, json.dumps([value.name, value.dtype, value.shape]).encode())
        _put(h, value.data)
    elif isinstance(value, list) and value and all(isinstance(v, Tensor) for v in value):
        for t in value:
            _digest(h, t)
    else:
        if isinstance(value, BaseModel):
            value = value.model_dump()
        _put(h, json.dumps(value, sort_keys=True, separators=(",", ":")).encode())


def unsigned_fields(snap: WeightSnapshot) -> dict[str, Any]:
    """Every field of a snapshot but its checksum and signature: what the checksum covers."""
    return {name: getattr(snap, name) for name in type(snap).model_fields if name not in ("checksum", "signature")}


def checksum(fields: Mapping[str, Any]) -> str:
    """sha256 over the fields in name order, each as its name then its value (JSON, or a tensor's
    header and raw bytes), every piece length-prefixed."""
    h = hashlib.sha256()
    for name in sorted(fields):
        _put(h, name.encode())
        _digest(h, fields[name])
    return "sha256:" + h.hexdigest()


def make_tensor(name: str, array: np.ndarray, dtype: str = "<f4") -> Tensor:
    a = np.ascontiguousarray(array, dtype=dtype)
    return Tensor(name=name, dtype=dtype, shape=list(a.shape), data=a.tobytes())


def tensor_array(t: Tensor) -> np.ndarray:
    return np.frombuffer(t.data, dtype=t.dtype).reshape(t.shape)


def probe_windows(norm: Normalizer, cfg: ModelConfig) -> np.ndarray:
    """The fixed probe: PROBE_WINDOWS raw (T, C) windows, seeded, around the input statistics."""
    z = np.random.default_rng(PROBE_SEED).standard_normal((PROBE_WINDOWS, cfg.T, cfg.C))
    return (norm.input_mean + norm.input_std * z).astype(np.float32)


def to_snapshot(
    model: torch.nn.Module,
    cfg: ModelConfig,
    norm: Normalizer,
    *,
    robot: str,
    version: int,
    step: int,
    samples_seen: int,
    lineage: str = "",
) -> WeightSnapshot:
    """A snapshot of a torch model (in eval mode), with its probe computed by the torch backend;
    unsigned (signed() signs it)."""
    from odomlearn.common.learning.model import TorchNet
    from odomlearn.common.learning.predictor import Predictor

    probe = probe_windows(norm, cfg)
    fields: dict[str, Any] = dict(
        robot=robot,
        version=version,
        step=step,
        samples_seen=samples_seen,
        created=time.time_ns(),
        arch=cfg.to_dict(),
        norm=norm.to_message(),
        tensors=[make_tensor(k, v.detach().cpu().numpy()) for k, v in model.state_dict().items()],
        probe=make_tensor("probe", probe),
        probe_output=make_tensor("probe_output", Predictor(TorchNet(model), cfg, norm).predict_batch(probe), "<f8"),
        lineage=lineage,
    )
    snap = WeightSnapshot(**fields, checksum="sha256:" + "0" * 64)
    return snap.model_copy(update={"checksum": checksum(unsigned_fields(snap))})


def signed(snap: WeightSnapshot, signer: Signer) -> WeightSnapshot:
    """The snapshot stamped with the signer's key id (checksum recomputed) and signed by it."""
    snap = snap.model_copy(update={"trainer": signer.key_id, "signature": None})
    snap = snap.model_copy(update={"checksum": checksum(unsigned_fields(snap))})
    return signer.sign(snap)


@dataclass(frozen=True)
class VerifiedSnapshot:
    """What a snapshot holds once verify() accepted it: plain numpy, ready for either backend."""

    version: int
    cfg: ModelConfig
    norm: Normalizer
    params: dict[str, np.ndarray]  # float32, named and shaped as tensor_shapes(cfg), in its order
    probe: np.ndarray  # (P, T, C) float32 raw windows
    probe_output: np.ndarray  # (P, 3) float64: the trainer's torch δx on them


def verify(snap: WeightSnapshot, expected: ModelConfig | None = None) -> VerifiedSnapshot:
    """Checksum, architecture, normalisation, tensor set and shapes, finite values; raises SnapshotError."""
    if checksum(unsigned_fields(snap)) != snap.checksum:
        raise SnapshotError("bad_checksum", f"snapshot v{snap.version}")
    try:
        cfg = ModelConfig.from_dict(dict(snap.arch)).check()
        shapes = tensor_shapes(cfg)
    except (TypeError, ValueError) as exc:
        raise SnapshotError("bad_architecture", str(exc)) from None
    if expected is not None and not compatible(cfg, expected):
        raise SnapshotError("architecture_mismatch", f"got {cfg}, expected {expected}")
    if len(snap.norm.input_mean) != cfg.C:
        raise SnapshotError("bad_normalization", f"{len(snap.norm.input_mean)} input channels, model has {cfg.C}")
    given = {t.name: t for t in snap.tensors}
    if set(given) != set(shapes) or len(given) != len(snap.tensors):
        raise SnapshotError(
            "tensor_mismatch",
            f"missing {sorted(set(shapes) - set(given))[:3]}, unexpected {sorted(set(given) - set(shapes))[:3]}",
        )
    params = {}
    for name, shape in shapes.items():
        t = given[name]
        if tuple(t.shape) != shape:
            raise SnapshotError("tensor_mismatch", f"{name}: shape {t.shape}, expected {list(shape)}")
        params[name] = _finite(name, tensor_array(t).astype(np.float32))
    probe, probe_output = tensor_array(snap.probe), tensor_array(snap.probe_output)
    if (
        probe.ndim != 3
        or probe.shape[1:] != (cfg.T, cfg.C)
        or probe_output.shape != (len(probe), 3)
        or not 1 <= len(probe) <= MAX_PROBE_WINDOWS  # every load runs them all, one by one too
    ):
        raise SnapshotError("bad_probe", f"probe {list(probe.shape)}, output {list(probe_output.shape)}")
    return VerifiedSnapshot(
        snap.version,
        cfg,
        Normalizer.from_message(snap.norm),
        params,
        _finite("probe", probe.astype(np.float32)),
        _finite("probe_output", probe_output.astype(np.float64)),
    )


def _finite(name: str, a: np.ndarray) -> np.ndarray:
    if not np.isfinite(a).all():
        raise SnapshotError("non_finite", name)
    return a


def torch_model(v: VerifiedSnapshot) -> torch.nn.Module:
    """The torch model of a verified snapshot, in eval mode."""
    import torch

    from odomlearn.common.learning.model import build_model

    model = build_model(v.cfg, seed=None)
    model.load_state_dict({k: torch.from_numpy(a.copy()) for k, a in v.params.items()})
    return model.eval()


def from_snapshot(
    snap: WeightSnapshot, expected: ModelConfig | None = None
) -> tuple[torch.nn.Module, ModelConfig, Normalizer]:
    """verify(), then the torch model; raises SnapshotError."""
    v = verify(snap, expected)
    return torch_model(v), v.cfg, v.norm

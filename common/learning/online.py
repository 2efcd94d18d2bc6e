"""The paper's online learning loop, shared by the trainer service and the offline evaluation.

Samples arrive one at a time; labelled windows queue up in arrival order; every full mini-batch of
32 makes one Adam step on the MAE loss (lr 7e-5, β 0.9/0.999, ε 1e-8). The first ``warmup`` pairs
also fit the frozen normalisation (common/learning/normalization.py) before the first step. The network
learns δx − δx_prior (common/learning/prior.py); with prior "none" that is δx itself.

With ``ModelConfig.inputs == "bias_compensated"`` (the default) the learner owns the session's
gyro-bias estimator (common/odometry/gyro_bias.py): every sample updates it (standstill, and the VIO
heading of the sample's label) and enters the window with wz minus the estimate, exactly as the
inference service compensates its samples. ``learner.bias`` is that estimator. The loss is
model.CorrectionLoss: with ``heading == "gyro"`` dθ is the gyro's and is not learned; with "auto" (the default)
it is learned and each snapshot says which of the two the data support (HeadingChoice).

Labels are checked before they teach (common/odometry/label_check.py: against the wheels' speed and
the compensated gyro, over stretches of up to 5 s; LabelIntake): a labelled window waits until every
stretch that contains it has been judged, and is learned only if none of them was refused (a frozen,
scaled, jumping or impossible label; counted by reason in ``intake.check.counts``, the pairs in
``intake.rejected``). The gyro-bias estimator takes a label's heading on the same rule as the fused
odometry: judged consistent, or not judgeable yet while the previous label was taken.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import hashlib
import io
import logging
import os
import tempfile
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from odomlearn.common.learning.model import CorrectionLoss, ModelConfig, build_model
from odomlearn.common.learning.normalization import Normalizer
from odomlearn.common.learning.prior import prior_of
from odomlearn.common.learning.snapshot import to_snapshot
from odomlearn.common.learning.windowing import LabelledStream
from odomlearn.common.odometry.gyro_bias import GyroBiasConfig, GyroBiasEstimator, compensate
from odomlearn.common.odometry.label_check import LabelCheckConfig, LabelGate
from odomlearn.common.wire.messages import FusedSample, WeightSnapshot
from odomlearn.common.wire.signing import new_lineage

log = logging.getLogger(__name__)
CKPT_MAGIC = b"odomlearn-checkpoint/v2\n"  # then sha256 of the rest, then torch.save bytes


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed from; ``reason`` is one word (empty, truncated, ...)."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


@dataclass(frozen=True)
class OnlineConfig:
    batch_size: int = 32
    lr: float = 7e-5
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-8
    warmup: int = 256  # labelled pairs used to fit the normalisation before training starts
    seed: int = 0
    max_pending: int = 50_000  # pairs kept waiting when training lags; the oldest are dropped
    average_steps: int = 800  # horizon [optimiser steps] of the published weights' EMA; 0: the raw weights
    average_after: int = 200  # optimiser steps before the average starts (the raw weights are published)
    average_eta: float | None = None  # polynomial-decay averaging (weights ∝ step^eta) instead of the warm-up


class WeightAverage:
    """What is published: an average of the trained weights, while training goes on with the raw
    ones. Trained in arrival order, the raw weights follow the last minute's data, so successive
    snapshots carry different translation biases (a scale and a sideways crab that swing from one
    snapshot to the next, docs/model.md); the average keeps what they share. For the first ``after``
    updates (200: about 4 minutes of 25 Hz labels) it is the raw weights: the model is still
    learning fast then, and a mean over that stretch lags it (on a real recording of 64 steps, an
    average from the first step cost 21 % of m-ATE_xy). From then on it is the plain mean of the
    weights after each update until ``steps`` of them have been averaged, then an exponential
    average with decay 1 − 1/steps (800: about 17 minutes of labels). With ``eta``, instead of the
    warm-up: polynomial-decay averaging from the first update (update k weighted ∝ k^eta, Shamir &
    Zhang 2013) until its weight falls below 1/steps, then the same exponential tail."""

    @classmethod
    def configured(cls, model: torch.nn.Module, cfg: OnlineConfig) -> WeightAverage:
        return cls(model, cfg.average_steps, cfg.average_after, cfg.average_eta)

    def __init__(self, model: torch.nn.Module, steps: int, after: int, eta: float | None = None) -> None:
        if steps < 1 or after < 0 or (eta is not None and eta < 0):
            raise ValueError(f"average over steps >= 1 after >= 0 updates (eta >= 0), got {steps} after {after}")
        self.steps, self.after, self.eta = steps, after, eta
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.updates = 0  # every update
        self.n = 0  # updates averaged (after the first ``after``)

    def update(self, model: torch.nn.Module) -> None:
        self.updates += 1
        if self.updates > self.after:
            self.n += 1
        if self.eta is not None:  # polynomial-decay averaging: weights ∝ k^eta, then the exponential tail
            w = max((self.eta + 1.0) / (self.updates + self.eta), 1.0 / self.steps)
        else:
            w = 1.0 / min(self.n, self.steps) if self.n else 1.0  # weight of the new weights: 1 − decay
        with torch.no_grad():
            mine = list(self.model.parameters()) + list(self.model.buffers())
            theirs = list(model.parameters()) + list(model.buffers())
            torch._foreach_lerp_(mine, theirs, w)

    def state(self) -> dict[str, Any]:
        return {"model": self.model.state_dict(), "n": self.n, "updates": self.updates, "steps": self.steps}

    def restore(self, d: dict[str, Any]) -> None:
        self.model.load_state_dict(d["model"])
        self.n = int(d["n"])
        self.updates = int(d.get("updates", self.n + self.after))


class HeadingChoice:
    """Which heading the data support, for a learner with heading "auto": the compensated gyro's
    (the prior's dθ) or the gyro's corrected by the network. Measured prequentially: every training
    batch is predicted before the optimiser learns from it (the forward pass of the step itself), so
    each pair is unseen when it is scored. Over blocks of ``block`` consecutive pairs (30 s at 25 Hz)
    the accumulated heading error of each formulation, |Σ (dθ − dθ_label)|, is kept for the last
    ``memory`` blocks (30 min): a systematic error (a gyro scale factor, a drift the network brings
    with its correction) accumulates over a block, the labels' noise and a lag do not. Long blocks,
    because what an odometry's heading must be good for is the minutes of an outage: on the simulator
    a correction that won on 2 s blocks (2.9 vs 4.3 mrad) drifted to twice the gyro's m-ATE_θ on
    3-minute tests. The network's correction is chosen once at least ``min_blocks`` blocks exist
    and its mean block error is below ``margin`` × the gyro's."""

    def __init__(self, block: int = 750, memory: int = 60, min_blocks: int = 10, margin: float = 0.9) -> None:
        self.block, self.min_blocks, self.margin = block, min_blocks, margin
        self.errors: collections.deque[tuple[float, float]] = collections.deque(maxlen=memory)  # (gyro, learned)
        self._sum_g = self._sum_l = 0.0
        self._n = 0

    def add(self, e_gyro: np.ndarray, e_learned: np.ndarray) -> None:
        """Per-pair heading errors [rad] of the two formulations, in arrival order."""
        for g, lr in zip(e_gyro.tolist(), e_learned.tolist()):
            self._sum_g += g
            self._sum_l += lr
            self._n += 1
            if self._n == self.block:
                self.errors.append((abs(self._sum_g), abs(self._sum_l)))
                self._sum_g = self._sum_l = 0.0
                self._n = 0

    def means(self) -> tuple[float, float] | None:
        if not self.errors:
            return None
        e = np.asarray(self.errors)
        return float(e[:, 0].mean()), float(e[:, 1].mean())

    def choice(self) -> str:
        m = self.means()
        if m is None or len(self.errors) < self.min_blocks:
            return "gyro"
        return "learned" if m[1] < self.margin * m[0] else "gyro"

    def status(self) -> dict[str, Any]:
        m = self.means()
        return {
            "choice": self.choice(),
            "blocks": len(self.errors),
            "block_s": self.block,
            "error_gyro": None if m is None else m[0],
            "error_learned": None if m is None else m[1],
        }

    def state(self) -> dict[str, Any]:
        return {"errors": [list(e) for e in self.errors]}

    def restore(self, d: dict[str, Any]) -> None:
        errors = [(float(a), float(b)) for a, b in d["errors"]]
        if not all(np.isfinite(v) and v >= 0 for e in errors for v in e):
            raise ValueError("heading choice: bad errors")
        self.errors.clear()
        self.errors.extend(errors)


def with_heading(
    model: torch.nn.Module, cfg: ModelConfig, norm: Normalizer, heading: str
) -> tuple[torch.nn.Module, ModelConfig, Normalizer]:
    """A model trained with heading "auto", as exported with the heading chosen for it: "learned" as
    it is, or "gyro" with its dθ correction zeroed (a copy: the last layer's dθ row and the dθ target
    mean), so every backend gives the prior's dθ exactly."""
    cfg = dataclasses.replace(cfg, heading=heading)
    if heading != "gyro":
        return model, cfg, norm
    model = copy.deepcopy(model)
    head: torch.nn.Linear = model.output  # type: ignore[assignment]
    with torch.no_grad():
        head.weight[2].zero_()
        head.bias[2].zero_()
    norm = Normalizer.from_message(norm.to_message())
    norm.target_mean[2] = 0.0
    return model, cfg, norm


class LabelIntake:
    """From samples to verified training pairs (module docstring): the windows, and the label check
    with its rule of which labels are taken and which pairs taught (label_check.LabelGate, the one
    implementation of that rule). The per-stream state of a learner's input."""

    def __init__(
        self, model_cfg: ModelConfig, check: LabelCheckConfig | None, limits: tuple[float, float] | None
    ) -> None:
        v_max, w_max = limits if limits is not None else (None, None)
        self.gate: LabelGate[tuple[np.ndarray, np.ndarray]] = LabelGate(
            check, v_max=v_max, w_max=w_max, dt=model_cfg.dt
        )
        self.check = self.gate.check
        self.hold = self.gate.hold_samples
        self.T = model_cfg.T
        self.rejected = 0  # pairs a refused stretch contained
        self.windows = LabelledStream(self.T)

    @property
    def holding(self) -> collections.deque[tuple[int, tuple[np.ndarray, np.ndarray]]]:
        """(seq, pair) of the pairs waiting for their labels' verdict."""
        return self.gate.holding

    def new_stream(self) -> None:
        """A new stream (a restarted robot): windows, held pairs and stretches start afresh; what the
        check learned about the labels (their noise, the distance ratio) is kept."""
        self.windows = LabelledStream(self.T)
        self.gate.new_stream()

    def offer(self, sample: FusedSample, bias: GyroBiasEstimator | None) -> tuple[bool, list]:
        """One in-order sample; updates bias (if any) with the label's heading when the label is
        taken. Returns (whether it made a pair, the pairs released for learning)."""
        raw = sample.u()
        if self.gate.restarts(sample.seq):  # a new stream: seqs start again
            self.windows = LabelledStream(self.T)
        _, b = self.gate.offer(sample.seq, sample.stamp * 1e-9, raw, sample.label_pose(), bias)
        u = None if bias is None else compensate(raw, b)  # the estimate before this sample
        pair = self.windows.push(sample, u)
        if pair is not None:
            self.gate.hold(sample.seq, pair)
        released = []
        for p, taught in self.gate.release(sample.seq):
            if taught:
                released.append(p)
            else:
                self.rejected += 1
        return pair is not None, released


class OnlineLearner:
    def __init__(
        self,
        model_cfg: ModelConfig | None = None,
        cfg: OnlineConfig | None = None,
        bias_cfg: GyroBiasConfig | None = None,
        *,
        check: LabelCheckConfig | None = None,
        limits: tuple[float, float] | None = None,
    ) -> None:
        """limits: the robot's (v_max [m/s], w_max [rad/s]): labels faster than that are refused."""
        self.model_cfg = model_cfg or ModelConfig()
        self.cfg = cfg or OnlineConfig()
        self.intake = LabelIntake(self.model_cfg, check, limits)
        self.bias: GyroBiasEstimator | None = None
        if self.model_cfg.inputs == "bias_compensated":
            self.bias = GyroBiasEstimator(bias_cfg, self.model_cfg.dt)
        self.model = build_model(self.model_cfg, seed=self.cfg.seed)
        # foreach: one multi-tensor update for all 24 parameters instead of a Python loop over them; the same
        # arithmetic per element (losses identical, benchmarks/latency.py train_step vs train_step_loop).
        self.opt = torch.optim.Adam(
            self.model.parameters(),
            lr=self.cfg.lr,
            betas=(self.cfg.beta1, self.cfg.beta2),
            eps=self.cfg.eps,
            foreach=True,
        )
        self.loss_fn = CorrectionLoss(self.model_cfg)
        self.heading = HeadingChoice() if self.model_cfg.heading == "auto" else None
        self.average = WeightAverage.configured(self.model, self.cfg) if self.cfg.average_steps else None
        self.pending: collections.deque[tuple[np.ndarray, np.ndarray]] = collections.deque()
        self.norm: Normalizer | None = None
        self.steps = 0
        self.samples_seen = 0  # samples offered
        self.pairs_seen = 0  # labelled windows offered
        self.dropped = 0  # pairs dropped because training lagged
        self.last_loss = float("nan")
        self.lineage = new_lineage()  # this training run; a resumed checkpoint brings its own
        self.init_source: str | None = None  # the fleet prior this learner started from (init_from)

    # -- data in ---------------------------------------------------------------------------
    def add(self, sample: FusedSample) -> bool:
        """Offers one validated, in-order sample; returns True if it produced a training pair (which
        is learned once its labels are verified)."""
        self.samples_seen += 1
        made, released = self.intake.offer(sample, self.bias)
        self.pairs_seen += made
        for pair in released:
            self._learnable(pair)
        return made

    def _learnable(self, pair: tuple[np.ndarray, np.ndarray]) -> None:
        self.pending.append(pair)
        if len(self.pending) > self.cfg.max_pending:
            self.pending.popleft()
            self.dropped += 1
        if self.norm is None and len(self.pending) >= self.cfg.warmup:
            w = np.stack([p[0] for p in self.pending])
            t = np.stack([p[1] for p in self.pending])
            self.norm = Normalizer.fit_correction(self.model_cfg, w, t)
            log.info("normalisation fitted on %d pairs", len(self.pending))

    def ready(self) -> bool:
        return self.norm is not None and len(self.pending) >= self.cfg.batch_size

    # -- learning ----------------------------------------------------------------------------
    def step(self) -> float:
        """One optimiser step on the oldest full mini-batch (arrival order); returns the loss."""
        assert self.ready() and self.norm is not None  # ready() implies a normaliser
        batch = [self.pending.popleft() for _ in range(self.cfg.batch_size)]
        w = np.stack([b[0] for b in batch])
        x = torch.from_numpy(self.norm.inputs(w))
        correction = np.stack([b[1] for b in batch]) - prior_of(self.model_cfg, w)
        y = torch.from_numpy(self.norm.targets(correction))
        self.model.train()
        self.opt.zero_grad(set_to_none=True)
        out = self.model(x)
        if self.heading is not None:  # scored before it is learned from: each pair is unseen here
            d_th = out.detach()[:, 2].numpy() * self.norm.target_std[2] + self.norm.target_mean[2]
            self.heading.add(-correction[:, 2], d_th - correction[:, 2])
        loss = self.loss_fn(out, y)
        loss.backward()
        self.opt.step()
        if self.average is not None:
            self.average.update(self.model)
        self.steps += 1
        self.last_loss = float(loss.detach())
        return self.last_loss

    def train_available(self, max_steps: int | None = None) -> int:
        n = 0
        while self.ready() and (max_steps is None or n < max_steps):
            self.step()
            n += 1
        return n

    def snapshot(self, robot: str, version: int) -> WeightSnapshot:
        """The published model: the weights' average (WeightAverage), or the raw weights with
        average_steps 0. With heading "auto" it carries the heading the data support: "learned",
        or "gyro" with the dθ correction zeroed (the prior's dθ exactly, on every backend)."""
        assert self.norm is not None, "no normalisation yet: nothing has been learned"
        self.model.eval()
        model, cfg, norm = self.published_model(), self.model_cfg, self.norm
        if self.heading is not None:
            model, cfg, norm = with_heading(model, cfg, norm, self.heading.choice())
        return to_snapshot(
            model,
            cfg,
            norm,
            robot=robot,
            version=version,
            step=self.steps,
            samples_seen=self.samples_seen,
            lineage=self.lineage,
        )

    def published_model(self) -> torch.nn.Module:
        """The module whose weights snapshot() publishes (in eval mode)."""
        return self.model if self.average is None else self.average.model

    # -- checkpoints (local disk, written by us: torch.load(weights_only=True) only) -----------
    def save_checkpoint(self, path: str, version: int, with_pending: bool = False) -> None:
        """Atomically replaces ``path`` (the one before is kept as ``path.prev``); the file carries a
        sha256 of its content, so a torn, truncated or bit-flipped checkpoint is detected on load.
        with_pending (at shutdown): the labelled pairs not trained yet go in too, and come back."""
        state: dict[str, Any] = {
            "model": self.model.state_dict(),
            "optimizer": self.opt.state_dict(),
            "model_cfg": self.model_cfg.to_dict(),
            "online_cfg": asdict(self.cfg),
            "norm": None if self.norm is None else self.norm.to_message().model_dump(),
            "steps": self.steps,
            "samples_seen": self.samples_seen,
            "pairs_seen": self.pairs_seen,
            "version": version,
            "lineage": self.lineage,
            "bias": None if self.bias is None else self.bias.state(),
            "labels": self.intake.check.state(),
            "heading": None if self.heading is None else self.heading.state(),
            "average": None if self.average is None else self.average.state(),
        }
        if with_pending and self.pending:
            state["pending_windows"] = torch.from_numpy(np.stack([p[0] for p in self.pending]))
            state["pending_targets"] = torch.from_numpy(np.stack([p[1] for p in self.pending]))
        buf = io.BytesIO()
        torch.save(state, buf)
        body = buf.getvalue()
        d = os.path.dirname(os.path.abspath(path))
        os.makedirs(d, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=d, prefix=os.path.basename(path) + ".", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(CKPT_MAGIC + hashlib.sha256(body).digest() + body)
                f.flush()
                os.fsync(f.fileno())  # the data is on disk before the rename makes it the checkpoint
            if os.path.exists(path):
                os.replace(path, path + ".prev")
            os.replace(tmp, path)  # atomic: a crash leaves the old or the new file, never a torn one
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        dfd = os.open(d, os.O_RDONLY)
        try:
            os.fsync(dfd)  # the renames survive a power cut too
        finally:
            os.close(dfd)

    def _read_checkpoint(self, path: str) -> dict[str, Any]:
        """A checkpoint's verified state, for this learner's architecture (CheckpointError if not)."""
        try:
            with open(path, "rb") as f:
                data = f.read()
        except OSError as exc:
            raise CheckpointError("unreadable", exc.strerror or str(exc)) from None
        if not data:
            raise CheckpointError("empty")
        if data.startswith(CKPT_MAGIC):
            head = len(CKPT_MAGIC)
            digest, body = data[head : head + 32], data[head + 32 :]
            if hashlib.sha256(body).digest() != digest:
                raise CheckpointError("corrupt", f"sha256 mismatch over {len(body)} bytes (truncated or altered)")
        elif data.startswith(b"PK"):  # a checkpoint of an older version: no integrity check possible
            body = data
            log.warning("checkpoint %s has the old format (no checksum): loading it unverified", path)
        else:
            raise CheckpointError("not_a_checkpoint", f"starts with {data[:8]!r}")
        try:
            state = torch.load(io.BytesIO(body), map_location="cpu", weights_only=True)
            cfg = ModelConfig.from_dict(state["model_cfg"])
        except Exception as exc:  # torch raises many types for a damaged zip
            raise CheckpointError("unloadable", f"{type(exc).__name__}: {str(exc)[:200]}") from None
        if cfg != self.model_cfg:
            raise CheckpointError("other_architecture", f"checkpoint has {cfg}, this trainer {self.model_cfg}")
        return state

    def _average_of(self, model: torch.nn.Module, saved: dict | None, what: str) -> WeightAverage | None:
        """The configured average of ``model``, restored from ``saved`` when there is one (an older
        checkpoint has none: the average then starts from the model's weights)."""
        if not self.cfg.average_steps:
            return None
        average = WeightAverage.configured(model, self.cfg)
        if saved:
            try:
                average.restore(saved)
            except (KeyError, TypeError, ValueError, RuntimeError) as exc:
                log.warning("%s: weight average not restored, restarted (%s)", what, exc)
        return average

    def init_from(self, path: str) -> None:
        """Starts this learner from another robot's checkpoint (a fleet prior of the same robot
        description and architecture): its published weights (the average) and its normalisation, so
        the first snapshot is a trained model before this robot's first label. Everything that is
        this robot's own starts afresh: the optimiser, the counters, the lineage, the gyro-bias
        estimator (another IMU), the label check and the heading choice (another gyro). Raises
        CheckpointError (nothing changed) for an unusable file or another architecture."""
        from odomlearn.common.wire.messages import Normalization

        state = self._read_checkpoint(path)
        model = build_model(self.model_cfg, seed=None)
        try:
            avg = state.get("average")
            model.load_state_dict(avg["model"] if avg else state["model"])
            if state["norm"] is None:
                raise ValueError("no normalisation: the donor never trained")
            norm = Normalizer.from_message(Normalization(**state["norm"]))
        except Exception as exc:
            raise CheckpointError("inconsistent", f"{type(exc).__name__}: {str(exc)[:200]}") from None
        with torch.no_grad():
            for mine, theirs in zip(self.model.state_dict().values(), model.state_dict().values()):
                mine.copy_(theirs)  # in place: the optimiser keeps its (fresh) hold on these tensors
        self.norm = norm
        # The donor's average goes on (its count too): what is published moves from the prior at the
        # averaging horizon while the raw weights specialise, instead of publishing raw weights that a
        # fresh optimiser swings for the first average_after steps.
        self.average = self._average_of(self.model, avg, f"fleet prior {path}")
        self.init_source = path

    def load_checkpoint(self, path: str) -> int:
        """Restores model, optimiser, normalisation, counters and lineage; returns the snapshot
        version. CheckpointError (nothing changed) if the file is not a usable checkpoint."""
        from odomlearn.common.wire.messages import Normalization

        state = self._read_checkpoint(path)
        model = build_model(self.model_cfg, seed=None)
        opt = torch.optim.Adam(
            model.parameters(), lr=self.cfg.lr, betas=(self.cfg.beta1, self.cfg.beta2), eps=self.cfg.eps
        )
        try:
            model.load_state_dict(state["model"])
            opt.load_state_dict(state["optimizer"])
            norm = None if state["norm"] is None else Normalizer.from_message(Normalization(**state["norm"]))
            counters = int(state["steps"]), int(state["samples_seen"]), int(state["pairs_seen"])
            version = int(state["version"])
            pending = []
            if "pending_windows" in state:
                w, t = state["pending_windows"].numpy(), state["pending_targets"].numpy()
                pending = list(zip(w, t))
        except Exception as exc:
            raise CheckpointError("inconsistent", f"{type(exc).__name__}: {str(exc)[:200]}") from None
        average = self._average_of(model, state.get("average"), f"checkpoint {path}")
        self.model, self.opt, self.norm, self.average = model, opt, norm, average
        self.steps, self.samples_seen, self.pairs_seen = counters
        self.lineage = str(state.get("lineage") or new_lineage())
        self.pending.extend(pending)
        if self.heading is not None and state.get("heading"):
            try:
                self.heading.restore(state["heading"])
            except (KeyError, TypeError, ValueError) as exc:
                log.warning("checkpoint %s: heading choice not restored (%s)", path, exc)
        if state.get("labels"):
            try:
                self.intake.check.restore(state["labels"])
            except (KeyError, TypeError, ValueError) as exc:  # a fresh check re-learns the label noise
                log.warning("checkpoint %s: label-check state not restored (%s)", path, exc)
        if self.bias is not None and state.get("bias"):
            try:
                self.bias = GyroBiasEstimator.from_state(state["bias"])
            except (KeyError, TypeError, ValueError) as exc:  # keep the fresh estimator: it re-converges
                log.warning("checkpoint %s: gyro-bias state not restored (%s)", path, exc)
        return version

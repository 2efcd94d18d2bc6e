"""The compared methods, trained on the training stream only and run open-loop on each test sequence.

Every method starts at the first valid VIO pose of a sequence (index s0) and integrates its own
pose increments over the whole sequence, never corrected by VIO: est[0] = label[s0] and
est[k] = est[k-1] ⊞ δ(sample s0+k) (common/se2.integrate), so est[k] is the pose at sample s0+k.

- Wheel odometry: the robot description's stock wheel odometry (common/odometry/robot.py).
- EKF: common/odometry/ekf.tune_ekf on the training stream, run_ekf on each sequence.
- Prior only: the gyro-wheel kinematic prior the network corrects (common/prior.py), no network.
- Networks (online, batch, FFNN, online without prior): common/predictor.Predictor on the window
  of the last T samples ending at each sample. The first T-1 samples of a sequence have no full
  window; their window is padded with copies of sample 0 (a robot at rest before it starts).

Training:
- Online: common/online.OnlineLearner consumes the training FusedSamples once, in order, stepping
  whenever a mini-batch is full (exactly the trainer service's loop); its final snapshot goes
  through common/snapshot (to_snapshot → Predictor.from_snapshot) like a published one.
- Batch: common/windowing.training_pairs on the training arrays (split at sequence gaps), the
  first 80 % of the pairs (in time) to train, the last 20 % to validate; Normalizer.fit on the
  training part with the same rule as the online learner (targets minus the prior); Adam, MAE, a
  fresh shuffle of the training part every epoch, early stopping on the validation loss and the
  best weights restored.
"""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from odomlearn.common.io.fused import FusedArrays
from odomlearn.common.learning.model import ModelConfig, build_model
from odomlearn.common.learning.normalization import Normalizer
from odomlearn.common.learning.online import OnlineConfig, OnlineLearner
from odomlearn.common.learning.predictor import Predictor
from odomlearn.common.learning.prior import prior_of
from odomlearn.common.learning.snapshot import to_snapshot
from odomlearn.common.learning.windowing import make_windows, training_pairs
from odomlearn.common.odometry import se2
from odomlearn.common.odometry.ekf import EkfNoise, run_ekf, tune_ekf
from odomlearn.common.odometry.robot import RobotDescription
from odomlearn.common.wire.messages import FusedSample

log = logging.getLogger("odomlearn.eval.methods")

#: key → display name, in the order of the report's tables (the paper's four rows first).
METHODS: dict[str, str] = {
    "ekf": "EKF",
    "online": "Online learning",
    "batch": "Batch learning",
    "ffnn": "FFNN",
    "wheel": "Wheel odometry (raw)",
    "prior": "Prior only (gyro-wheel)",
    "online_noprior": "Online learning, no prior (paper formulation)",
}
PAPER_METHODS = ("ekf", "online", "batch", "ffnn")


def start_index(valid: np.ndarray) -> int:
    idx = np.flatnonzero(valid)
    if len(idx) == 0:
        raise ValueError("sequence has no valid label")
    return int(idx[0])


def integrate_from_start(data: FusedArrays, deltas: np.ndarray) -> np.ndarray:
    """deltas (N, 3): row n is the increment of sample n. Returns est (N - s0, 3) from label[s0]."""
    s0 = start_index(data.valid)
    return se2.integrate(data.label[s0], deltas[s0 + 1 :])


def padded_windows(u: np.ndarray, T: int) -> np.ndarray:
    """(N, T, C): row n is the window ending at sample n; the first T-1 are padded with sample 0."""
    u = np.asarray(u, dtype=np.float32)
    pad = np.repeat(u[:1], T - 1, axis=0)
    return make_windows(np.concatenate([pad, u]), T)


# ---------------------------------------------------------------------------------------------
# Trajectories


def wheel_trajectory(data: FusedArrays, robot: RobotDescription) -> np.ndarray:
    return integrate_from_start(data, robot.wheel_deltas(data.u[:, 0], data.u[:, 1]))


def prior_trajectory(data: FusedArrays, cfg: ModelConfig) -> np.ndarray:
    return integrate_from_start(data, prior_of(cfg, padded_windows(data.u, cfg.T)))


def predictor_trajectory(data: FusedArrays, predictor: Predictor) -> np.ndarray:
    s0 = start_index(data.valid)
    windows = padded_windows(data.u, predictor.cfg.T)
    deltas = np.zeros((len(data), 3))
    deltas[s0 + 1 :] = predictor.predict_batch(windows[s0 + 1 :])
    return integrate_from_start(data, deltas)


@dataclass
class EkfModel:
    noise: EkfNoise
    gyro_bias: float
    track_eff: float
    report: dict


def fit_ekf(train: FusedArrays, robot: RobotDescription) -> EkfModel:
    noise, report = tune_ekf(train.u, train.label, train.valid, track_eff=robot.track_eff)
    return EkfModel(noise, float(report["gyro_bias"]), robot.track_eff, report)


def ekf_trajectory(data: FusedArrays, ekf: EkfModel) -> np.ndarray:
    s0 = start_index(data.valid)
    start = data.label[s0]
    poses = run_ekf(data.u[s0 + 1 :], ekf.noise, ekf.track_eff, start=start, gyro_bias=ekf.gyro_bias)
    return np.concatenate([start[None, :], poses])


# ---------------------------------------------------------------------------------------------
# Online learning


@dataclass
class TrainResult:
    predictor: Predictor
    seconds: float  # training time only (curve evaluations excluded)
    steps: int
    info: dict = field(default_factory=dict)
    curve: list[tuple[int, dict]] = field(default_factory=list)  # (samples seen, metrics)
    losses: list[float] = field(default_factory=list)


def snapshot_predictor(
    model: torch.nn.Module, cfg: ModelConfig, norm: Normalizer, *, version: int, step: int, samples_seen: int
) -> Predictor:
    """Model → WeightSnapshot → Predictor: the path a published snapshot takes to inference."""
    model.eval()
    snap = to_snapshot(model, cfg, norm, robot="eval", version=version, step=step, samples_seen=samples_seen)
    return Predictor.from_snapshot(snap, expected=cfg)


def train_online(
    samples: Iterable[FusedSample],
    model_cfg: ModelConfig,
    online_cfg: OnlineConfig,
    *,
    total: int | None = None,
    curve_every: int = 0,
    curve_fn: Callable[[Predictor], dict] | None = None,
    desc: str = "online learning",
    progress: bool = True,
) -> TrainResult:
    """One pass over the stream in order, as the trainer service does; optional learning curve:
    every `curve_every` samples the learner's snapshot is evaluated by `curve_fn`."""
    learner = OnlineLearner(model_cfg, online_cfg)
    curve: list[tuple[int, dict]] = []
    losses: list[float] = []
    train_s = 0.0
    version = 0
    bar = tqdm(samples, total=total, desc=desc, unit="sample", disable=not progress, mininterval=1.0)
    t0 = time.perf_counter()
    for i, s in enumerate(bar, start=1):
        learner.add(s)
        while learner.ready():
            losses.append(learner.step())
        if curve_every and curve_fn is not None and i % curve_every == 0 and learner.norm is not None:
            train_s += time.perf_counter() - t0
            version += 1
            snap = learner.snapshot("eval", version)
            curve.append((i, curve_fn(Predictor.from_snapshot(snap, expected=model_cfg))))
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.3f}" if losses else "-", refresh=False)
            t0 = time.perf_counter()
    train_s += time.perf_counter() - t0
    bar.close()
    if learner.norm is None:
        raise ValueError("the training stream has fewer labelled windows than the warm-up: nothing learned")
    version += 1
    snap = learner.snapshot("eval", version)
    predictor = Predictor.from_snapshot(snap, expected=model_cfg)
    if curve_fn is not None and (not curve or curve[-1][0] != learner.samples_seen):
        curve.append((learner.samples_seen, curve_fn(predictor)))
    info = {
        "samples_seen": learner.samples_seen,
        "pairs_seen": learner.pairs_seen,
        "steps": learner.steps,
        "pairs_unused": len(learner.pending),
        "dropped": learner.dropped,
        "final_loss_mean_last_100": float(np.mean(losses[-100:])) if losses else float("nan"),
        "lr": online_cfg.lr,
        "batch_size": online_cfg.batch_size,
        "warmup": online_cfg.warmup,
    }
    log.info("%s: %d steps on %d samples in %.1f s", desc, learner.steps, learner.samples_seen, train_s)
    return TrainResult(predictor, train_s, learner.steps, info, curve, losses)


# ---------------------------------------------------------------------------------------------
# Batch learning (also the FFNN baseline)


@dataclass(frozen=True)
class BatchConfig:
    lr: float = 1e-4
    batch_size: int = 32
    max_epochs: int = 10
    patience: int = 3
    val_fraction: float = 0.2
    seed: int = 0
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-8


def stream_pairs(data: FusedArrays, T: int) -> tuple[np.ndarray, np.ndarray]:
    """training_pairs of a recording, split at sequence gaps (no window spans a lost sample)."""
    breaks = np.flatnonzero(np.diff(data.seq) != 1) + 1
    ws, ts = [], []
    for idx in np.split(np.arange(len(data)), breaks):
        if len(idx) >= T:
            w, t = training_pairs(data.u[idx], data.label[idx], data.valid[idx], T)
            ws.append(w)
            ts.append(t)
    if not ws:
        raise ValueError("no training pair in the training stream")
    return np.concatenate(ws), np.concatenate(ts)


def _l1(model: torch.nn.Module, x: np.ndarray, y: np.ndarray, chunk: int = 4096) -> float:
    model.eval()
    total = 0.0
    with torch.inference_mode():
        for i in range(0, len(x), chunk):
            out = model(torch.from_numpy(x[i : i + chunk]))
            total += float(torch.abs(out - torch.from_numpy(y[i : i + chunk])).sum())
    return total / (len(x) * y.shape[1])


def train_batch(
    data: FusedArrays, model_cfg: ModelConfig, cfg: BatchConfig, *, desc: str = "batch learning", progress: bool = True
) -> TrainResult:
    t_start = time.perf_counter()
    windows, targets = stream_pairs(data, model_cfg.T)
    n_train = int(round(len(windows) * (1.0 - cfg.val_fraction)))
    if n_train < cfg.batch_size or len(windows) - n_train < 1:
        raise ValueError(f"{len(windows)} pairs are too few for an 80/20 split with batch {cfg.batch_size}")
    w_tr, w_va = windows[:n_train], windows[n_train:]
    r_tr = targets[:n_train] - prior_of(model_cfg, w_tr)
    r_va = targets[n_train:] - prior_of(model_cfg, w_va)
    norm = Normalizer.fit(w_tr, r_tr)  # the online learner's rule, on the training part
    x_tr, y_tr = norm.inputs(w_tr), norm.targets(r_tr)
    x_va, y_va = norm.inputs(w_va), norm.targets(r_va)
    model = build_model(model_cfg, seed=cfg.seed)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, betas=(cfg.beta1, cfg.beta2), eps=cfg.eps, foreach=True)
    loss_fn = torch.nn.L1Loss()
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed)  # dropout masks
    xt, yt = torch.from_numpy(x_tr), torch.from_numpy(y_tr)
    best: tuple[float, int, dict[str, Any] | None] = (float("inf"), -1, None)
    history = []
    steps = 0
    bad = 0
    losses: list[float] = []
    for epoch in range(1, cfg.max_epochs + 1):
        t0 = time.perf_counter()
        perm = torch.from_numpy(rng.permutation(n_train))
        model.train()
        total = 0.0
        n_batches = (n_train + cfg.batch_size - 1) // cfg.batch_size
        bar = tqdm(
            range(n_batches),
            desc=f"{desc} epoch {epoch}/{cfg.max_epochs}",
            unit="batch",
            disable=not progress,
            mininterval=1.0,
            leave=False,
        )
        for b in bar:
            idx = perm[b * cfg.batch_size : (b + 1) * cfg.batch_size]
            opt.zero_grad(set_to_none=True)
            loss = loss_fn(model(xt[idx]), yt[idx])
            loss.backward()
            opt.step()
            steps += 1
            lv = float(loss.detach())
            total += lv * len(idx)
            if b % 100 == 0:
                losses.append(lv)
        bar.close()
        val = _l1(model, x_va, y_va)
        history.append(
            {"epoch": epoch, "train_loss": total / n_train, "val_loss": val, "seconds": time.perf_counter() - t0}
        )
        log.info(
            "%s epoch %d: train %.4f, validation %.4f (%.0f s)",
            desc,
            epoch,
            total / n_train,
            val,
            history[-1]["seconds"],
        )
        if val < best[0]:
            best = (val, epoch, copy.deepcopy(model.state_dict()))
            bad = 0
        else:
            bad += 1
            if bad >= cfg.patience:
                log.info("%s: early stop after epoch %d (best %d)", desc, epoch, best[1])
                break
    if best[2] is None:
        raise RuntimeError(f"{desc}: no epoch gave a finite validation loss")
    model.load_state_dict(best[2])
    seconds = time.perf_counter() - t_start
    predictor = snapshot_predictor(model, model_cfg, norm, version=1, step=steps, samples_seen=len(data))
    info = {
        "n_pairs": len(windows),
        "n_train": n_train,
        "n_val": len(windows) - n_train,
        "epochs_run": len(history),
        "best_epoch": best[1],
        "best_val_loss": best[0],
        "history": history,
        "lr": cfg.lr,
        "batch_size": cfg.batch_size,
        "max_epochs": cfg.max_epochs,
        "patience": cfg.patience,
        "early_stopped": len(history) < cfg.max_epochs,
    }
    return TrainResult(predictor, seconds, steps, info, [], losses)

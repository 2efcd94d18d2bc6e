"""The compared methods, trained on the training stream only and run open-loop on each test sequence.

Every method starts at the first valid VIO pose of a sequence (index s0) and integrates its own
pose increments over the whole sequence, never corrected by VIO: est[0] = label[s0] and
est[k] = est[k-1] ⊞ δ(sample s0+k) (common/odometry/se2.integrate), so est[k] is the pose at sample s0+k.

Gyro bias (common/odometry/gyro_bias.py): every method that integrates the gyro sees the same
bias-compensated samples (wz minus the shared estimator's estimate at each sample). On the training
stream the estimator uses standstills and the VIO heading (labels are training data); on a test
sequence of the paper protocol it uses standstills only (test labels are reference, never input).

Labels of the training stream are checked before anything learns or tunes from them
(common/odometry/label_check.label_masks: the online learner's own rule, LabelGate): the bias
estimator takes only the headings of labels taken, the EKF tuning only labels taken, batch
learning and the FFNN only the pairs the online learner would have been taught.

Gaps: a step after lost samples covers their periods too (each method's increment scaled by
1 + lost, the EKF predicting over them), the rule of the live inference service
(common/odometry/outputs.py) for gaps up to FusedConfig.bridge_gap; test recordings are split at
longer holes (datasets.split_at_holes), so no method integrates across one.
The "no bias handling" rows (`*_raw`) are the methods as they were before: raw samples, and the EKF
subtracting the bias tune_ekf measured on the training stream.

- Wheel odometry: the robot description's stock wheel odometry (common/odometry/robot.py).
- EKF, careful: common/odometry/ekf.tune_ekf on the training stream fusing gyro ω, wheel vx, vy = 0
  and (if the tuning keeps it) accelerometer ax, never the wheel ω, each sample's rates fused before
  they are integrated over their interval (EkfNoise.rates_over_interval); the filter run on each sequence.
- EKF, stock: robot_localization's documented planar recipe (wheel vx, vy = 0, wheel ω, gyro ω,
  accelerometer ax), tuned the same way: what the Jackal runs out of the box.
- Prior only: the gyro-wheel kinematic prior the network corrects (common/learning/prior.py), no network.
- Networks (online, batch, FFNN, online without prior): common/learning/predictor.Predictor on the window
  of the last T samples ending at each sample. The first T-1 samples of a sequence have no full
  window; their window is padded with copies of sample 0 (a robot at rest before it starts).

Training:
- Online: common/learning/online.OnlineLearner consumes the training FusedSamples once, in order, stepping
  whenever a mini-batch is full (exactly the trainer service's loop); its final snapshot goes
  through common/learning/snapshot (to_snapshot → Predictor.from_snapshot) like a published one.
- Batch: common/learning/windowing.training_pairs on the training arrays (split at sequence gaps), the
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
from odomlearn.common.learning.model import CorrectionLoss, ModelConfig, build_model
from odomlearn.common.learning.normalization import Normalizer
from odomlearn.common.learning.online import HeadingChoice, OnlineConfig, OnlineLearner, with_heading
from odomlearn.common.learning.predictor import Predictor
from odomlearn.common.learning.prior import prior_of
from odomlearn.common.learning.snapshot import to_snapshot
from odomlearn.common.learning.windowing import make_targets, make_windows, training_pairs
from odomlearn.common.odometry import se2
from odomlearn.common.odometry.ekf import STATE, EkfNoise, PlanarEkf, tune_ekf
from odomlearn.common.odometry.gyro_bias import WZ, BiasTrack, GyroBiasConfig, GyroBiasEstimator, estimate_bias
from odomlearn.common.odometry.kinematics import wheel_twist
from odomlearn.common.odometry.label_check import OK, UNKNOWN, LabelCheckConfig, LabelMasks, label_masks
from odomlearn.common.odometry.robot import RobotDescription
from odomlearn.common.wire.channels import DT
from odomlearn.common.wire.messages import FusedSample, WeightSnapshot
from odomlearn.tools.evaluation.datasets import lost_before

log = logging.getLogger("odomlearn.eval.methods")

#: key → display name, in the order of the report's tables (the paper's four rows first).
METHODS: dict[str, str] = {
    "ekf_stock": "EKF (stock: wheel vx, vy, ω + gyro ω)",
    "ekf": "EKF (careful: gyro ω, wheel vx)",
    "online": "Online learning",
    "online_unaveraged": "Online learning, raw weights (the paper's)",
    "batch": "Batch learning",
    "ffnn": "FFNN",
    "wheel": "Wheel odometry (raw)",
    "prior": "Prior only (gyro-wheel)",
    "ekf_stock_raw": "EKF (stock), no bias handling",
    "online_raw": "Online learning, no bias handling",
    "prior_raw": "Prior only, raw gyro",
    "batch_raw": "Batch learning, no bias handling",
    "ffnn_raw": "FFNN, no bias handling",
    "online_noprior": "Online learning, no prior (paper formulation)",
}
#: What `odomlearn eval` runs unless --methods says otherwise (the last three cost ≈ 8 min more).
DEFAULT_METHODS = tuple(m for m in METHODS if m not in ("batch_raw", "ffnn_raw", "online_noprior"))
#: The two EKFs; "the EKF" a method must beat is the better of them, metric by metric.
EKFS = ("ekf_stock", "ekf")
#: The rows compared with the paper's Table 1 (its EKF is a stock-style one).
PAPER_METHODS = {"ekf": "ekf_stock", "online": "online", "batch": "batch", "ffnn": "ffnn"}
#: Windows per forward pass in the evaluation: with one thread, measured 1.4× (ONNX Runtime) to 2.4×
#: (torch) faster than chunks of 4096 (the (chunk, 64, 10, 8) activations stay in cache).
PREDICT_CHUNK = 512
#: Rows that see raw samples (before the shared gyro-bias handling), and the bias-handled row each one stands beside.
RAW_OF = {"ekf_stock_raw": "ekf_stock", "online_raw": "online", "prior_raw": "prior", "batch_raw": "batch"}
RAW_OF |= {"ffnn_raw": "ffnn", "online_noprior": "online"}
#: How each row is built: (family, settings). Families: wheel, prior, ekf, online, batch; settings
#: are ModelConfig fields for the networks and the prior (and OnlineConfig.average_steps for online
#: learning: "0" publishes the raw weights, as the paper does), (fusion, inputs) for the EKFs.
VARIANTS: dict[str, tuple[str, dict[str, str]]] = {
    "ekf_stock": ("ekf", {"fusion": "stock", "inputs": "bias_compensated"}),
    "ekf": ("ekf", {"fusion": "careful", "inputs": "bias_compensated"}),
    "online": ("online", {}),
    "online_unaveraged": ("online", {"average_steps": "0"}),
    "batch": ("batch", {}),
    "ffnn": ("batch", {"arch": "ffnn"}),
    "wheel": ("wheel", {}),
    "prior": ("prior", {}),
    "ekf_stock_raw": ("ekf", {"fusion": "stock", "inputs": "raw"}),
    "online_raw": ("online", {"inputs": "raw", "heading": "learned"}),
    "prior_raw": ("prior", {"inputs": "raw"}),
    "batch_raw": ("batch", {"inputs": "raw", "heading": "learned"}),
    "ffnn_raw": ("batch", {"arch": "ffnn", "inputs": "raw", "heading": "learned"}),
    "online_noprior": ("online", {"prior": "none", "inputs": "raw", "heading": "learned"}),
}


def start_index(valid: np.ndarray) -> int:
    idx = np.flatnonzero(valid)
    if len(idx) == 0:
        raise ValueError("sequence has no valid label")
    return int(idx[0])


class NothingLearned(ValueError):
    """A training stream from which the online learner could not learn (a user's data: one line)."""


@dataclass
class SeqInputs:
    """A recording as the methods see it: the samples and the shared gyro-bias estimate along it
    (and, for a stream whose labels teach, which labels the label check lets through)."""

    data: FusedArrays
    bias: BiasTrack
    masks: LabelMasks | None = None
    estimator: GyroBiasEstimator | None = None  # the estimator after the last sample (a recording that continues)
    _u_comp: np.ndarray | None = field(default=None, init=False, repr=False)

    @property
    def u_comp(self) -> np.ndarray:
        """(N, 8) samples with wz minus the bias estimate at each sample."""
        if self._u_comp is None:
            self._u_comp = self.bias.compensated(self.data.u)
        return self._u_comp

    def u_for(self, inputs: str) -> np.ndarray:
        """The samples a method with ModelConfig.inputs-style `inputs` consumes."""
        if inputs == "bias_compensated":
            return self.u_comp
        if inputs == "raw":
            return self.data.u
        raise ValueError(f"unknown inputs {inputs!r}")


def robot_limits(robot: RobotDescription) -> tuple[float, float] | None:
    """The robot's (v_max, w_max) for the label check (None: no speed check), as the trainer passes them."""
    return None if robot.limits is None else (robot.limits.v_max, robot.limits.w_max)


def training_inputs(
    data: FusedArrays,
    cfg: GyroBiasConfig | None = None,
    *,
    limits: tuple[float, float] | None = None,
    check: LabelCheckConfig | None = None,
    estimator: GyroBiasEstimator | None = None,
) -> SeqInputs:
    """A labelled stream that teaches: its labels judged by the label check (label_masks, the online
    learner's rule), the estimator (a new one, or `estimator` continued) on standstills and the
    headings of the labels taken."""
    est = estimator if estimator is not None else GyroBiasEstimator(cfg)
    masks = label_masks(data.u, data.label, data.valid, seq=data.seq, t=data.t, limits=limits, cfg=check, bias=est)
    assert masks.bias is not None
    return SeqInputs(data, masks.bias, masks, est)


def sequence_inputs(
    data: FusedArrays, cfg: GyroBiasConfig | None = None, estimator: GyroBiasEstimator | None = None
) -> SeqInputs:
    """A test sequence of the paper protocol: standstills only (its labels are reference, never input);
    `estimator`: continue that one (a later window of the training recording: the same power-up)."""
    return SeqInputs(data, estimate_bias(data.u, seq=data.seq, cfg=cfg, estimator=estimator), estimator=estimator)


def periods(data: FusedArrays) -> np.ndarray:
    """(N,) sample periods each sample's step covers: 1 + the samples lost just before it (the live
    gap rule; longer holes than the bridge gap are split off before, datasets.split_at_holes)."""
    return 1.0 + lost_before(data)


def integrate_from_start(data: FusedArrays, deltas: np.ndarray) -> np.ndarray:
    """deltas (N, 3): row n is the increment of sample n (over one period; scaled by the periods a
    step after lost samples covers). Returns est (N - s0, 3) from label[s0]."""
    s0 = start_index(data.valid)
    k = periods(data)
    if np.any(k != 1.0):
        deltas = deltas * k[:, None]
    return se2.integrate(data.label[s0], deltas[s0 + 1 :])


def padded_windows(u: np.ndarray, T: int) -> np.ndarray:
    """(N, T, C): row n is the window ending at sample n; the first T-1 are padded with sample 0."""
    u = np.asarray(u, dtype=np.float32)
    pad = np.repeat(u[:1], T - 1, axis=0)
    return make_windows(np.concatenate([pad, u]), T)


# ---------------------------------------------------------------------------------------------
# Trajectories


def wheel_trajectory(inp: SeqInputs, robot: RobotDescription) -> np.ndarray:
    data = inp.data
    return integrate_from_start(data, robot.wheel_deltas(data.u[:, 0], data.u[:, 1]))


def prior_trajectory(inp: SeqInputs, cfg: ModelConfig) -> np.ndarray:
    return integrate_from_start(inp.data, prior_of(cfg, padded_windows(inp.u_for(cfg.inputs), cfg.T)))


def predictor_trajectory(inp: SeqInputs, predictor: Predictor) -> np.ndarray:
    data = inp.data
    s0 = start_index(data.valid)
    windows = padded_windows(inp.u_for(predictor.cfg.inputs), predictor.cfg.T)
    deltas = np.zeros((len(data), 3))
    deltas[s0 + 1 :] = predictor.predict_batch(windows[s0 + 1 :], batch=PREDICT_CHUNK)
    return integrate_from_start(data, deltas)


@dataclass
class EkfModel:
    noise: EkfNoise
    gyro_bias: float  # constant subtracted from wz on top of `inputs` (0 for compensated samples)
    track_eff: float
    report: dict
    inputs: str = "bias_compensated"
    fusion: str = "careful"


#: What each EKF configuration never fuses (tune_ekf's `not_fused`): the careful one trusts the gyro
#: for yaw rate (the wheels' ω is wrong by the floor-dependent track on a skid-steer robot).
EKF_FUSIONS: dict[str, tuple[str, ...]] = {"careful": ("r_wheel_vyaw",), "stock": ()}
#: Whether each configuration fuses a sample's rates before integrating them over the sample's interval
#: (EkfNoise.rates_over_interval): the careful one knows the fused samples' timing convention; the stock
#: one keeps robot_localization's predict-then-fuse order, whose pose lags the rates by one sample.
EKF_RATES_OVER_INTERVAL: dict[str, bool] = {"careful": True, "stock": False}


def fit_ekf(train: SeqInputs, robot: RobotDescription, fusion: str = "careful", inputs: str = "bias_compensated"):
    """tune_ekf on the training stream. Compensated inputs: the shared estimator removed the bias, so
    tuning keeps it at 0; raw inputs (before the shared gyro-bias handling): tune_ekf measures one constant bias on it.
    Only the labels the label check takes count, and no tuning window spans lost samples (the label
    after a gap starts a new one)."""
    d = train.data
    usable = d.valid.copy() if train.masks is None else d.valid & train.masks.taken
    usable[1:] &= np.diff(d.seq) == 1
    noise, report = tune_ekf(
        train.u_for(inputs),
        d.label,
        usable,
        track_eff=robot.track_eff,
        gyro_bias=0.0 if inputs == "bias_compensated" else None,
        not_fused=EKF_FUSIONS[fusion],
        rates_over_interval=EKF_RATES_OVER_INTERVAL[fusion],
    )
    return EkfModel(noise, float(report["gyro_bias"]), robot.track_eff, report, inputs, fusion)


def ekf_trajectory(inp: SeqInputs, ekf: EkfModel) -> np.ndarray:
    """The EKF from label[s0] over the samples after it, its velocity state from sample s0 (wheel vx,
    vy = 0, compensated ω: a recording cut in time starts in motion; tune_ekf's windows and the outage
    protocol start the same way); a step after lost samples predicts over their periods too
    (common/odometry/ekf.run_ekf, with each sample's own period)."""
    data = inp.data
    s0 = start_index(data.valid)
    start = data.label[s0]
    u_all = inp.u_for(ekf.inputs)
    u = u_all[s0 + 1 :]
    dts = (DT * periods(data)[s0 + 1 :]).tolist()
    f = PlanarEkf(ekf.noise, track_eff=ekf.track_eff, start=start, gyro_bias=ekf.gyro_bias)
    state = f.state
    state[STATE.index("vx")], _ = wheel_twist(u_all[s0, 0], u_all[s0, 1], ekf.track_eff)
    state[STATE.index("vyaw")] = u_all[s0, WZ] - ekf.gyro_bias
    f.restore(state, f.full_covariance)
    poses = np.array([f.step(row, dt)[0] for row, dt in zip(u, dts)]).reshape(-1, 3)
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
    learner: OnlineLearner | None = None  # online learning: the learner itself (the outage protocol continues it)


def batch_predictor(snap: WeightSnapshot, cfg: ModelConfig) -> Predictor:
    """A snapshot as the evaluation predicts with it: Predictor.from_snapshot, the inference service's
    path (ONNX Runtime by default), checked on the snapshot's probe."""
    return Predictor.from_snapshot(snap, expected=cfg)


def snapshot_predictor(
    model: torch.nn.Module, cfg: ModelConfig, norm: Normalizer, *, version: int, step: int, samples_seen: int
) -> Predictor:
    """Model → WeightSnapshot → Predictor: the path a published snapshot takes to inference."""
    model.eval()
    snap = to_snapshot(model, cfg, norm, robot="eval", version=version, step=step, samples_seen=samples_seen)
    return batch_predictor(snap, cfg)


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
    limits: tuple[float, float] | None = None,
) -> TrainResult:
    """One pass over the stream in order, as the trainer service does (with the robot's limits for
    the label check); optional learning curve: every `curve_every` samples the learner's snapshot is
    evaluated by `curve_fn`."""
    learner = OnlineLearner(model_cfg, online_cfg, limits=limits)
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
            curve.append((i, curve_fn(batch_predictor(snap, model_cfg))))
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.3f}" if losses else "-", refresh=False)
            t0 = time.perf_counter()
    train_s += time.perf_counter() - t0
    bar.close()
    if learner.norm is None:
        counts = learner.intake.check.counts
        refused = {k: n for k, n in counts.items() if k not in (OK, UNKNOWN) and n}
        why = ""
        if refused:
            judged = sum(counts.values())
            why = (
                f": the label check refused {sum(refused.values()):,} of {judged:,} labels ("
                + ", ".join(f"{k} {n:,}" for k, n in sorted(refused.items(), key=lambda kv: -kv[1]))
                + "; docs/fused.md): labels that disagree with the robot's own wheels and gyro this much "
                "(a GNSS track's heading, a jittery VIO) cannot teach a step's motion"
            )
        raise NothingLearned(f"the training stream has fewer taught windows than the warm-up: nothing learned{why}")
    version += 1
    snap = learner.snapshot("eval", version)
    predictor = batch_predictor(snap, model_cfg)
    if curve_fn is not None and (not curve or curve[-1][0] != learner.samples_seen):
        curve.append((learner.samples_seen, curve_fn(predictor)))
    info: dict[str, Any] = {
        "samples_seen": learner.samples_seen,
        "pairs_seen": learner.pairs_seen,
        "steps": learner.steps,
        "pairs_unused": len(learner.pending),
        "pairs_rejected": learner.intake.rejected,
        "pairs_held": len(learner.intake.holding),
        "label_verdicts": dict(learner.intake.check.counts),
        "dropped": learner.dropped,
        "final_loss_mean_last_100": float(np.mean(losses[-100:])) if losses else float("nan"),
        "lr": online_cfg.lr,
        "batch_size": online_cfg.batch_size,
        "warmup": online_cfg.warmup,
        "heading": None if learner.heading is None else learner.heading.status(),
    }
    log.info("%s: %d steps on %d samples in %.1f s", desc, learner.steps, learner.samples_seen, train_s)
    if learner.bias is not None:
        info["bias_final"] = learner.bias.status()
    return TrainResult(predictor, train_s, learner.steps, info, curve, losses, learner)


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


def stream_pairs(
    data: FusedArrays, T: int, u: np.ndarray | None = None, keep: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """training_pairs of a recording, split at sequence gaps (no window spans a lost sample);
    u: the samples the model sees (default data.u); keep (N,): the samples whose pair may be used
    (LabelMasks.taught: the pairs the online learner would have been taught)."""
    u = data.u if u is None else u
    breaks = np.flatnonzero(np.diff(data.seq) != 1) + 1
    ws, ts = [], []
    for idx in np.split(np.arange(len(data)), breaks):
        if len(idx) >= T:
            w, t = training_pairs(u[idx], data.label[idx], data.valid[idx], T)
            if keep is not None:
                ends = idx[T - 1 :][make_targets(data.label[idx], data.valid[idx])[1][T - 1 :]]  # each pair's sample
                w, t = w[keep[ends]], t[keep[ends]]
            ws.append(w)
            ts.append(t)
    if not ws:
        raise ValueError("no training pair in the training stream")
    return np.concatenate(ws), np.concatenate(ts)


def _l1(model: torch.nn.Module, x: np.ndarray, y: np.ndarray, loss: CorrectionLoss, chunk: int = 4096) -> float:
    """The training loss (CorrectionLoss) over a whole set, in chunks."""
    model.eval()
    total = 0.0
    with torch.inference_mode():
        for i in range(0, len(x), chunk):
            xb, yb = torch.from_numpy(x[i : i + chunk]), torch.from_numpy(y[i : i + chunk])
            total += float(loss(model(xb), yb)) * len(xb)
    return total / len(x)


def train_batch(
    train: SeqInputs, model_cfg: ModelConfig, cfg: BatchConfig, *, desc: str = "batch learning", progress: bool = True
) -> TrainResult:
    t_start = time.perf_counter()
    data = train.data
    keep = None if train.masks is None else train.masks.taught
    windows, targets = stream_pairs(data, model_cfg.T, train.u_for(model_cfg.inputs), keep)
    n_train = int(round(len(windows) * (1.0 - cfg.val_fraction)))
    if n_train < cfg.batch_size or len(windows) - n_train < 1:
        raise ValueError(f"{len(windows)} pairs are too few for an 80/20 split with batch {cfg.batch_size}")
    w_tr, w_va = windows[:n_train], windows[n_train:]
    r_tr = targets[:n_train] - prior_of(model_cfg, w_tr)
    r_va = targets[n_train:] - prior_of(model_cfg, w_va)
    norm = Normalizer.fit_correction(model_cfg, w_tr, targets[:n_train])  # the online learner's rule
    x_tr, y_tr = norm.inputs(w_tr), norm.targets(r_tr)
    x_va, y_va = norm.inputs(w_va), norm.targets(r_va)
    model = build_model(model_cfg, seed=cfg.seed)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, betas=(cfg.beta1, cfg.beta2), eps=cfg.eps, foreach=True)
    loss_fn = CorrectionLoss(model_cfg)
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
        val = _l1(model, x_va, y_va, loss_fn)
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
    # Heading "auto": the online learner's rule (HeadingChoice, 30 s blocks) on the held-back tail,
    # the validation part the model never trained on; too short a tail keeps the gyro's heading.
    export_cfg, heading_info = model_cfg, None
    if model_cfg.heading == "auto":
        choice = HeadingChoice()
        model.eval()
        with torch.no_grad():
            d_th = model(torch.from_numpy(x_va)).numpy()[:, 2] * norm.target_std[2] + norm.target_mean[2]
        choice.add(-r_va[:, 2], d_th - r_va[:, 2])
        model, export_cfg, norm = with_heading(model, model_cfg, norm, choice.choice())
        heading_info = choice.status()
        log.info("%s: heading %s on the validation tail (%s)", desc, export_cfg.heading, heading_info)
    seconds = time.perf_counter() - t_start
    predictor = snapshot_predictor(model, export_cfg, norm, version=1, step=steps, samples_seen=len(data))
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
        "heading": heading_info,
    }
    return TrainResult(predictor, seconds, steps, info, [], losses)

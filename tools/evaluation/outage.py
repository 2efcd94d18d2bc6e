"""The deployment protocol: VIO outages in long sessions (`odomlearn eval`, stage `outage`).

How the system is used: the robot learns while VIO is healthy, then VIO goes away (a dark room, an
empty corridor, a crop row). Each **session** is a new power-up of the robot (its own simulator seed,
so its own gyro turn-on bias), at least 20 minutes long. While VIO is healthy:

- the online learner continues on the session's own labelled stream through the trainer's code path
  (common/learning/online.OnlineLearner.add and .step), starting from the snapshot trained on the training
  stream (model, optimiser and normalisation; a fresh bias estimator: a new power-up);
- the shared gyro-bias estimator (common/odometry/gyro_bias.py) runs on standstills and the VIO heading.

An **outage** starts at a random sample t0 after the first 5 minutes (with a valid label at t0 and at
t0 + D for every duration D; the seeds are in the report) and lasts 30, 60, 120 and 300 s: the four
durations share their starts (a 30 s outage from t0 is the first 30 s of the 300 s one from t0, so one
open-loop run gives all four), 100 starts give 100 outages per duration. Each start is an independent
trial branching from the session at t0 (trials may overlap): every
method starts from the VIO pose at t0 with its state frozen then — the online model's snapshot at t0,
the bias estimate at t0 (held for the whole outage: no method sees a label after t0) — integrates
samples t0+1 … t0+D open-loop, and is compared with VIO at t0 + D: position error ‖p − p_VIO‖ [m] and
heading error |wrap(θ − θ_VIO)| [rad].

**Recordings** (`odomlearn eval --test FILES`): the same protocol on the user's own test recordings
(each piece between data holes, datasets.split_at_holes, is a session): outages start after
``RECORDINGS.warmup_s``, the durations that fit in a recording (a start, a warm-up and the whole
outage inside it) are run and the others noted, and a window with lost samples is drawn again (the
batched EKF runs at the fixed period). The recording's labels inside the window are dropped: no
method sees one after t0, and the label at t0 + D is the reference it is scored against.

Methods: wheel (stock wheel odometry), ekf (the careful EKF), ekf_stock, prior (the gyro-wheel prior),
online (the session's online model at t0), batch (trained once on the training stream). The EKFs
start with their velocity state from the sample at t0 (wheel vx, compensated gyro ω), like tune_ekf's
windows. Every method that integrates the gyro sees the same compensated samples.
"""

from __future__ import annotations

import copy
import logging
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from functools import partial

import numpy as np
from tqdm import tqdm

from odomlearn.common.learning.online import OnlineLearner
from odomlearn.common.learning.predictor import Predictor
from odomlearn.common.learning.prior import prior_of
from odomlearn.common.odometry import se2
from odomlearn.common.odometry.ekf import run_ekf_batch
from odomlearn.common.odometry.gyro_bias import GyroBiasEstimator, compensate
from odomlearn.common.odometry.robot import RobotDescription
from odomlearn.common.wire.channels import DT
from odomlearn.tools.evaluation import datasets, methods
from odomlearn.tools.evaluation.methods import (
    PREDICT_CHUNK,
    EkfModel,
    SeqInputs,
    TrainResult,
    batch_predictor,
    padded_windows,
    training_inputs,
)

log = logging.getLogger("odomlearn.eval.outage")

DURATIONS = (30, 60, 120, 300)  # s
#: results.json "outage" method names → the evaluation's method keys (all the same here).
OUTAGE_METHODS = ("wheel", "ekf", "ekf_stock", "prior", "online", "batch")
SESSION_SEED = 3000  # session i uses SESSION_SEED + i; distinct from training (1000) and tests (2000–2018)
TRIAL_SEED = 4000  # trial start times: default_rng([TRIAL_SEED, session index, duration])


@dataclass(frozen=True)
class OutageConfig:
    sessions: int = 10
    session_s: float = 1200.0  # ≥ 20 min
    profile: str = "session"  # teleop with an operator's pauses (docs/simulator.md)
    warmup_s: float = 300.0  # outages begin after the first 5 minutes
    per_session: int = 10  # outage starts per session: 10 × 10 = 100 outages per duration
    durations: tuple[int, ...] = DURATIONS
    session_seed: int = SESSION_SEED
    trial_seed: int = TRIAL_SEED


QUICK = OutageConfig(sessions=1, session_s=420.0, warmup_s=60.0, per_session=3)
#: The protocol on test recordings: every recording is a session; a short warm-up (the label check's
#: longest stretch: the learner and the bias estimator have the training stream behind them) and
#: more starts per recording than per simulated session, since recordings are few.
RECORDINGS = OutageConfig(sessions=0, session_s=0.0, profile="recording", warmup_s=5.0, per_session=20)


@dataclass
class Session:
    """One stream the protocol branches outages from: a simulated session or a test recording
    (loaded when its turn comes: twenty minutes of samples each)."""

    name: str
    load: Callable[[], datasets.TrainingStream]
    info: dict = field(default_factory=dict)  # seed, profile, source
    spec: datasets.SimSpec | None = None  # simulated: its true motion can be simulated again
    # A later window of the training recording (the same power-up): the bias estimator and the
    # learner carry on from the training stream's end instead of starting as after a new power-up.
    bias_start: GyroBiasEstimator | None = None


@dataclass
class Trial:
    session: int  # index into the sessions
    t0: int  # sample index of the outage start (its label is the start pose)


@dataclass
class OutageResult:
    cfg: OutageConfig
    sessions: list[dict] = field(default_factory=list)
    trials: list[Trial] = field(default_factory=list)
    errors: dict[str, np.ndarray] = field(default_factory=dict)  # method → (n_trials, n_durations, 2) (xy, θ)
    curves: dict[str, np.ndarray] = field(default_factory=dict)  # method → (n_trials, seconds, 2): error after k+1 s
    # Diagnostic, simulated sessions only: the same outages against the simulator's true motion
    # (method → (n_trials, n_durations, 2)), and "vio": VIO's own error against it (the floor of any
    # comparison with VIO).
    truth_errors: dict[str, np.ndarray] = field(default_factory=dict)
    online: list[dict] = field(default_factory=list)  # per session: steps, final loss, bias status
    seconds: dict[str, float] = field(default_factory=dict)
    too_short: list[dict] = field(default_factory=list)  # per session: the durations it could not hold

    def table(self, errors: dict[str, np.ndarray] | None = None) -> dict[str, dict[str, dict[str, float]]]:
        """results.json "outage": {seconds: {method: {median_xy, p90_xy, median_theta, p90_theta}}}
        (errors against VIO; `errors` gives another set, e.g. truth_errors). A duration no session
        could hold is left out; the statistics are over the trials that ran it (counts())."""
        errors = self.errors if errors is None else errors
        out: dict[str, dict[str, dict[str, float]]] = {}
        for j, d in enumerate(self.cfg.durations):
            for m, e in errors.items():
                ran = np.isfinite(e[:, j, 0])
                if not ran.any():
                    continue
                xy, th = e[ran, j, 0], e[ran, j, 1]
                out.setdefault(str(d), {})[m] = {
                    "median_xy": float(np.median(xy)),
                    "p90_xy": float(np.percentile(xy, 90)),
                    "median_theta": float(np.median(th)),
                    "p90_theta": float(np.percentile(th, 90)),
                }
        return out

    def to_dict(self) -> dict:
        """Everything but the table: settings, sessions, every trial and its errors."""
        durs = [str(d) for d in self.cfg.durations]
        return {
            "config": asdict(self.cfg),
            "sessions": self.sessions,
            "trials": [
                {
                    **asdict(t),
                    "errors": {
                        m: {d: v for d, v, ok in zip(durs, e[i].round(6).tolist(), np.isfinite(e[i, :, 0])) if ok}
                        for m, e in self.errors.items()
                    },
                }
                for i, t in enumerate(self.trials)
            ],
            "online": self.online,
            "seconds": self.seconds,
            "against_truth": self.table(self.truth_errors) if self.truth_errors else None,
            "counts": self.counts(),
            "too_short": self.too_short,
        }

    def counts(self) -> dict[str, int]:
        """Trials per duration (a duration a session could not hold has none from it)."""
        if not self.errors:
            return {}
        e = next(iter(self.errors.values()))
        out = {str(d): int(np.isfinite(e[:, j, 0]).sum()) for j, d in enumerate(self.cfg.durations)}
        return {d: n for d, n in out.items() if n}


def session_specs(cfg: OutageConfig) -> list[datasets.SimSpec]:
    n = int(round(cfg.session_s / DT))
    return [
        datasets.SimSpec(
            f"session{i + 1:02d}_{cfg.profile}_s{cfg.session_seed + i}_{cfg.session_s:g}s",
            cfg.profile,
            cfg.session_seed + i,
            n,
            "session",
        )
        for i in range(cfg.sessions)
    ]


def fitting_durations(cfg: OutageConfig, n: int) -> tuple[int, ...]:
    """The durations a stream of n samples can hold: the warm-up, then the whole outage, inside it."""
    lo = int(round(cfg.warmup_s / DT))
    return tuple(d for d in cfg.durations if n - 1 - int(round(d / DT)) > lo)


def draw_trials(
    cfg: OutageConfig, index: int, valid: np.ndarray, lost: np.ndarray | None = None, durations=None
) -> list[Trial]:
    """Outage starts of one session: uniform after the warm-up, valid labels at the start and at the
    end of every duration (else drawn again); numpy default_rng([trial_seed, session index]).
    durations: those run on this session (default all); lost (N,): samples lost before each sample,
    a window with any is drawn again. No start can qualify: no trial (never an endless draw)."""
    durations = tuple(cfg.durations if durations is None else durations)
    if not durations:
        return []
    n_max = int(round(max(durations) / DT))
    ends = [int(round(d / DT)) for d in durations]
    lo, hi = int(round(cfg.warmup_s / DT)), len(valid) - 1 - n_max
    if hi <= lo:
        raise ValueError(f"a session of {len(valid) * DT:.0f} s is too short for {max(durations)} s outages")
    ok = valid[lo : hi + 1].copy()
    for n in ends:
        ok &= valid[lo + n : hi + 1 + n]
    if lost is not None and lost.any():
        gaps = np.concatenate([[0], np.cumsum(lost > 0)])  # gaps[i]: samples before i with a gap before them
        starts = np.arange(lo, hi + 1)
        ok &= gaps[starts + n_max + 1] - gaps[starts + 1] == 0
    if not ok.any():
        return []
    rng = np.random.default_rng([cfg.trial_seed, index])
    out: list[Trial] = []
    while len(out) < cfg.per_session:
        t0 = int(rng.integers(lo, hi + 1))
        if ok[t0 - lo]:
            out.append(Trial(index, t0))
    return out


def _online_snapshots(
    base: OnlineLearner,
    session: datasets.TrainingStream,
    starts: list[int],
    progress: bool,
    desc: str,
    continues: bool = False,
) -> tuple[dict[int, Predictor], dict]:
    """Continue the training-stream learner on one session (the trainer's code path); the snapshot
    at each outage start (after the learner has taken sample t0) as a Predictor. continues: the
    session is a later window of the training recording (the learner's stream and bias carry on)."""
    learner = copy.deepcopy(base)  # model, optimiser, normalisation, counters: the trainer's state
    if not continues:
        learner.intake.new_stream()
        learner.pending.clear()
        if learner.bias is not None:
            learner.bias.reset()  # a new power-up: the bias estimator starts from its prior
    want = sorted(set(starts))
    snaps: dict[int, Predictor] = {}
    k = 0
    steps0 = learner.steps
    for i, s in enumerate(tqdm(session.samples, desc=desc, unit="sample", leave=False, disable=not progress)):
        learner.add(s)
        while learner.ready():
            learner.step()
        while k < len(want) and want[k] == i:
            snap = learner.snapshot("eval", 1 + k)
            snaps[i] = batch_predictor(snap, learner.model_cfg)
            k += 1
    info = {
        "steps": learner.steps - steps0,
        "final_loss": learner.last_loss,
        "bias_final": None if learner.bias is None else learner.bias.status(),
    }
    return snaps, info


def _trial_inputs(inp: SeqInputs, t0: int, n: int, T: int) -> np.ndarray:
    """Compensated samples t0−T+1 … t0+n with the bias estimate frozen at t0 (windows need T−1 before)."""
    lo = max(0, t0 - T + 1)
    bias = inp.bias.frozen_from(t0)[lo : t0 + n + 1]
    u = compensate(inp.data.u[lo : t0 + n + 1], bias)
    if t0 - lo < T - 1:  # pad like the evaluation: copies of the first sample
        u = np.concatenate([np.repeat(u[:1], T - 1 - (t0 - lo), axis=0), u])
    return u


def _session_trials(
    res: OutageResult,
    data,
    inp: SeqInputs,
    mine: list[Trial],
    snaps: dict[int, Predictor],
    robot: RobotDescription,
    models: dict[str, object],
    prior_cfg,
    longest: int,
) -> dict[str, np.ndarray]:
    """Every method over the trials of one session: end poses at every duration and every second.
    Returns method → (n_trials, longest [s], 3) poses after each second of the outage."""
    T = prior_cfg.T
    n = int(round(longest / DT))
    sec = int(round(1.0 / DT))
    t0s = np.array([t.t0 for t in mine])
    starts = data.label[t0s]
    u_trials = np.stack([_trial_inputs(inp, t.t0, n, T) for t in mine])  # (B, T−1 + 1 + n, 8)
    raw_after = np.stack([data.u[t.t0 + 1 : t.t0 + n + 1] for t in mine])
    t_m = time.monotonic()
    deltas: dict[str, list[np.ndarray]] = {"wheel": [], "prior": [], "batch": [], "online": []}
    for t, u in zip(mine, u_trials):
        w = padded_windows(u, T)[T:]  # windows ending at t0+1 … t0+n
        deltas["prior"].append(prior_of(prior_cfg, w))
        if "batch" in models:
            deltas["batch"].append(models["batch"].predictor.predict_batch(w, batch=PREDICT_CHUNK))  # type: ignore[attr-defined]
        if "online" in models:
            deltas["online"].append(snaps[t.t0].predict_batch(w, batch=PREDICT_CHUNK))
    deltas["wheel"] = [robot.wheel_deltas(raw_after[..., 0], raw_after[..., 1])]
    res.seconds["predict"] = res.seconds.get("predict", 0.0) + time.monotonic() - t_m
    poses: dict[str, np.ndarray] = {}
    for m, dl in deltas.items():
        if dl:
            poses[m] = _poses_every(starts, np.concatenate(dl) if m == "wheel" else np.stack(dl), sec)
    t_e = time.monotonic()
    for m in ("ekf", "ekf_stock"):
        ekf = models.get(m)
        if not isinstance(ekf, EkfModel):
            continue
        if ekf.inputs == "bias_compensated":
            u_e = u_trials[:, T - 1 :]  # sample t0, then t0+1 … t0+n
        else:
            u_e = np.stack([data.u[t.t0 : t.t0 + n + 1] for t in mine])
        p = run_ekf_batch(u_e[:, 1:], starts, ekf.noise, ekf.track_eff, ekf.gyro_bias, first=u_e[:, 0])
        poses[m] = p[:, sec - 1 :: sec]
    res.seconds["ekf"] = res.seconds.get("ekf", 0.0) + time.monotonic() - t_e
    return poses


def starts_of(data, trials: list[Trial]) -> np.ndarray:
    """(B, 3) the VIO pose at each trial's start."""
    return data.label[[t.t0 for t in trials]]


def _pose_errors(ref: np.ndarray, est: np.ndarray) -> np.ndarray:
    """(..., 2): ‖p_ref − p_est‖ [m] and |wrap(θ_ref − θ_est)| [rad]."""
    d = ref - est
    return np.stack([np.hypot(d[..., 0], d[..., 1]), np.abs(se2.wrap(d[..., 2]))], axis=-1)


def _simulated_truth(spec: datasets.SimSpec, n: int) -> np.ndarray | None:
    """The simulator's true poses of a session (the simulator is deterministic: simulated again, ≈ 1 s)."""
    from odomlearn.common.sim.simulator import simulate

    trace = simulate(spec.profile, (n + 0.5) * DT, seed=spec.seed)
    return trace.truth[:n] if len(trace.truth) >= n else None


def _poses_every(start: np.ndarray, deltas: np.ndarray, every: int) -> np.ndarray:
    """start (B, 3) ⊞ deltas (B, n, 3) composed step by step (se2.compose); the pose after every
    `every`-th step, (B, n // every, 3)."""
    x = start
    out = []
    for k in range(deltas.shape[1]):
        x = se2.compose(x, deltas[:, k])
        if (k + 1) % every == 0:
            out.append(x)
    return np.stack(out, axis=1)


def _at_marks(e: np.ndarray, marks: list[int]) -> np.ndarray:
    """(B, n_sec, 2) → (B, durations, 2) at the given second indices; nan where one is −1 (a duration
    the session does not run)."""
    out = np.full((e.shape[0], len(marks), 2), np.nan)
    for j, k in enumerate(marks):
        if k >= 0:
            out[:, j] = e[:, k]
    return out


def simulated_sessions(
    cfg: OutageConfig, data_dir: str, *, regenerate: bool = False, progress: bool = True
) -> list[Session]:
    """cfg.sessions simulated sessions (cached in data_dir/outage)."""
    specs = session_specs(cfg)
    paths = [
        datasets.ensure_simulated(s, os.path.join(data_dir, "outage"), regenerate, progress)
        for s in tqdm(specs, desc="outage sessions", unit="session", disable=not progress)
    ]
    return [
        Session(s.name, partial(datasets.load_training, p, False), {"seed": s.seed, "profile": s.profile}, s)
        for s, p in zip(specs, paths)
    ]


def recorded_sessions(tests: list[datasets.TestSequence], bias_end: GyroBiasEstimator | None = None) -> list[Session]:
    """The test recordings (the pieces between their data holes) as sessions of the protocol;
    bias_end: the training stream's final bias estimator (carried on where a recording continues it)."""

    def stream(seq: datasets.TestSequence) -> datasets.TrainingStream:
        return datasets.TrainingStream(seq.path, list(datasets.samples_of(seq.data)), seq.data, seq.meta)

    return [
        Session(
            seq.name,
            partial(stream, seq),
            {"seed": None, "profile": seq.test_type, "source": seq.path, "continues": seq.continues},
            bias_start=bias_end if seq.continues else None,
        )
        for seq in tests
    ]


def run_outages(
    cfg: OutageConfig,
    sessions: list[Session],
    robot: RobotDescription,
    models: dict[str, object],
    prior_cfg,
    *,
    progress: bool = True,
) -> OutageResult:
    """The protocol over the sessions; models: the fitted "ekf", "ekf_stock" (EkfModel), "online",
    "batch" (TrainResult) of the paper protocol (those missing are skipped)."""
    res = OutageResult(cfg)
    t_all = time.monotonic()
    sec = int(round(1.0 / DT))
    n_all = max(cfg.durations)
    errors: dict[str, list[np.ndarray]] = {}
    truth_errs: dict[str, list[np.ndarray]] = {}
    limits = methods.robot_limits(robot)
    bar = tqdm(total=len(sessions) * cfg.per_session, desc="outage trials", unit="trial", disable=not progress)
    for i, sess in enumerate(sessions):
        stream = sess.load()
        data = stream.data
        # the estimator with standstills and the headings of the labels taken (the label check), causal
        inp = training_inputs(
            data, limits=limits, estimator=None if sess.bias_start is None else sess.bias_start.copy()
        )
        durs = fitting_durations(cfg, len(data))
        lost = datasets.lost_before(data)
        mine = draw_trials(cfg, i, data.valid, lost, durs)
        if len(durs) < len(cfg.durations) or not mine:
            res.too_short.append(
                {
                    "session": sess.name,
                    "duration_s": len(data) * DT,
                    "durations": [d for d in cfg.durations if d not in durs or not mine],
                    "why": "too short" if mine or not durs else "no start with valid labels and no lost sample",
                }
            )
        res.sessions.append(
            {
                "name": sess.name,
                **sess.info,
                "duration_s": len(data) * DT,
                "label_valid": float(data.valid.mean()),
                "still_fraction": float(inp.bias.still.mean()),
                "bias_final": inp.bias.final,
                "durations": list(durs) if mine else [],
                "starts_s": [round(t.t0 * DT, 2) for t in mine],
            }
        )
        bar.update(cfg.per_session)
        if not mine:
            continue
        snaps: dict[int, Predictor] = {}
        if "online" in models:
            t0 = time.monotonic()
            base = models["online"]
            assert isinstance(base, TrainResult) and base.learner is not None
            snaps, info = _online_snapshots(
                base.learner,
                stream,
                [t.t0 for t in mine],
                progress,
                f"online on {sess.name}",
                continues=sess.bias_start is not None,
            )
            res.online.append({"session": sess.name, **info})
            res.seconds["online_learning"] = res.seconds.get("online_learning", 0.0) + time.monotonic() - t0
        longest = max(durs)
        marks = [d - 1 if d in durs else -1 for d in cfg.durations]  # index of the pose after d seconds
        poses = _session_trials(res, data, inp, mine, snaps, robot, models, prior_cfg, longest)
        n_sec = next(iter(poses.values())).shape[1]
        idx = np.stack([t.t0 + sec * np.arange(1, n_sec + 1) for t in mine])  # (B, n_sec) samples
        ref, ok = data.label[idx], data.valid[idx]  # VIO after every second; valid at every duration

        for m, p in poses.items():
            e = np.full((len(mine), n_all, 2), np.nan)  # every session's curve as long as the longest outage
            e[:, :n_sec] = _pose_errors(ref, p)
            e[:, :n_sec][~ok] = np.nan  # a second that ends in a VIO dropout has no reference (never at a duration)
            errors.setdefault(m, []).append(e)
        truth = None if sess.spec is None else _simulated_truth(sess.spec, len(data))
        if truth is not None:
            # Motion since t0 in the start frame: the estimates from the VIO pose at t0, the truth from its own.
            base_est = starts_of(data, mine)[:, None, :]
            base_true = truth[[t.t0 for t in mine]][:, None, :]
            rel_true = se2.relative(base_true, truth[idx])
            for m, p in poses.items():
                e = _pose_errors(rel_true, se2.relative(base_est, p))
                truth_errs.setdefault(m, []).append(_at_marks(e, marks))
            vio = _pose_errors(rel_true, se2.relative(base_est, ref))
            truth_errs.setdefault("vio", []).append(_at_marks(vio, marks))
        res.trials += mine
    bar.close()
    order = [m for m in OUTAGE_METHODS if m in errors]
    res.curves = {m: np.concatenate(errors[m]) for m in order}
    idx_d = [d - 1 for d in cfg.durations]
    res.errors = {m: c[:, idx_d] for m, c in res.curves.items()}
    res.truth_errors = {m: np.concatenate(truth_errs[m]) for m in ["vio", *order] if m in truth_errs}
    res.seconds["total"] = time.monotonic() - t_all
    log.info("outage protocol: %d sessions, %d starts in %.0f s", len(sessions), len(res.trials), res.seconds["total"])
    return res

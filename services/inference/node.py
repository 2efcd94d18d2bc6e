"""The inference service loop.

On start it asks the trainer for the latest snapshot (`get` on the weights key: the first reply that
loads ends the wait, so queryables that never answer do not delay it), then follows new ones, and
serves the newest one it loaded on the same key (a restarted trainer continues above it). Each
snapshot is verified, turned into a predictor on the chosen backend (`--backend onnx`, the default:
an in-memory ONNX Runtime session, no torch in this process; or `torch`) and checked against
the trainer's torch output on the snapshot's probe before it is used (common/learning/predictor.py).
Samples arriving meanwhile wait in the inbox, so the window fills while the first model is built.
For every fused sample it publishes four odometries with their covariances
(common/odometry/outputs.py), the model's first and the fused one next (what consumers wait for): the
model's (the kinematic fallback, flagged, until a snapshot is loaded: the gyro-wheel prior, what an
untrained model predicts), the fused odometry (VIO while
healthy, the model through outages, common/odometry/fused.py), raw wheel odometry and the EKF
baseline; the open-loop ones from the first VIO pose it sees (the origin if none).

With --state FILE it saves what a restart needs (poses, covariances, the fused state, the error-model
fits, the gyro bias) and continues from it on start, so that a restart mid-outage does not re-anchor
the fused odometry: everything every 5 s and when an outage begins or ends, the part that changes
every sample (FILE.recent, a few KB) every --state-every seconds of sensor time.

Only snapshots signed by a trusted trainer key load (common/wire/signing.py), and only ones that
are newer in their trainer's lineage (SnapshotGate: no rollback, no lock-out by an inflated
version). A predicted step the robot cannot physically make falls back to that prior (flagged,
counted); a model that keeps doing it is unloaded and reported. Past what it can process it never
drops a sample's motion: a sample that waited more than --max-lag seconds is *late*: it is
integrated with the kinematic step and published flagged (`fallback`; the covariance grows by
that source's error model) without the model's time, so the output catches up and every pose
holds every sample's motion (status `samples.integrated` == the samples admitted; only an inbox overflow,
counted as shed, can lose samples, and those count as a gap). Every outgoing
message is validated: one that fails its schema is counted and dropped.
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
import os
import time

import numpy as np
import zenoh

from odomlearn.common.learning.config import ModelConfig
from odomlearn.common.learning.predictor import BACKENDS, DEFAULT_BACKEND, Predictor
from odomlearn.common.learning.snapshot import SnapshotError
from odomlearn.common.learning.windowing import StreamWindow
from odomlearn.common.odometry.ekf import EkfNoise, load_ekf_config
from odomlearn.common.odometry.fused import FusedConfig
from odomlearn.common.odometry.gyro_bias import compensate
from odomlearn.common.odometry.outputs import Estimate, Odometries
from odomlearn.common.odometry.plausibility import ModelHealth, StepBound
from odomlearn.common.odometry.robot import RobotDescription
from odomlearn.common.odometry.se2 import as_tuple
from odomlearn.common.ros2.cli import Ros2Options, add_ros2_output_args
from odomlearn.common.runtime import cli, statefile, zconf
from odomlearn.common.runtime.client import replies
from odomlearn.common.runtime.lifecycle import run_node
from odomlearn.common.runtime.node import (
    Counters,
    Every,
    Inbox,
    Publisher,
    SequenceGuard,
    Served,
    StatusResponder,
    StreamLiveness,
    undeclare,
)
from odomlearn.common.wire import codec, signing
from odomlearn.common.wire.keys import ODOM_SOURCES, Keys
from odomlearn.common.wire.messages import FusedSample, Odometry, WeightSnapshot
from odomlearn.common.wire.streamkey import StreamKey

log = logging.getLogger("odomlearn.inference")
RECENT = ".recent"  # suffix of the small, frequent part of the saved state


class LatencyLog:
    """Model latency per sample, kept as a bounded window for the periodic log."""

    def __init__(self, n: int = 2000) -> None:
        self.buf = np.zeros(n)
        self.i = 0
        self.count = 0

    def add(self, seconds: float) -> None:
        self.buf[self.i] = seconds
        self.i = (self.i + 1) % len(self.buf)
        self.count += 1

    def percentiles(self) -> dict:
        """p50/p99 in ms over the window (what the status query and the benchmark read)."""
        n = min(self.count, len(self.buf))
        if n == 0:
            return {"n": 0, "p50_ms": None, "p99_ms": None}
        b = self.buf[:n] * 1e3
        return {"n": n, "p50_ms": float(np.percentile(b, 50)), "p99_ms": float(np.percentile(b, 99))}

    def summary(self) -> str:
        p = self.percentiles()
        if p["n"] == 0:
            return "no predictions yet"
        return f"model latency p50 {p['p50_ms']:.3f} ms p99 {p['p99_ms']:.3f} ms (n={p['n']})"


class Inference:
    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        robot: RobotDescription,
        *,
        trusted: signing.TrustStore,
        ekf_noise: EkfNoise | None = None,
        gyro_bias: float = 0.0,
        query_timeout: float = 3.0,
        backend: str = DEFAULT_BACKEND,
        threads: int = 1,
        max_lag: float = 0.5,
        shutdown_budget: float = 2.0,
        ros2: Ros2Options | None = None,
        fused: FusedConfig | None = None,
        state_path: str | None = None,
        state_max_gap: float = 60.0,
        state_every: float = 0.2,
        state_full_every: float = 5.0,
        stream_key: StreamKey | None = None,
    ) -> None:
        self.session, self.keys, self.robot, self.trusted = session, keys, robot, trusted
        self.backend, self.threads, self.shutdown_budget = backend, threads, shutdown_budget
        self.expected = ModelConfig.for_robot(robot)  # a snapshot for another robot's prior is refused
        self.ekf_noise, self.gyro_bias = ekf_noise or EkfNoise(), gyro_bias
        self.counters = Counters()
        live = StreamLiveness(session, keys)
        self.guard = SequenceGuard(self.counters, "fused:", liveness=live, authenticated=stream_key is not None)
        self.window = StreamWindow(self.expected.T, self.expected.C)
        self.predictor: Predictor | None = None
        self.gate = signing.SnapshotGate()
        self.loaded: signing.Identity | None = None
        self.loaded_payload: bytes | None = None  # the newest snapshot loaded, encoded, for weight queries
        self.bound = StepBound.for_robot(robot)
        self.health = ModelHealth()
        self.unloaded: dict | None = None  # the last model unloaded for impossible steps (status)
        self.latency = LatencyLog()
        self.step_time = LatencyLog()  # handle_many()'s time per sample, a batch's shared out (what --speed must fit)
        self.odom = Odometries(robot, ekf_noise=self.ekf_noise, gyro_bias=gyro_bias, fused=fused)
        self.state_path, self.state_max_gap, self.state_every = state_path, state_max_gap, state_every
        self._fresh_start = True  # the next sample is the first this process handles
        self._outage = False
        self._restore()
        # A sample that waited more than max_lag seconds is late (counted): a backlog is worked off in
        # batches, its late samples integrated but only the newest published (handle_many), so the
        # output catches up. The buffer is bounded (past it the oldest are shed, counted, a gap): a
        # stall of a minute at 8x (a snapshot load, a loaded machine) must not reach that bound.
        self.fused = Inbox(
            FusedSample,
            self.counters,
            "fused",
            maxsize=15_000,  # 75 s at 8×, 10 min at 1× (~2 KB a sample: memory stays bounded)
            robot=keys.robot,
            policy="newest",
            max_age=max_lag,
            guard=self.guard,
            auth=stream_key,
        )
        self.snapshots = Inbox(WeightSnapshot, self.counters, "weights", maxsize=8, robot=keys.robot, policy="newest")
        self.subs = [
            session.declare_subscriber(keys.fused, self.fused),
            session.declare_subscriber(keys.weights, self.snapshots),
        ]
        self.pubs = {
            s: Publisher(session, keys.odom(s), Odometry, self.counters, f"odom/{s}", auth=stream_key)
            for s in ODOM_SOURCES
        }
        # Every odometry source also as a ROS 2 topic (rmw_zenoh), from the same messages.
        self.ros2 = None if ros2 is None else ros2.outputs(session, keys.robot, self.counters)
        if self.ros2 is not None:
            self.pubs = self.ros2.tee(self.pubs)
        self.token = session.liveliness().declare_token(keys.alive("inference"))
        self.status = StatusResponder(session, keys.status("inference"), self.counters, self._status_extra)
        self._log = Every(10.0, self._log_status)
        self._warn_dr = Every(60.0, lambda: None)
        self._save = Every(state_full_every, self.save_state)
        self._saved_stamp, self._saved_wall = 0, 0.0
        self.fetch_latest(query_timeout)
        # Declared after the fetch: this process's own get must not wait for its own queryable.
        self.served = Served(
            session, keys.weights, WeightSnapshot, lambda: self.loaded_payload, self.counters, "weights:served"
        )

    def _status_extra(self) -> dict:
        cur = self.loaded
        return {
            "model_version": -1 if self.predictor is None else self.predictor.version,
            "snapshot": None
            if cur is None or self.predictor is None
            else {"version": cur.version, "trainer": cur.trainer, "lineage": cur.lineage},
            "model_unloaded": self.unloaded,
            "backend": self.backend,
            "model_latency": self.latency.percentiles(),
            "step_time": self.step_time.percentiles(),
            "backlog": len(self.fused),
            "odometry": self.odom.status(),
            "samples": self._samples(),
        }

    def _samples(self) -> dict[str, int]:
        """Every admitted sample's motion is integrated; late ones behind a newer one are not published."""
        c = self.counters.snapshot()
        return {
            "admitted": c.get("fused:admitted", 0),
            "integrated": self.odom.integrated,
            "late": c.get("fused:late", 0),
            "unpublished": c.get("unpublished", 0),
            "shed": c.get("fused:shed", 0),
        }

    # -- snapshots -------------------------------------------------------------------------
    def fetch_latest(self, timeout: float) -> None:
        """A late joiner asks the trainer for the latest snapshot instead of waiting for the next. Each
        reply goes the way a published snapshot goes (validation, signature, gate, probe); the first
        that loads ends the query."""
        for sample in replies(self.session, self.keys.weights, timeout):
            self.snapshots(sample)
            self.counters.add("weights:from_query")
            if self._load_pending_snapshots():
                break

    def _load_pending_snapshots(self) -> bool:
        """Verifies and judges the queued snapshots, loads the ones that pass; True if one was loaded."""
        loaded = False
        for snap in self.snapshots.drain():
            try:  # authenticity first: a forgery is counted as such even when it also looks stale
                self.trusted.verify(snap)
            except signing.SignatureError as exc:
                self.counters.add(f"weights:rejected:{exc.reason}")
                log.warning("snapshot rejected: %s", exc)
                continue
            verdict = self.gate.judge(snap)
            if verdict is not None:  # not newer in its lineage: no rollback, no replay
                self.counters.add(f"weights:{verdict}")
                if verdict != "stale":
                    log.warning("snapshot %s not loaded: %s", signing.Identity.of(snap), verdict)
                continue
            try:
                predictor = Predictor.from_snapshot(snap, self.expected, self.backend, self.threads)
            except SnapshotError as exc:
                self.counters.add(f"weights:rejected:{exc.reason}")
                log.warning("snapshot rejected: %s", exc)
                continue
            self.predictor, self.loaded = predictor, signing.Identity.of(snap)
            self.loaded_payload, loaded = codec.encode(snap), True
            self.gate.loaded(snap)
            self.health.reset()
            self.counters.add("weights:loaded")
            log.info(
                "loaded snapshot %s (step %d, %d samples) on %s",
                self.loaded,
                snap.step,
                snap.samples_seen,
                self.backend,
            )
        return loaded

    def _unload(self) -> None:
        """The loaded model keeps predicting steps the robot cannot make: back to the kinematic fallback
        until the trainer publishes a newer snapshot (this version and its predecessors are refused)."""
        assert self.loaded is not None
        self.gate.block(self.loaded)
        h = self.health
        self.unloaded = {
            "version": self.loaded.version,
            "trainer": self.loaded.trainer,
            "lineage": self.loaded.lineage,
            "impossible": h.bad,
            "of": len(h.recent),
            "last": h.last_reason,
        }
        log.error(
            "model %s unloaded: %d of its last %d steps were physically impossible (last: %s); "
            "the kinematic fallback (the gyro-wheel prior) until a newer snapshot arrives",
            self.loaded,
            h.bad,
            len(h.recent),
            h.last_reason,
        )
        self.counters.add("model:unloaded")
        self.predictor = None

    # -- state across restarts -----------------------------------------------------------------
    def _restore(self) -> None:
        if not self.state_path:
            return
        try:
            raw = statefile.load_json(self.state_path)
            if raw:
                try:
                    recent = statefile.load_json(self.state_path + RECENT)
                except ValueError as exc:
                    log.warning("recent state not used: %s", exc)
                    recent = None
                self.odom.restore(raw, recent)
        except ValueError as exc:
            self.counters.add("state:unusable")
            log.warning("state %s not used: %s; the odometries start afresh", self.state_path, exc)
            return
        if raw:
            f = self.odom.fused
            log.info(
                "restored the odometries from %s (stream %d seq %d; fused %s, last good VIO %s s before)",
                self.state_path,
                self.odom.stream,
                self.odom.seq,
                "in an outage" if f.in_outage else "following VIO",
                "never" if f.vio_age is None else f"{f.vio_age:.1f}",
            )

    def save_state(self, full: bool = True) -> None:
        """full: everything, to --state (every few seconds, when an outage begins or ends, at exit);
        else the small part that changes every sample, to --state + ".recent" (often)."""
        if not self.state_path:
            return
        st = self.odom.state(models=full)
        if st:
            try:
                statefile.save_json(self.state_path if full else self.state_path + RECENT, st)
            except (OSError, ValueError) as exc:
                self.counters.add("state:save_failed")
                log.warning("could not save the state to %s: %s", self.state_path, exc)
            self._saved_stamp = st["stamp"]

    def _save_recent(self) -> None:
        """The small state after at least state_every seconds of sensor time (and 50 ms of wall time)."""
        stamp = self.odom.stamp
        if stamp is not None and stamp - self._saved_stamp >= self.state_every * 1e9:
            now = time.monotonic()
            if now - self._saved_wall >= 0.05:
                self._saved_wall = now
                self.save_state(full=False)

    # -- samples -----------------------------------------------------------------------------
    def handle(self, s: FusedSample, late: bool = False) -> None:
        """One sample (see handle_many)."""
        self.handle_many([(s, late)])

    def handle_many(self, items: list[tuple[FusedSample, bool]]) -> None:
        """Where samples go, in arrival order: each one's window (wz bias-compensated) → one model call
        for all of them → each one's learned δx (or the kinematic fallback, flagged: no model, window
        filling, implausible step) → Odometries.step (corrected, fused with the label check, wheel,
        EKF) → one Odometry per source → the state file.

        A backlog is worked off as one batch: the network costs ~0.2 ms a window batched against
        ~0.5 ms alone, so every sample keeps its model prediction when the service falls behind; the
        windows of a batch see the gyro-bias estimate as it stood before the batch (it moves by
        µrad/s per sample). A late sample (it waited more than --max-lag) with a newer one already in
        hand is integrated but not published (counted ``unpublished``): its estimate is stale and
        publishing it is most of a step's cost; the batch's newest sample, and any at which the
        fused odometry enters or leaves an outage, are always published. Then the small restart state
        (every --state-every seconds of sensor time)."""
        if not items:
            return
        if self._fresh_start:
            self._continue_or_not(items[0][0])
        t_start = time.perf_counter()
        bias = self.odom.bias.bias
        pushed = [self.window.push(s.seq, compensate(s.u(), bias)) for s, _ in items]
        predictor = self.predictor
        full = [i for i, w in enumerate(pushed) if w is not None]
        windows = [w for w in pushed if w is not None]
        preds: dict[int, tuple[float, float, float]] = {}
        if predictor is not None and windows:
            t0 = time.perf_counter()
            out: list | np.ndarray  # one window (the live path, no batch to build) or a batch
            out = [predictor.predict(windows[0])] if len(windows) == 1 else predictor.predict_batch(np.stack(windows))
            per = (time.perf_counter() - t0) / len(full)
            for i, d in zip(full, out):
                preds[i] = as_tuple(d)
                self.latency.add(per)
        last = len(items) - 1
        for i, (s, late) in enumerate(items):
            self._step(s, preds.get(i), publish=not late or i == last)
        if self.state_path:  # once a batch: an fsync'ed file per sample would cost more than the step
            self._save_recent()
        per_step = (time.perf_counter() - t_start) / len(items)
        for _ in items:
            self.step_time.add(per_step)

    def _step(self, s: FusedSample, d_pred: tuple[float, float, float] | None, publish: bool) -> None:
        """One sample's motion into every odometry, and its four estimates out (if publish)."""
        # The model's version as this sample's estimate used it (an unload below counts from the next).
        predictor = self.predictor
        version = -1 if predictor is None else predictor.version
        d_model = None  # the kinematic fallback (flagged): no snapshot yet, the window still filling, or implausible
        d_wheel = self.robot.wheel_step(s.v_l, s.v_r)
        if predictor is not None and d_pred is not None:
            why = self.bound.violation(d_pred, d_wheel, s.wz)
            if why is None:
                d_model = d_pred
            else:  # impossible for this robot: the wheels' δ, flagged as a fallback
                self.counters.add("model:implausible")
            if self.health.record(why):
                self._unload()
        # Estimates come in publishing order: the model's first, the fused one next (what consumers
        # wait for), the two baselines after them. Each is validated before it leaves: a value outside
        # the schema is counted and dropped, never raised.
        estimates = self.odom.step(s.stream, s.seq, s.stamp, s.u(), s.label_pose(), d_model, d_wheel)
        if publish:  # each as soon as it is known
            for e in estimates:
                self.pubs[e.source].publish(**odometry_fields(self.keys.robot, s, e, version))
        held = [] if publish else list(estimates)  # the generator must run to its end either way
        switched = self.odom.fused.in_outage != self._outage
        if held and switched:  # an outage's first and last samples are always published
            for e in held:
                self.pubs[e.source].publish(**odometry_fields(self.keys.robot, s, e, version))
        self.counters.add("published" if publish or switched else "unpublished")
        if switched:  # an outage begins or ends: save now
            self._outage = self.odom.fused.in_outage
            self.save_state()

    def _continue_or_not(self, s: FusedSample) -> None:
        """The first sample this process handles: continue a restored state only if it follows it."""
        self._fresh_start = False
        if not self.odom.restored:
            return
        why = self.odom.accepts(s.stream, s.seq, s.stamp, self.state_max_gap)
        if why is not None:
            log.warning("saved state not continued: %s; the odometries start afresh", why)
            self.counters.add("state:not_continued")
            self.odom = Odometries(
                self.robot, ekf_noise=self.ekf_noise, gyro_bias=self.gyro_bias, fused=self.odom.fused_cfg
            )
            return
        self.counters.add("state:continued")
        assert self.odom.seq is not None
        log.info("continuing the saved odometries (%d samples lost meanwhile)", max(s.seq - self.odom.seq - 1, 0))

    def spin_once(self, timeout: float = 0.05, max_busy: float = 0.2) -> None:
        self._load_pending_snapshots()
        self.fused.wait(timeout)
        # A backlog is worked off in slices, so that status queries and snapshots are served meanwhile.
        t_end = time.monotonic() + max_busy
        while items := self.fused.drain_marked(50):  # in order and admitted (the inbox's guard)
            self.handle_many(items)
            if time.monotonic() >= t_end:
                break
        self.status.poll()
        self.served.poll()
        self._log()
        self._save()

    def _log_status(self) -> None:
        v = "none (kinematic fallback)" if self.predictor is None else f"v{self.predictor.version}"
        f = self.odom.fused.status()
        why = ", ".join(f"{k} {n}" for k, n in sorted(f["rejected"].items()))
        log.info(
            "snapshot %s, %s | fused: %s, %d VIO poses rejected%s, %d outages, dead-reckoning disagrees with "
            "%.0f %% of the followed VIO steps | samples %s | %s",
            v,
            self.latency.summary(),
            "outage" if f["outage"] else "following VIO",
            f["rejections"],
            f" ({why})" if why else "",
            f["outages"],
            100 * f["dr_disagreement"],
            " ".join(f"{k}={n}" for k, n in self._samples().items()),
            self.counters,
        )
        if f["dr_disagreement"] > 0.5 and self._warn_dr.due():
            log.warning(
                "the dead-reckoning (%s) disagrees with a VIO that passes every check on %.0f %% of steps: "
                "following VIO (re-anchored at every step); the robot description or the IMU mount may be off "
                "(odomlearn calibrate), or the model is still young",
                "kinematic fallback" if self.predictor is None else "learned",
                100 * f["dr_disagreement"],
            )

    def close(self) -> None:
        # What was accepted is still processed (for up to shutdown_budget seconds); the rest counted.
        undeclare(*self.subs)
        t_end = time.monotonic() + self.shutdown_budget
        while len(self.fused) and time.monotonic() < t_end:
            self.handle_many(self.fused.drain_marked(100))
        if left := len(self.fused):
            self.counters.add("fused:discarded_at_shutdown", left)
            log.warning("shutdown: %d accepted samples not processed", left)
        self.save_state()
        self._log_status()
        undeclare(self.token, self.status, self.served)
        if self.ros2 is not None:
            self.ros2.close()


def odometry_fields(robot: str, s: FusedSample, e: Estimate, version: int) -> dict:
    """The Odometry message fields of one source's estimate for sample s."""
    fused = e.source == "fused"
    c = e.correction
    return dict(
        robot=robot,
        stream=s.stream,
        seq=s.seq,
        stamp=s.stamp,
        source=e.source,
        fallback=e.fallback,
        model_version=version if e.source == "model" or (fused and e.driven_by == "learned") else -1,
        pose={"x": e.pose[0], "y": e.pose[1], "theta": e.pose[2]},
        delta={"x": e.delta[0], "y": e.delta[1], "theta": e.delta[2]},
        covariance=[float(v) for v in np.ravel(e.covariance)],
        driven_by=e.driven_by,
        vio_age=None if e.vio_age is None else min(e.vio_age, 1e7),
        correction_pending=None if c is None else {"x": c[0], "y": c[1], "theta": c[2]},
    )


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser("odomlearn inference", "Publish the corrected and the fused odometry and the wheel/EKF baselines.")
    p.add_argument(
        "--ekf-config",
        default=os.environ.get("ODOMLEARN_EKF_CONFIG"),
        help="EKF noise file written by `odomlearn tune-ekf` (default: the robot description's)",
    )
    p.add_argument("--query-timeout", type=float, default=3.0, help="seconds to wait for the latest snapshot")
    p.add_argument(
        "--backend",
        choices=BACKENDS,
        default=DEFAULT_BACKEND,
        help="the model's runtime: onnx (ONNX Runtime, no torch needed) or torch",
    )
    p.add_argument("--threads", type=int, default=1, help="the backend's CPU threads (1 keeps latency steady)")
    p.add_argument(
        "--trusted-keys",
        action="append",
        default=None,
        metavar="PATH",
        help="trainer public key(s) whose snapshots load: a PEM file (may hold several) or a directory of "
        f"*.pub, repeatable (env {signing.ENV_TRUSTED_KEYS}, {os.pathsep!r}-separated)",
    )
    p.add_argument(
        "--max-lag",
        type=float,
        default=0.5,
        help="seconds a sample may wait; a later one is integrated (with its model prediction) but published "
        "only if no newer sample is in hand (status samples.unpublished)",
    )
    p.add_argument(
        "--state",
        metavar="FILE",
        default=os.environ.get("ODOMLEARN_INFERENCE_STATE"),
        help="save the odometries' state here and continue from it on start (restart safety; "
        "env ODOMLEARN_INFERENCE_STATE; default: none, a restart re-anchors)",
    )
    p.add_argument(
        "--state-every",
        type=float,
        default=0.2,
        help="seconds of sensor time between saves of the poses (FILE.recent; the whole state every 5 s of wall time)",
    )
    p.add_argument(
        "--state-max-gap",
        type=float,
        default=60.0,
        help="seconds of sensor time a saved state may be behind the first new sample and still be continued",
    )
    d = FusedConfig()
    g = p.add_argument_group("fused odometry (VIO while healthy, the learned odometry through outages)")
    g.add_argument("--stale-after", type=float, default=d.stale_after, help="s without a good VIO pose: an outage")
    g.add_argument(
        "--gate-sigma",
        type=float,
        default=d.gate_sigma,
        help="a VIO step this many σ from the dead-reckoned one counts as a disagreement (reported, not acted on)",
    )
    g.add_argument(
        "--converge-time", type=float, default=d.converge_time, help="s over which a correction is spread (0: off)"
    )
    g.add_argument(
        "--converge-distance",
        type=float,
        default=0.0,
        help="m of motion over which a correction is spread (0: off; with --converge-time both count)",
    )
    g.add_argument("--max-correction-speed", type=float, default=d.max_correction_speed, help="m/s, fastest correction")
    g.add_argument("--max-correction-rate", type=float, default=d.max_correction_rate, help="rad/s, fastest correction")
    cli.add_stream_key(p)
    cli.add_robot_description(p)
    add_ros2_output_args(p)
    return p


def fused_config(args: argparse.Namespace) -> FusedConfig:
    try:
        return FusedConfig(
            stale_after=args.stale_after,
            gate_sigma=args.gate_sigma,
            converge_time=args.converge_time or None,
            converge_distance=args.converge_distance or None,
            max_correction_speed=args.max_correction_speed,
            max_correction_rate=args.max_correction_rate,
        )
    except ValueError as exc:
        raise SystemExit(f"error: fused odometry: {exc}") from None


def main(argv: list[str] | None = None) -> int:
    args = cli.parse_args(build_parser(), argv)
    needs = {"onnx": "onnxruntime", "torch": "torch"}[args.backend]
    if importlib.util.find_spec(needs) is None:  # say so now, not at the first snapshot
        hint = "pip install -r requirements/robot.txt" if args.backend == "onnx" else "pip install odomlearn (torch)"
        raise SystemExit(f"odomlearn inference: --backend {args.backend} needs {needs}, not installed ({hint})")
    try:
        trusted = (
            signing.TrustStore.from_paths(args.trusted_keys)
            if args.trusted_keys
            else signing.TrustStore.from_env(os.environ.get(signing.ENV_TRUSTED_KEYS))
        )
    except signing.KeyFileError as exc:
        log.error("FATAL: %s", exc)
        return 2
    if not trusted:
        log.error(
            "FATAL: no trusted trainer key: pass --trusted-keys FILE (the trainer's trainer.pub, from "
            "`odomlearn keygen`) or set %s; unsigned snapshots are never loaded",
            signing.ENV_TRUSTED_KEYS,
        )
        return 2
    stream_key = cli.stream_key_from(args, "odomlearn inference")
    robot = cli.robot_from(args)
    noise, gyro_bias = load_ekf_config(args.ekf_config or robot.ekf_path())
    fused = fused_config(args)
    return run_node(
        args,
        lambda session: Inference(
            session,
            zconf.keys_from(args),
            robot,
            trusted=trusted,
            ekf_noise=noise,
            gyro_bias=gyro_bias,
            query_timeout=args.query_timeout,
            backend=args.backend,
            threads=args.threads,
            max_lag=args.max_lag,
            ros2=Ros2Options.from_args(args),
            fused=fused,
            state_path=args.state,
            state_max_gap=args.state_max_gap,
            state_every=args.state_every,
            stream_key=stream_key,
        ),
    )

"""The trainer service loop.

Subscribes to fused samples (validated and order-checked before they reach the learner; a bounded
FIFO that sheds, and counts, what arrives past it), checks their labels against the robot's own
wheels and gyro before they teach (common/learning/online.LabelIntake: a frozen, scaled, jumping or
impossible VIO teaches nothing, counted by reason in status `labels`), trains on every full mini-batch in the service's
own thread (never in a Zenoh callback), publishes a signed WeightSnapshot every --publish-every
steps, answers `get` on the weights key with the latest one, and checkpoints model + optimiser at
every publish (before the snapshot leaves), so that a restarted trainer resumes its training run
without rollback. A checkpoint that cannot be loaded is moved aside with one log line; the previous
one (``.prev``) is tried next, then a fresh start (a new lineage).

A version number is never published twice with different weights. A resumed trainer continues
strictly above every version of its lineage that can be out: the checkpoint's (its weights may have
trained on after that publish, so the version is never re-issued), one more if only ``.prev`` was
usable (the lost checkpoint was written at most one publish later), and the highest that the
network holds (inference serves the snapshot it runs; only ones signed by this trainer's key count).
It publishes its resumed state at once under the next version, so a late joiner never waits.
"""

from __future__ import annotations

import argparse
import logging
import os
import time

import zenoh

from odomlearn.common.learning.model import ModelConfig
from odomlearn.common.learning.online import CheckpointError, OnlineConfig, OnlineLearner
from odomlearn.common.learning.snapshot import signed
from odomlearn.common.runtime import cli, zconf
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
)
from odomlearn.common.wire import codec, signing
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import FusedSample, WeightSnapshot
from odomlearn.common.wire.streamkey import StreamKey

log = logging.getLogger("odomlearn.trainer")


class Trainer:
    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        learner: OnlineLearner,
        *,
        signer: signing.Signer,
        publish_every: int = 50,
        checkpoint: str | None = None,
        checkpoint_every: float = 30.0,
        max_inbox: int = 20_000,
        shutdown_budget: float = 5.0,
        stream_key: StreamKey | None = None,
        resume_query_timeout: float = 1.0,
        init_from: str | None = None,
    ) -> None:
        self.session, self.keys, self.learner, self.signer = session, keys, learner, signer
        self.publish_every, self.checkpoint, self.checkpoint_every = publish_every, checkpoint, checkpoint_every
        self.shutdown_budget, self.resume_query_timeout = shutdown_budget, resume_query_timeout
        self.counters = Counters()
        live = StreamLiveness(session, keys)
        self.guard = SequenceGuard(self.counters, "fused:", liveness=live, authenticated=stream_key is not None)
        self.version = 0  # the highest version of this lineage that can be out
        self.latest: bytes | None = None  # the newest snapshot, encoded once for publishing and queries
        resumed = self._resume(checkpoint) if checkpoint else False
        prior = self._init_from(init_from) if init_from and not resumed else False
        log.info("signing snapshots as trainer %s, lineage %s", signer.key_id, learner.lineage)
        self.inbox = Inbox(
            FusedSample, self.counters, "fused", maxsize=max_inbox, robot=keys.robot, guard=self.guard, auth=stream_key
        )
        self.sub = session.declare_subscriber(keys.fused, self.inbox)
        self.pub = Publisher(session, keys.weights, WeightSnapshot)
        self.served = Served(
            session, keys.weights, WeightSnapshot, lambda: self.latest, self.counters, "queries_answered"
        )
        self.token = session.liveliness().declare_token(keys.alive("trainer"))
        self.status = StatusResponder(session, keys.status("trainer"), self.counters, self._status_extra)
        self.last_published_step = learner.steps
        self._log = Every(10.0, self._log_status)
        self._ckpt = Every(checkpoint_every, self._save)
        if resumed or prior:  # the resumed state (or the fleet prior), at once, under a version never out
            self.publish()

    def _init_from(self, path: str) -> bool:
        """A new robot's start from another robot's checkpoint (OnlineLearner.init_from); False, with
        one line, if it cannot be used (the robot then trains from scratch)."""
        try:
            self.learner.init_from(path)
        except CheckpointError as exc:
            self.counters.add(f"init_from:rejected:{exc.reason}")
            log.error("--init-from %s is unusable (%s): training from scratch", path, exc)
            return False
        log.info("started from %s (a fleet prior): its weights and normalisation, a new lineage", path)
        return True

    def _resume(self, path: str) -> bool:
        """Loads the checkpoint, else the previous one, and sets the version to continue above (see the
        module's docstring); True if a trained state was resumed. A file that cannot be loaded is moved
        aside (never deleted) with one line saying why."""
        lr = self.learner
        for candidate in (path, path + ".prev"):
            if not os.path.exists(candidate):
                continue
            try:
                version = lr.load_checkpoint(candidate)
            except CheckpointError as exc:
                aside = f"{candidate}.bad-{time.strftime('%Y%m%d-%H%M%S')}"
                os.replace(candidate, aside)
                self.counters.add(f"checkpoint:rejected:{exc.reason}")
                log.error("checkpoint %s is unusable (%s): moved to %s", candidate, exc, aside)
                continue
            log.info(
                "resumed from %s: step %d, %d samples seen, snapshot v%d, lineage %s",
                candidate,
                lr.steps,
                lr.samples_seen,
                version,
                lr.lineage,
            )
            # Every published version was checkpointed before it left: the checkpoint holds the highest,
            # .prev at most one below it (the file that replaced it was written at the next save).
            floor = version if candidate == path else version + 1
            out = self._highest_out(lr.lineage, floor)
            self.version = max(floor, out)
            if self.version > version:
                log.warning(
                    "snapshot v%d of lineage %s may be out (%s): continuing above it, at v%d",
                    self.version,
                    lr.lineage,
                    "inference runs it" if out > floor else f"{path} was lost, {candidate} is one publish behind",
                    self.version + 1,
                )
                self.counters.add("resume:versions_skipped", self.version - version)
            return lr.norm is not None and lr.steps > 0
        log.info("no usable checkpoint at %s: training from scratch (lineage %s)", path, lr.lineage)
        return False

    def _highest_out(self, lineage: str, floor: int) -> int:
        """The highest version of this trainer's lineage that another process holds (inference serves the
        snapshot it runs), by a `get` on the weights key; only snapshots signed by this trainer's own
        key count, so a stranger can neither raise nor hide it. Stops at the first one at or above floor
        (one inference per robot), else after resume_query_timeout."""
        mine = signing.TrustStore([self.signer.private.public_key()])
        best = 0
        for sample in replies(self.session, self.keys.weights, self.resume_query_timeout):
            try:
                snap = codec.decode(sample.payload.to_bytes(), str(sample.encoding), WeightSnapshot)
                mine.verify(snap)
            except (codec.DecodeError, signing.SignatureError) as exc:
                self.counters.add(f"resume:rejected:{exc.reason}")
                continue
            if snap.lineage == lineage:
                best = max(best, snap.version)
                if best >= floor:
                    break
        return best

    def _make_snapshot(self) -> bytes:
        snap = signed(self.learner.snapshot(self.keys.robot, self.version), self.signer)
        self.latest = codec.encode(snap)
        return self.latest

    def publish(self) -> None:
        self.version += 1
        payload = self._make_snapshot()
        # Checkpoint first: a trainer killed right after this put resumes at this version, never below.
        self._save()
        self.pub.put_encoded(payload)
        self.last_published_step = self.learner.steps
        self.counters.add("snapshots_published")

    def spin_once(self, timeout: float = 0.05, max_busy: float = 0.5) -> None:
        self.inbox.wait(timeout)
        for m in self.inbox.drain():
            self.learner.add(m)
        # Interleave steps with queries and status so a late joiner or an operator never waits for a
        # long backlog; come back to the inbox at least every max_busy seconds.
        t_end = time.monotonic() + max_busy
        while self.learner.ready() and time.monotonic() < t_end:
            self.learner.step()
            if self.learner.steps - self.last_published_step >= self.publish_every:
                self.publish()
            self.served.poll()
            self.status.poll()
        self.served.poll()
        self.status.poll()
        self._log()
        self._ckpt()

    def _status_extra(self) -> dict:
        lr = self.learner
        return {
            "init_from": lr.init_source,  # the fleet prior this robot started from (None: its own or scratch)
            "steps": lr.steps,
            "samples_seen": lr.samples_seen,
            "pairs_seen": lr.pairs_seen,
            "pending": len(lr.pending),
            "pairs_shed": lr.dropped,  # labelled windows dropped (oldest first) because training lagged
            "pairs_rejected": lr.intake.rejected,  # labelled windows whose labels the check refused
            "pairs_held": len(lr.intake.holding),  # waiting for their labels' verdict
            "labels": lr.intake.check.status(),
            "heading": lr.heading.status() if lr.heading is not None else {"choice": lr.model_cfg.heading},
            "inbox": len(self.inbox),
            "loss": lr.last_loss,
            "version": self.version,
            "snapshot": {"version": self.version, "step": self.last_published_step, "lineage": lr.lineage},
            "trainer_key": self.signer.key_id,
            "gyro_bias": None if lr.bias is None else lr.bias.status(),
        }

    def _log_status(self) -> None:
        lr = self.learner
        bias = "" if lr.bias is None else f", gyro bias {1e3 * lr.bias.bias:+.2f} ± {1e3 * lr.bias.std:.2f} mrad/s"
        log.info(
            "step %d, samples %d, pairs %d, pending %d, loss %.4f, snapshot v%d%s | %s",
            lr.steps,
            lr.samples_seen,
            lr.pairs_seen,
            len(lr.pending),
            lr.last_loss,
            self.version,
            bias,
            self.counters,
        )

    def _save(self, with_pending: bool = False) -> None:
        if self.checkpoint and self.learner.steps > 0:
            self.learner.save_checkpoint(self.checkpoint, self.version, with_pending=with_pending)

    def close(self) -> None:
        # Nothing accepted is dropped unseen: what is queued is windowed, full batches are trained
        # for up to shutdown_budget seconds, and what is left waits in the checkpoint (or is counted).
        for m in self.inbox.drain(limit=len(self.inbox) + 1):
            self.learner.add(m)
        t_end = time.monotonic() + self.shutdown_budget
        while self.learner.ready() and time.monotonic() < t_end:
            self.learner.step()
        left = len(self.learner.pending)
        if unverified := len(self.learner.intake.holding):  # their labels were never fully judged
            self.counters.add("pairs_unverified_at_shutdown", unverified)
        if self.checkpoint and self.learner.steps > 0:
            self._save(with_pending=True)
            log.info("shutdown: %d untrained pairs kept in the checkpoint", left)
        elif left:
            self.counters.add("pairs_discarded_at_shutdown", left)
            log.warning("shutdown: %d untrained pairs discarded (no checkpoint)", left)
        self._log_status()
        for entity in (self.sub, self.served, self.token, self.status):
            entity.undeclare()
        self.pub.undeclare()


def _steps(text: str) -> int:
    n = int(text)
    if n < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {n}")
    return n


def _eta(text: str) -> float:
    x = float(text)
    if not 0 <= x <= 100:  # NaN fails too
        raise argparse.ArgumentTypeError(f"must be between 0 and 100, got {text}")
    return x


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser("odomlearn trainer", "Train the odometry model online and publish weight snapshots.")
    p.add_argument("--publish-every", type=int, default=50, help="optimiser steps between snapshots")
    p.add_argument(
        "--checkpoint",
        default=os.environ.get("ODOMLEARN_CHECKPOINT"),
        help="checkpoint file: resumed from at start, written periodically and at exit",
    )
    p.add_argument(
        "--init-from",
        metavar="FILE",
        help="a new robot starts from this checkpoint of another robot of the same description (a fleet "
        "prior: its weights and normalisation; optimiser, bias, label check and heading choice afresh); "
        "ignored when --checkpoint resumes this robot's own",
    )
    p.add_argument(
        "--checkpoint-every",
        type=float,
        default=30.0,
        help="seconds between checkpoints besides the one at every publish",
    )
    p.add_argument(
        "--signing-key",
        default=os.environ.get(signing.ENV_SIGNING_KEY),
        help="Ed25519 private key (PEM) that signs every snapshot: `odomlearn keygen` makes one "
        f"(env {signing.ENV_SIGNING_KEY}; `odomlearn up`/`demo` make one per run directory)",
    )
    cli.add_stream_key(p)
    p.add_argument("--max-inbox", type=int, default=20_000, help="samples queued at most; later ones are shed")
    p.add_argument("--lr", type=float, default=OnlineConfig.lr, help="Adam learning rate")
    p.add_argument("--batch-size", type=int, default=OnlineConfig.batch_size)
    p.add_argument("--warmup", type=int, default=OnlineConfig.warmup, help="pairs that fit the normalisation")
    p.add_argument(
        "--average-steps",
        type=_steps,
        default=OnlineConfig.average_steps,
        help="optimiser steps the published weights are averaged over (0: publish the raw weights, the paper's)",
    )
    p.add_argument(
        "--average-after",
        type=_steps,
        default=OnlineConfig.average_after,
        help="optimiser steps before the average starts (until then the raw weights are published)",
    )
    p.add_argument(
        "--average-eta",
        type=_eta,
        default=OnlineConfig.average_eta,
        help="instead of --average-after: polynomial-decay averaging from the first step, step k weighted "
        "∝ k^eta (docs/model.md: better on a 64-step real recording, worse on the simulator's crab)",
    )
    p.add_argument("--seed", type=int, default=0, help="weight initialisation seed")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    cli.add_robot_description(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = cli.parse_args(build_parser(), argv)
    if not args.signing_key:
        log.error(
            "FATAL: no signing key: inference loads only signed snapshots. Make one with "
            "`odomlearn keygen -o DIR` and pass --signing-key DIR/trainer.key (or set %s)",
            signing.ENV_SIGNING_KEY,
        )
        return 2
    try:
        signer = signing.Signer.from_file(args.signing_key)
    except signing.KeyFileError as exc:
        log.error("FATAL: %s", exc)
        return 2
    stream_key = cli.stream_key_from(args, "odomlearn trainer")
    robot = cli.robot_from(args)
    lim = robot.limits
    learner = OnlineLearner(
        ModelConfig.for_robot(robot),
        OnlineConfig(
            batch_size=args.batch_size,
            lr=args.lr,
            warmup=args.warmup,
            seed=args.seed,
            average_steps=args.average_steps,
            average_after=args.average_after,
            average_eta=args.average_eta,
        ),
        limits=None if lim is None else (lim.v_max, lim.w_max),
    )
    return run_node(
        args,
        lambda session: Trainer(
            session,
            zconf.keys_from(args),
            learner,
            signer=signer,
            publish_every=args.publish_every,
            checkpoint=args.checkpoint,
            checkpoint_every=args.checkpoint_every,
            init_from=args.init_from,
            max_inbox=args.max_inbox,
            stream_key=stream_key,
        ),
        threads=args.threads,
    )

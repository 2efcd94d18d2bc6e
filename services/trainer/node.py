"""The trainer service loop.

Subscribes to fused samples (validated and order-checked before they reach the learner; a bounded
FIFO that sheds, and counts, what arrives past it), checks their labels against the robot's own
wheels and gyro before they teach (common/learning/online.LabelIntake: a frozen, scaled, jumping or
impossible VIO teaches nothing, counted by reason in status `labels`), trains on every full mini-batch in the service's
own thread (never in a Zenoh callback), publishes a signed WeightSnapshot every --publish-every
steps, answers `get` on the weights key with the latest one, and checkpoints model + optimiser at
every publish (before the snapshot leaves), so that a restarted trainer resumes exactly at its last
published version: no rollback, no version used twice. A checkpoint that cannot be loaded is moved
aside with one log line; the previous one (``.prev``) is tried next, then a fresh start.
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
from odomlearn.common.runtime.lifecycle import run_node
from odomlearn.common.runtime.node import (
    Counters,
    Every,
    Inbox,
    Publisher,
    SequenceGuard,
    StatusResponder,
    StreamLiveness,
)
from odomlearn.common.wire import codec, signing
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import FusedSample, WeightSnapshot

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
    ) -> None:
        self.session, self.keys, self.learner, self.signer = session, keys, learner, signer
        self.publish_every, self.checkpoint, self.checkpoint_every = publish_every, checkpoint, checkpoint_every
        self.shutdown_budget = shutdown_budget
        self.counters = Counters()
        self.guard = SequenceGuard(self.counters, "fused:", liveness=StreamLiveness(session, keys))
        self.version = 0
        self.latest: bytes | None = None  # the newest snapshot, encoded once for publishing and queries
        if checkpoint:
            self.version = self._resume(checkpoint)
        log.info("signing snapshots as trainer %s, lineage %s", signer.key_id, learner.lineage)
        self.inbox = Inbox(FusedSample, self.counters, "fused", maxsize=max_inbox, robot=keys.robot, guard=self.guard)
        self.sub = session.declare_subscriber(keys.fused, self.inbox)
        self.pub = Publisher(session, keys.weights, WeightSnapshot)
        self.queryable = session.declare_queryable(keys.weights)
        self.token = session.liveliness().declare_token(keys.alive("trainer"))
        self.status = StatusResponder(session, keys.status("trainer"), self.counters, self._status_extra)
        self.last_published_step = learner.steps
        self._log = Every(10.0, self._log_status)
        self._ckpt = Every(checkpoint_every, self._save)

    def _resume(self, path: str) -> int:
        """The version to continue from: the checkpoint's, else the previous checkpoint's, else 0. A file
        that cannot be loaded is moved aside (never deleted) with one line saying why."""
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
            if lr.norm is not None and version > 0:
                self.version = version
                self._make_snapshot()  # answers queries at once with the state of the last published version
            return version
        log.info("no usable checkpoint at %s: training from scratch (lineage %s)", path, lr.lineage)
        return 0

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

    def answer_queries(self) -> None:
        while (q := self.queryable.try_recv()) is not None:
            with q:  # dropping the query ends the caller's get at once
                if self.latest is not None:
                    q.reply(
                        self.keys.weights,
                        self.latest,
                        encoding=zenoh.Encoding(codec.MIME).with_schema(WeightSnapshot.schema_id()),
                    )
                self.counters.add("queries_answered")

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
            self.answer_queries()
            self.status.poll()
        self.answer_queries()
        self.status.poll()
        self._log()
        self._ckpt()

    def _status_extra(self) -> dict:
        lr = self.learner
        return {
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
        for entity in (self.sub, self.queryable, self.token, self.status):
            entity.undeclare()
        self.pub.undeclare()


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser("odomlearn trainer", "Train the odometry model online and publish weight snapshots.")
    p.add_argument("--publish-every", type=int, default=50, help="optimiser steps between snapshots")
    p.add_argument(
        "--checkpoint",
        default=os.environ.get("ODOMLEARN_CHECKPOINT"),
        help="checkpoint file: resumed from at start, written periodically and at exit",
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
    p.add_argument("--max-inbox", type=int, default=20_000, help="samples queued at most; later ones are shed")
    p.add_argument("--lr", type=float, default=OnlineConfig.lr, help="Adam learning rate")
    p.add_argument("--batch-size", type=int, default=OnlineConfig.batch_size)
    p.add_argument("--warmup", type=int, default=OnlineConfig.warmup, help="pairs that fit the normalisation")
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
    robot = cli.robot_from(args)
    lim = robot.limits
    learner = OnlineLearner(
        ModelConfig.for_robot(robot),
        OnlineConfig(batch_size=args.batch_size, lr=args.lr, warmup=args.warmup, seed=args.seed),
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
            max_inbox=args.max_inbox,
        ),
        threads=args.threads,
    )

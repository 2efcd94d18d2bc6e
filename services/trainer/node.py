"""The trainer service loop.

Subscribes to fused samples (validated and order-checked before they reach the learner), trains
on every full mini-batch in the service's own thread (never in a Zenoh callback), publishes a
WeightSnapshot every --publish-every steps, answers `get` on the weights key with the latest one,
and checkpoints model + optimiser so that a restarted trainer resumes where it stopped.
"""

from __future__ import annotations

import argparse
import logging
import os

import zenoh

from odomlearn.common.learning.model import ModelConfig
from odomlearn.common.learning.online import OnlineConfig, OnlineLearner
from odomlearn.common.runtime import cli, zconf
from odomlearn.common.runtime.lifecycle import run_node
from odomlearn.common.runtime.node import Counters, Every, Inbox, Publisher, SequenceGuard, StatusResponder
from odomlearn.common.wire import codec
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
        publish_every: int = 50,
        checkpoint: str | None = None,
        checkpoint_every: float = 30.0,
    ) -> None:
        self.session, self.keys, self.learner = session, keys, learner
        self.publish_every, self.checkpoint, self.checkpoint_every = publish_every, checkpoint, checkpoint_every
        self.counters = Counters()
        self.guard = SequenceGuard(self.counters, "fused:")
        self.version = 0
        self.latest: bytes | None = None  # the newest snapshot, encoded once for publishing and queries
        if checkpoint and os.path.exists(checkpoint):
            self.version = learner.load_checkpoint(checkpoint)
            log.info(
                "resumed from %s: step %d, %d samples seen, snapshot v%d",
                checkpoint,
                learner.steps,
                learner.samples_seen,
                self.version,
            )
            if learner.norm is not None:
                self._make_snapshot()
        self.inbox = Inbox(FusedSample, self.counters, "fused", robot=keys.robot)
        self.sub = session.declare_subscriber(keys.fused, self.inbox)
        self.pub = Publisher(session, keys.weights, WeightSnapshot)
        self.queryable = session.declare_queryable(keys.weights)
        self.token = session.liveliness().declare_token(keys.alive("trainer"))
        self.status = StatusResponder(session, keys.status("trainer"), self.counters, self._status_extra)
        self.last_published_step = learner.steps
        self._log = Every(10.0, self._log_status)
        self._ckpt = Every(checkpoint_every, self._save)

    def _make_snapshot(self) -> bytes:
        self.latest = codec.encode(self.learner.snapshot(self.keys.robot, self.version))
        return self.latest

    def publish(self) -> None:
        self.version += 1
        self.pub.put_encoded(self._make_snapshot())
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

    def spin_once(self, timeout: float = 0.05) -> None:
        first = self.inbox.get(timeout)
        msgs = [first] if first is not None else []
        msgs += self.inbox.drain()
        for m in msgs:
            if self.guard.accept(m.stream, m.seq, m.stamp):
                self.learner.add(m)
        # Interleave steps with queries so a late joiner never waits for a long backlog.
        while self.learner.ready():
            self.learner.step()
            if self.learner.steps - self.last_published_step >= self.publish_every:
                self.publish()
            self.answer_queries()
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
            "loss": lr.last_loss,
            "version": self.version,
        }

    def _log_status(self) -> None:
        lr = self.learner
        log.info(
            "step %d, samples %d, pairs %d, pending %d, loss %.4f, snapshot v%d | %s",
            lr.steps,
            lr.samples_seen,
            lr.pairs_seen,
            len(lr.pending),
            lr.last_loss,
            self.version,
            self.counters,
        )

    def _save(self) -> None:
        if self.checkpoint and self.learner.steps > 0:
            self.learner.save_checkpoint(self.checkpoint, self.version)

    def close(self) -> None:
        self._save()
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
    p.add_argument("--checkpoint-every", type=float, default=30.0, help="seconds between checkpoints")
    p.add_argument("--lr", type=float, default=OnlineConfig.lr, help="Adam learning rate")
    p.add_argument("--batch-size", type=int, default=OnlineConfig.batch_size)
    p.add_argument("--warmup", type=int, default=OnlineConfig.warmup, help="pairs that fit the normalisation")
    p.add_argument("--seed", type=int, default=0, help="weight initialisation seed")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    cli.add_robot_description(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = cli.parse_args(build_parser(), argv)
    learner = OnlineLearner(
        ModelConfig.for_robot(cli.robot_from(args)),
        OnlineConfig(batch_size=args.batch_size, lr=args.lr, warmup=args.warmup, seed=args.seed),
    )
    return run_node(
        args,
        lambda session: Trainer(
            session,
            zconf.keys_from(args),
            learner,
            publish_every=args.publish_every,
            checkpoint=args.checkpoint,
            checkpoint_every=args.checkpoint_every,
        ),
        threads=args.threads,
    )

"""A version number is never published twice with different weights: a resumed trainer continues
strictly above every version of its lineage that can be out (its checkpoint's, one more when only
.prev was usable, and what inference runs), on a peer session and with real processes."""

from __future__ import annotations

import hashlib
import os
import threading

import pytest
import zenoh

from odomlearn.common.learning.model import ModelConfig
from odomlearn.common.learning.online import OnlineConfig, OnlineLearner
from odomlearn.common.learning.snapshot import signed
from odomlearn.common.wire import codec, signing
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import WeightSnapshot
from odomlearn.services.trainer.node import Trainer
from tests.conftest import alive, status, wait_for
from tests.test_online import kinematic_stream

ENC = zenoh.Encoding(codec.encoding_for(WeightSnapshot))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A learner that has taken steps, its signing key, and a checkpoint of it at version 4."""
    lr = OnlineLearner(ModelConfig(), OnlineConfig(warmup=64))
    for s in kinematic_stream(200):
        lr.add(s)
        lr.train_available()
    path = str(tmp_path_factory.mktemp("ckpt") / "trainer.ckpt")
    lr.save_checkpoint(path, version=4)
    return lr, signing.Signer.generate(), path


def resume(peer, signer, path, robot="vr", **kw) -> Trainer:
    return Trainer(
        peer,
        Keys(robot=robot),
        OnlineLearner(ModelConfig(), OnlineConfig(warmup=64)),
        signer=signer,
        checkpoint=path,
        **kw,
    )


def served_version(t: Trainer) -> int:
    assert t.latest is not None
    return codec.decode(t.latest, None, WeightSnapshot).version


def test_the_checkpoint_version_is_never_issued_again(trained, tmp_path, peer):
    """The checkpoint may have been written after training went on past its publish (the periodic and
    the shutdown saves): its weights are not v4's, so the resumed state goes out at once as v5."""
    _, signer, good = trained
    path = str(tmp_path / "trainer.ckpt")
    os.link(good, path)
    got: list[WeightSnapshot] = []
    sub = peer.declare_subscriber(
        Keys(robot="vr").weights, lambda s: got.append(codec.decode(s.payload.to_bytes(), None, WeightSnapshot))
    )
    t = resume(peer, signer, path)
    try:
        assert t.version == 5 and served_version(t) == 5
        wait_for(lambda: [s.version for s in got] == [5], 5, what="v5 published at start")
        assert t.counters.snapshot().get("resume:versions_skipped") is None  # nothing out above v4 was skipped
    finally:
        t.close()
        sub.undeclare()


def test_a_resumed_trainer_continues_above_what_inference_runs(trained, tmp_path, peer):
    """The checkpoint is older than what is out (restored from a backup, or lost twice): inference serves
    v9 of the same lineage, signed by this trainer's key. Replies a stranger signs, or of another
    lineage, or that are no snapshot at all, count for nothing."""
    lr, signer, good = trained
    path = str(tmp_path / "trainer.ckpt")
    os.link(good, path)
    stranger = signing.Signer.generate()
    replies = [
        codec.encode(signed(lr.snapshot("vr", 9), signer)),  # what inference runs
        codec.encode(signed(lr.snapshot("vr", 10**6), stranger)),  # a stranger's inflated version
        codec.encode(signed(lr.snapshot("vr", 50).model_copy(update={"lineage": "0123456789abcdef"}), signer)),
        b"\xc1 not a snapshot",
    ]
    key = Keys(robot="vr").weights
    q = peer.declare_queryable(key, lambda query: [query.reply(key, r, encoding=ENC) for r in replies[::-1]])
    t = resume(peer, signer, path)
    try:
        assert t.version == 10 and served_version(t) == 10  # above v9, not at 10⁶, not at 51
        c = t.counters.snapshot()
        assert c["resume:versions_skipped"] == 5 and c["resume:rejected:unknown_signer"] == 1, c
        assert c["resume:rejected:not_msgpack"] == 1, c
    finally:
        t.close()
        q.undeclare()


@pytest.mark.integration
def test_a_trainer_that_lost_its_checkpoint_never_reuses_a_version(services, client, tmp_path):
    """trainer.ckpt deleted, then the trainer killed with SIGKILL and started again: it resumes from
    trainer.ckpt.prev, a publish or more behind what inference runs, and continues above that; inference
    loads its next snapshot (a reused version would be dropped as stale)."""
    keys = Keys(robot=services.robot)
    weights: dict[tuple[str, str, int], set[str]] = {}
    lock = threading.Lock()

    def on(sample: zenoh.Sample) -> None:
        snap = codec.decode(sample.payload.to_bytes(), str(sample.encoding), WeightSnapshot)
        tensors = hashlib.sha256(b"".join(t.data for t in snap.tensors)).hexdigest()
        with lock:
            weights.setdefault((snap.trainer, snap.lineage, snap.version), set()).add(tensors)

    sub = client.declare_subscriber(keys.weights, on)
    ckpt = tmp_path / "trainer.ckpt"
    args = ("--checkpoint", str(ckpt), "--publish-every", "5", "--warmup", "64", "--checkpoint-every", "1000")
    services.start("trainer", *args)
    services.start("inference")
    wait_for(lambda: {"trainer", "inference"} <= alive(client, keys), 60, what="services up")
    services.start("sensor_bridge", "--duration", "600", "--speed", "8", "--seed", "5")
    before = wait_for(
        lambda: (st := status(client, keys, "inference"))["snapshot"] and st["snapshot"]["version"] >= 3 and st,
        90,
        what="inference running v3",
    )
    ran = before["snapshot"]["version"]
    ckpt.unlink()
    services.procs["trainer"].kill()
    services.procs["trainer"].wait(10)
    with lock:
        out_before = max(v for (_, _, v) in weights)
    raced = ckpt.exists()  # a publish between the unlink and the kill wrote a new one: resumed from that
    services.start("trainer", *args)
    after = wait_for(
        lambda: (st := status(client, keys, "inference"))["snapshot"]["version"] > out_before + 1 and st,
        90,
        what="inference running a snapshot of the restarted trainer",
    )
    assert after["snapshot"]["lineage"] == before["snapshot"]["lineage"]  # the same training run, continued
    with lock:
        twice = {k: v for k, v in weights.items() if len(v) > 1}
    assert not twice, f"versions published twice with different weights: {sorted(k[2] for k in twice)}"
    assert after["counters"]["weights:loaded"] > before["counters"]["weights:loaded"]
    if not raced:
        log = services.log("trainer")
        assert f"resumed from {ckpt}.prev" in log and f"continuing above it, at v{max(ran, out_before) + 1}" in log, log
    sub.undeclare()
    codes = services.stop_all()
    assert codes["inference"] == 0 and codes["sensor_bridge"] == 0, codes

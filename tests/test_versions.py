"""A version number is never published twice with different weights: a trainer that lost its
checkpoint and was killed, with real processes (the rules themselves, on a peer session, are in
tests/test_resilience.py)."""

from __future__ import annotations

import hashlib
import threading

import pytest
import zenoh

from odomlearn.common.wire import codec
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import WeightSnapshot
from tests.conftest import alive, status, wait_for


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

"""Faults that must not take a service down or roll it back, on in-process peer sessions (no router):
bad checkpoints, a checkpoint at every publish, a resumed trainer's versions, an absurd model, an
invalid outgoing value."""

from __future__ import annotations

import os

import pytest
import zenoh

from odomlearn.common.learning.model import ModelConfig
from odomlearn.common.learning.online import CheckpointError, OnlineConfig, OnlineLearner
from odomlearn.common.learning.snapshot import signed
from odomlearn.common.odometry.plausibility import ModelHealth, StepBound
from odomlearn.common.odometry.robot import default_robot
from odomlearn.common.runtime import zconf
from odomlearn.common.runtime.node import Counters, Publisher
from odomlearn.common.wire import codec, signing
from odomlearn.common.wire.keys import Keys
from odomlearn.common.wire.messages import FusedSample, Odometry, WeightSnapshot
from odomlearn.services.inference.node import Inference
from odomlearn.services.trainer.node import Trainer
from tests.conftest import wait_for
from tests.test_online import kinematic_stream

WEIGHTS_ENC = zenoh.Encoding(codec.encoding_for(WeightSnapshot))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A learner that has taken steps, and a valid checkpoint of it (version 4)."""
    lr = OnlineLearner(ModelConfig(), OnlineConfig(warmup=64))
    for s in kinematic_stream(200):
        lr.add(s)
        lr.train_available()
    path = str(tmp_path_factory.mktemp("ckpt") / "good.ckpt")
    lr.save_checkpoint(path, version=4)
    return lr, path


def damaged(src: str, dst: str, how: str) -> str:
    with open(src, "rb") as f:
        data = f.read()
    out = {
        "empty": b"",
        "truncated": data[: len(data) // 2],
        "garbage": os.urandom(4096),
        "flipped": data[:-100] + bytes([data[-100] ^ 0x01]) + data[-99:],
    }[how]
    with open(dst, "wb") as f:
        f.write(out)
    return dst


@pytest.mark.parametrize(
    "how,reason",
    [("empty", "empty"), ("truncated", "corrupt"), ("garbage", "not_a_checkpoint"), ("flipped", "corrupt")],
)
def test_damaged_checkpoints_are_refused(trained, tmp_path, how, reason):
    _, good = trained
    fresh = OnlineLearner(ModelConfig(), OnlineConfig(warmup=64))
    with pytest.raises(CheckpointError) as e:
        fresh.load_checkpoint(damaged(good, str(tmp_path / how), how))
    assert e.value.reason == reason
    assert fresh.steps == 0  # nothing half-loaded


def test_other_architecture_is_refused(trained):
    _, good = trained
    with pytest.raises(CheckpointError) as e:
        OnlineLearner(ModelConfig(F=32), OnlineConfig()).load_checkpoint(good)
    assert e.value.reason == "other_architecture"


@pytest.fixture
def peer():
    with zenoh.open(zconf.config("peer", listen=[])) as s:
        yield s


def test_trainer_moves_a_bad_checkpoint_aside_and_uses_the_previous(trained, tmp_path, peer, caplog):
    lr, good = trained
    path = str(tmp_path / "trainer.ckpt")
    os.link(good, path + ".prev")
    damaged(good, path, "flipped")
    t = Trainer(
        peer,
        Keys(robot="ck"),
        OnlineLearner(ModelConfig(), OnlineConfig(warmup=64)),
        signer=signing.Signer.generate(),
        checkpoint=path,
    )
    try:
        # .prev holds v4; the lost checkpoint may have published v5: the resumed state goes out as v6.
        assert t.version == 6 and t.learner.steps == lr.steps and t.learner.lineage == lr.lineage
        aside = [f for f in os.listdir(tmp_path) if ".bad-" in f]
        assert len(aside) == 1
        # ...and was checkpointed under it before it left (the new file, not the damaged one).
        assert OnlineLearner(ModelConfig(), OnlineConfig(warmup=64)).load_checkpoint(path) == 6
        lines = [r.getMessage() for r in caplog.records if "unusable" in r.getMessage()]
        assert len(lines) == 1 and "corrupt" in lines[0] and "moved to" in lines[0]
        assert t.counters.snapshot()["checkpoint:rejected:corrupt"] == 1
        # The state answered to queries is that new version, signed.
        assert t.latest is not None and codec.decode(t.latest, None, WeightSnapshot).version == 6
    finally:
        t.close()


def test_trainer_checkpoints_at_every_publish(tmp_path, peer):
    path = str(tmp_path / "trainer.ckpt")
    lr = OnlineLearner(ModelConfig(), OnlineConfig(warmup=64))
    t = Trainer(
        peer,
        Keys(robot="ck2"),
        lr,
        signer=signing.Signer.generate(),
        publish_every=3,
        checkpoint=path,
        checkpoint_every=1e9,
    )
    try:
        for s in kinematic_stream(400):  # the last labels' 5 s wait for their verdict
            lr.add(s)
            while lr.ready():
                lr.step()
                if lr.steps - t.last_published_step >= t.publish_every:
                    t.publish()
                    again = OnlineLearner(ModelConfig(), OnlineConfig(warmup=64))
                    # what a kill -9 right now would resume from: exactly the version just published
                    assert again.load_checkpoint(path) == t.version and again.steps == lr.steps
        assert t.version >= 2
    finally:
        t.close()
    # At shutdown the untrained pairs are kept, not dropped.
    again = OnlineLearner(ModelConfig(), OnlineConfig(warmup=64))
    again.load_checkpoint(path)
    assert len(again.pending) == len(lr.pending)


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
    _, good = trained
    signer = signing.Signer.generate()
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
    lr, good = trained
    signer = signing.Signer.generate()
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
    q = peer.declare_queryable(key, lambda query: [query.reply(key, r, encoding=WEIGHTS_ENC) for r in replies[::-1]])
    t = resume(peer, signer, path)
    try:
        assert t.version == 10 and served_version(t) == 10  # above v9, not at 10⁶, not at 51
        c = t.counters.snapshot()
        assert c["resume:versions_skipped"] == 5 and c["resume:rejected:unknown_signer"] == 1, c
        assert c["resume:rejected:not_msgpack"] == 1, c
    finally:
        t.close()
        q.undeclare()


class Absurd:
    """A loaded model gone mad: every step turns 11 rad."""

    version = 7

    def predict(self, window):
        return (0.01, 0.0, 11.0)


def test_an_absurd_model_falls_back_then_is_unloaded(peer):
    robot = default_robot()
    pub = signing.Signer.generate()
    inf = Inference(
        peer, Keys(robot="ab"), robot, trusted=signing.TrustStore([pub.private.public_key()]), query_timeout=0.01
    )
    try:
        inf.predictor, inf.loaded = Absurd(), signing.Identity("0" * 16, "1" * 16, 7, 1)
        out = []
        sub = peer.declare_subscriber(Keys(robot="ab").corrected, lambda s: out.append(s))
        for i in range(40):
            inf.handle(FusedSample.from_row("ab", 1, i, i * 40_000_000, [0.2, 0.2, 0, 0, 9.8, 0, 0, 0], None))
        c = inf.counters.snapshot()
        assert c["model:implausible"] == ModelHealth().max_run and c["model:unloaded"] == 1
        assert inf.predictor is None and inf.unloaded["version"] == 7 and "dθ" in inf.unloaded["last"]
        assert inf.gate.blocked[("0" * 16, "1" * 16)] == 7
        assert inf.odom.corrected.pose == pytest.approx(inf.odom.wheel.pose)  # every step came from the wheels
        assert c["published"] == 40
        sub.undeclare()
    finally:
        inf.close()


def test_step_bound():
    b = StepBound.for_robot(default_robot())
    wheel = (0.004, 0.0, 0.001)
    assert b.violation((0.004, 0.0, 0.002), wheel, 0.05) is None
    assert "dθ" in b.violation((0.0, 0.0, 11.0), wheel, 0.05)
    assert "dx" in b.violation((0.8, 0.0, 0.0), wheel, 0.05)  # 20 m/s
    assert b.violation((float("nan"), 0.0, 0.0), wheel, 0.0) == "non-finite step"
    # a robot pushed past its controller limit: its own wheels say so, and that is possible
    assert b.violation((0.2, 0.0, 0.0), (0.2, 0.0, 0.0), 0.0) is None


def test_invalid_outgoing_value_is_counted_not_raised(peer):
    c = Counters()
    pub = Publisher(peer, "t/odom", Odometry, c, "odom/model")
    ok = pub.publish(
        robot="r",
        seq=1,
        stamp=1,
        source="model",
        pose={"x": 2e6, "y": 0, "theta": 0},
        delta={"x": 0, "y": 0, "theta": 0},
    )
    assert not ok and c.snapshot()["odom/model:dropped:invalid"] == 1
    pub.undeclare()


def test_a_new_robot_starts_from_a_fleet_prior_at_once(trained, tmp_path, peer):
    """--init-from: a trainer with no checkpoint of its own publishes the other robot's published
    weights as v1 of a new lineage before any sample arrives, then trains on; a damaged prior is said
    in one line and counted, and the robot trains from scratch; its own checkpoint wins over a prior."""
    lr, good = trained
    signer = signing.Signer.generate()
    got: list[WeightSnapshot] = []
    sub = peer.declare_subscriber(
        Keys(robot="nr").weights, lambda s: got.append(codec.decode(s.payload.to_bytes(), None, WeightSnapshot))
    )
    t = resume(peer, signer, str(tmp_path / "new.ckpt"), robot="nr", init_from=good)
    try:
        wait_for(lambda: [s.version for s in got] == [1], 5, what="the fleet prior published at start")
        snap = got[0]
        assert snap.lineage == t.learner.lineage != lr.lineage and t.learner.steps == 0
        donor = lr.snapshot("nr", 1)
        assert snap.tensors == donor.tensors and snap.norm == donor.norm
        for s in kinematic_stream(300):  # labels judged (5 s), then 32 pairs are a batch: no warm-up of its own
            t.learner.add(s)
        assert t.learner.ready()
    finally:
        t.close()
        sub.undeclare()
    bad = damaged(good, str(tmp_path / "bad.ckpt"), "truncated")
    t2 = resume(peer, signer, str(tmp_path / "new2.ckpt"), robot="nr2", init_from=bad)
    try:
        assert t2.version == 0 and t2.learner.norm is None
        assert t2.counters.snapshot()["init_from:rejected:corrupt"] == 1
    finally:
        t2.close()
    own = str(tmp_path / "own.ckpt")
    os.link(good, own)
    t3 = resume(peer, signer, own, robot="nr3", init_from=bad)  # resumed: the prior is not even read
    try:
        assert t3.learner.lineage == lr.lineage and "init_from:rejected:corrupt" not in t3.counters.snapshot()
    finally:
        t3.close()

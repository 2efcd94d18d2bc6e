"""Signed snapshots: what verifies, what does not, and which snapshot may replace which."""

from __future__ import annotations

import os
import stat

import msgpack
import numpy as np
import pytest

from odomlearn.common.learning.model import ModelConfig, build_model
from odomlearn.common.learning.normalization import Normalizer
from odomlearn.common.learning.snapshot import (
    SnapshotError,
    checksum,
    from_snapshot,
    signed,
    to_snapshot,
    unsigned_fields,
)
from odomlearn.common.wire import codec, signing
from odomlearn.common.wire.messages import WeightSnapshot
from odomlearn.common.wire.signing import SignatureError, Signer, SnapshotGate, TrustStore
from odomlearn.tools import keygen


def unsigned(version: int = 3, lineage: str = "00112233aabbccdd", **kw) -> WeightSnapshot:
    cfg = ModelConfig()
    norm = Normalizer(np.zeros(8, np.float32), np.ones(8, np.float32), np.zeros(3, np.float32), np.ones(3, np.float32))
    snap = to_snapshot(
        build_model(cfg), cfg, norm, robot="jackal", version=version, step=10, samples_seen=320, lineage=lineage
    )
    return snap.model_copy(update=kw) if kw else snap


def wire(snap: WeightSnapshot) -> WeightSnapshot:
    """Through the codec, as a receiver sees it."""
    return codec.decode(codec.encode(snap), codec.encoding_for(WeightSnapshot), WeightSnapshot)


def sign(signer: Signer, snap: WeightSnapshot) -> WeightSnapshot:
    return signed(snap, signer)


@pytest.fixture(scope="module")
def signer() -> Signer:
    return Signer.generate()


@pytest.fixture(scope="module")
def trust(signer) -> TrustStore:
    return TrustStore([signer.private.public_key()])


def test_signed_snapshot_verifies_after_the_wire_and_loads(signer, trust):
    snap = wire(sign(signer, unsigned()))
    assert snap.trainer == signer.key_id and len(snap.signature) == 64
    assert trust.verify(snap) == signer.key_id
    from_snapshot(snap)  # still a valid model with a valid checksum


def test_forgeries_are_refused(signer, trust):
    good = sign(signer, unsigned())
    t0 = good.tensors[0]
    changed = good.model_copy(
        update={"tensors": [t0.model_copy(update={"data": bytes(len(t0.data))})] + good.tensors[1:]}
    )
    # The attack: weights changed, checksum recomputed with the public code.
    rechecked = changed.model_copy(update={"checksum": checksum(unsigned_fields(changed))})
    from_snapshot(rechecked)  # the checksum alone is satisfied: it is not a proof
    cases = {
        "bad_signature": [
            rechecked,
            good.model_copy(update={"version": 2**63 - 1}),
            good.model_copy(update={"created": good.created + 1}),
            good.model_copy(update={"lineage": "ffffffffffffffff"}),
        ],
        "unsigned": [unsigned()],
        "unknown_signer": [sign(Signer.generate(), unsigned())],
    }
    for reason, snaps in cases.items():
        for s in snaps:
            with pytest.raises(SignatureError) as e:
                trust.verify(wire(s))
            assert e.value.reason == reason


@pytest.mark.filterwarnings("ignore:Pydantic serializer warnings")
def test_every_field_is_covered_including_future_ones(signer):
    """The signed bytes are 'all fields but the signature': each field changes them."""
    snap = sign(signer, unsigned())
    base = signing.canonical(snap)
    for name, value in snap.model_dump().items():
        if name == "signature":
            continue
        other = {**snap.model_dump(), name: _changed(value)}
        assert signing.canonical(WeightSnapshot.model_construct(**other)) != base, name
    # A field a later version declares (a probe window, say) is signed without code here.

    class Later(WeightSnapshot):
        calibration: list[float] = []

    s1 = sign(signer, Later(**snap.model_dump(), calibration=[1.0, 2.0]))
    s2 = s1.model_copy(update={"calibration": [1.0, 2.5]})
    trust = TrustStore([signer.private.public_key()])
    assert trust.verify(s1) == signer.key_id
    with pytest.raises(SignatureError):
        trust.verify(s2)


def _changed(v):
    if isinstance(v, bool):
        return not v
    if isinstance(v, int):
        return v + 1
    if isinstance(v, str):
        return v + "0" if not v.startswith("sha256:") else "sha256:" + "1" * 64
    if isinstance(v, dict):
        k = next(iter(v))
        return {**v, k: _changed(v[k])}
    if isinstance(v, list):
        return v[:-1]
    return v


def test_trust_store_files(tmp_path, signer):
    key, pub = signing.write_keypair(tmp_path / "a")
    assert stat.S_IMODE(os.stat(key).st_mode) == 0o600
    with pytest.raises(FileExistsError):
        signing.write_keypair(tmp_path / "a")
    _, pub_b = signing.write_keypair(tmp_path / "b")
    both = tmp_path / "both.pub"
    both.write_bytes(pub.read_bytes() + pub_b.read_bytes())
    assert len(TrustStore.from_paths([str(both)]).keys) == 2
    assert len(TrustStore.from_env(os.pathsep.join([str(tmp_path / "a"), str(pub_b)])).keys) == 2
    store = TrustStore.from_paths([str(pub)])
    assert store.verify(sign(Signer.from_file(key), unsigned())) == Signer.from_file(key).key_id
    (tmp_path / "junk.pub").write_text("not a key")
    with pytest.raises(signing.KeyFileError):
        TrustStore.from_paths([str(tmp_path / "junk.pub")])
    with pytest.raises(signing.KeyFileError):
        Signer.from_file(pub)  # a public key is not a signing key


def test_keygen_command(tmp_path, capsys):
    assert keygen.main(["-o", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "trainer.key" in out and "trainer.pub" in out
    assert keygen.main(["-o", str(tmp_path)]) == 2  # no silent overwrite
    assert keygen.main(["-o", str(tmp_path), "--force"]) == 0


def test_gate_no_rollback_no_lockout(signer):
    gate = SnapshotGate()
    now = 10**18
    a5 = sign(signer, unsigned(5, created=now))
    assert gate.judge(a5, now) is None
    gate.loaded(a5)
    assert gate.judge(sign(signer, unsigned(4, created=now + 1)), now) == "stale"  # replay / rollback
    assert gate.judge(sign(signer, unsigned(5, created=now + 2)), now) == "stale"  # version reuse
    assert gate.judge(sign(signer, unsigned(6, created=now + 3)), now) is None
    # A restarted trainer without its checkpoint: a new lineage at v1, newer, takes over.
    fresh = sign(signer, unsigned(1, lineage="ffeeddccbbaa9988", created=now + 10))
    assert gate.judge(fresh, now + 10) is None
    gate.loaded(fresh)
    # The old lineage's snapshots, replayed, do not come back, whatever their version.
    assert gate.judge(sign(signer, unsigned(9999, created=now + 5)), now + 10) == "stale"
    # A snapshot from the far future would lock everyone out: refused.
    assert gate.judge(sign(signer, unsigned(2, lineage="ffeeddccbbaa9988", created=now + 10**12)), now) == "from_future"
    # A model unloaded at run time stays out with all of its lineage's earlier versions.
    gate.block(signing.Identity.of(fresh))
    assert gate.judge(fresh, now + 10) == "blocked"
    assert gate.judge(sign(signer, unsigned(2, lineage="ffeeddccbbaa9988", created=now + 20)), now + 20) is None


def test_checksum_still_catches_damage():
    snap = unsigned()
    obj = msgpack.unpackb(codec.encode(snap))
    obj["step"] += 1
    with pytest.raises(SnapshotError) as e:
        from_snapshot(WeightSnapshot.model_validate(obj))
    assert e.value.reason == "bad_checksum"

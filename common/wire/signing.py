"""Authenticity of weight snapshots: Ed25519 signatures, trusted keys, and which snapshot may replace which.

A snapshot's checksum (sha256, common/learning/snapshot.py) only detects corruption: anyone can
recompute it. Authenticity comes from the trainer's private key. The signed bytes are the snapshot's
*canonical form*: every field but ``signature``, as a msgpack map with sorted keys (floats as
float64, integers in their shortest form, bytes as bin). A field added to WeightSnapshot later is
therefore covered without touching this module, and so is the checksum.

Identity: ``trainer`` is the key id (the first 16 hex digits of sha256 over the raw 32-byte public
key), ``lineage`` a random id a trainer picks when it starts training from scratch and keeps in its
checkpoint. Versions count within one (trainer, lineage): :class:`SnapshotGate` compares versions
only there, and orders different lineages by their signed ``created`` time, so neither a forged
version 2⁶³−1 (it does not verify) nor a replayed old snapshot (older than the loaded one) nor a
restarted trainer's fresh v1 (a new lineage, newer) locks anyone out.

Files: ``odomlearn keygen`` writes ``trainer.key`` (PKCS#8 PEM, mode 0600) and ``trainer.pub``
(SubjectPublicKeyInfo PEM). The trainer takes ``--signing-key`` (env ODOMLEARN_SIGNING_KEY), inference
``--trusted-keys`` (env ODOMLEARN_TRUSTED_KEYS, several paths separated by ``os.pathsep``; a file may
hold several PEM keys, a directory means every ``*.pub`` in it).

Needs only ``cryptography`` and ``msgpack``: verification runs where torch is not installed.
"""

from __future__ import annotations

import hashlib
import os
import secrets
import time
from dataclasses import dataclass
from pathlib import Path

import msgpack
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from odomlearn.common.wire.messages import WeightSnapshot

KEY_FILE, PUB_FILE = "trainer.key", "trainer.pub"
ENV_SIGNING_KEY, ENV_TRUSTED_KEYS = "ODOMLEARN_SIGNING_KEY", "ODOMLEARN_TRUSTED_KEYS"
MAX_CLOCK_SKEW_NS = 60 * 10**9  # a snapshot "created" further in the future than this is refused
_PEM_END = b"-----END PUBLIC KEY-----"


class SignatureError(ValueError):
    """A snapshot that is not authentic; ``reason`` is a short counter name."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


class KeyFileError(ValueError):
    """A key file that cannot be used (missing, unreadable, not Ed25519): one line for the operator."""


def _sorted(obj):
    if isinstance(obj, dict):
        return {k: _sorted(obj[k]) for k in sorted(obj)}
    if isinstance(obj, list | tuple):
        return [_sorted(v) for v in obj]
    return obj


def canonical(snap: WeightSnapshot, without: tuple[str, ...] = ("signature",)) -> bytes:
    """The snapshot's fields except ``without``, as canonical msgpack (what is hashed and signed)."""
    d = snap.model_dump(mode="python", exclude=set(without))
    return msgpack.packb(_sorted(d), use_bin_type=True)


def key_id(public: Ed25519PublicKey) -> str:
    raw = public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:16]


def new_lineage() -> str:
    return secrets.token_hex(8)


class Signer:
    """The trainer's private key."""

    def __init__(self, private: Ed25519PrivateKey, path: str | None = None) -> None:
        self.private, self.path = private, path
        self.key_id = key_id(private.public_key())

    @classmethod
    def generate(cls) -> Signer:
        return cls(Ed25519PrivateKey.generate())

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> Signer:
        try:
            key = serialization.load_pem_private_key(Path(path).read_bytes(), password=None)
        except (OSError, ValueError, TypeError) as exc:
            raise KeyFileError(f"signing key {path}: {exc}") from None
        if not isinstance(key, Ed25519PrivateKey):
            raise KeyFileError(f"signing key {path} is a {type(key).__name__}, not an Ed25519 key")
        return cls(key, str(path))

    def sign(self, snap: WeightSnapshot) -> WeightSnapshot:
        """The snapshot with its signature; it must already name this key as its trainer (and carry the
        checksum made with that name: common/learning/snapshot.signed does both)."""
        if snap.trainer != self.key_id:
            raise ValueError(f"snapshot names trainer {snap.trainer!r}, this key is {self.key_id}")
        return snap.model_copy(update={"signature": self.private.sign(canonical(snap))})

    def public_pem(self) -> bytes:
        return self.private.public_key().public_bytes(
            serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
        )


def write_keypair(directory: str | os.PathLike, name: str = "trainer", overwrite: bool = False) -> tuple[Path, Path]:
    """A new key pair as DIR/NAME.key (0600) and DIR/NAME.pub; refuses to overwrite unless asked."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    key_path, pub_path = d / f"{name}.key", d / f"{name}.pub"
    if not overwrite and (key_path.exists() or pub_path.exists()):
        raise FileExistsError(f"{key_path} or {pub_path} exists (use --force to replace them)")
    signer = Signer.generate()
    pem = signer.private.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(pem)
    os.chmod(key_path, 0o600)
    pub_path.write_bytes(signer.public_pem())
    return key_path, pub_path


class TrustStore:
    """The trainer public keys a consumer accepts snapshots from, by key id."""

    def __init__(self, keys: list[Ed25519PublicKey] | None = None) -> None:
        self.keys: dict[str, Ed25519PublicKey] = {key_id(k): k for k in keys or []}

    def __bool__(self) -> bool:
        return bool(self.keys)

    @classmethod
    def from_paths(cls, paths: list[str]) -> TrustStore:
        keys: list[Ed25519PublicKey] = []
        for p in paths:
            files = sorted(Path(p).glob("*.pub")) if Path(p).is_dir() else [Path(p)]
            if not files:
                raise KeyFileError(f"trusted keys: no *.pub file in {p}")
            for f in files:
                keys += _load_public_keys(f)
        return cls(keys)

    @classmethod
    def from_env(cls, value: str | None) -> TrustStore:
        return cls.from_paths([p for p in (value or "").split(os.pathsep) if p])

    def verify(self, snap: WeightSnapshot) -> str:
        """The signer's key id if the snapshot is authentic (signed by a trusted key, unaltered); else
        SignatureError. Its content (checksum, tensors, probe) is checked by snapshot.verify after."""
        if snap.signature is None:
            raise SignatureError("unsigned", f"snapshot v{snap.version} carries no signature")
        key = self.keys.get(snap.trainer)
        if key is None:
            raise SignatureError("unknown_signer", f"snapshot v{snap.version} signed by {snap.trainer!r}")
        try:
            key.verify(snap.signature, canonical(snap))
        except InvalidSignature:
            raise SignatureError("bad_signature", f"snapshot v{snap.version} from {snap.trainer}") from None
        return snap.trainer


def _load_public_keys(path: Path) -> list[Ed25519PublicKey]:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise KeyFileError(f"trusted key {path}: {exc.strerror}") from None
    out = []
    for block in data.split(_PEM_END)[:-1]:
        try:
            key = serialization.load_pem_public_key(block + _PEM_END)
        except ValueError as exc:
            raise KeyFileError(f"trusted key {path}: {exc}") from None
        if not isinstance(key, Ed25519PublicKey):
            raise KeyFileError(f"trusted key {path}: a {type(key).__name__}, not an Ed25519 key")
        out.append(key)
    if not out:
        raise KeyFileError(f"trusted key {path}: no PEM public key in it")
    return out


@dataclass(frozen=True)
class Identity:
    """Where a snapshot stands: which trainer, which training run, which version, when."""

    trainer: str
    lineage: str
    version: int
    created: int

    @classmethod
    def of(cls, snap: WeightSnapshot) -> Identity:
        return cls(snap.trainer, snap.lineage, snap.version, snap.created)

    def __str__(self) -> str:
        return f"v{self.version} ({self.trainer}/{self.lineage})"


class SnapshotGate:
    """Decides whether an authentic snapshot replaces the loaded one (no rollback, no lock-out).

    - same trainer and lineage: only a higher version (a replay or a stale copy is refused);
    - another lineage or trainer: only one created later than the loaded one (a restarted trainer
      without its checkpoint starts a new lineage at v1 and still takes over; an old one replayed
      does not);
    - created more than MAX_CLOCK_SKEW_NS in the future: refused (it would block every real one);
    - a snapshot rejected at run time (``block``) and everything before it in its lineage: refused.
    """

    def __init__(self) -> None:
        self.current: Identity | None = None
        self.blocked: dict[tuple[str, str], int] = {}  # (trainer, lineage) → highest blocked version

    def judge(self, snap: WeightSnapshot, now_ns: int | None = None) -> str | None:
        """None if the snapshot may be loaded, else the reason it may not (a counter name)."""
        now_ns = time.time_ns() if now_ns is None else now_ns
        new = Identity.of(snap)
        if new.created > now_ns + MAX_CLOCK_SKEW_NS:
            return "from_future"
        if self.blocked.get((new.trainer, new.lineage), -1) >= new.version:
            return "blocked"
        cur = self.current
        if cur is None:
            return None
        if (new.trainer, new.lineage) == (cur.trainer, cur.lineage):
            return None if new.version > cur.version else "stale"
        return None if new.created > cur.created else "stale"

    def loaded(self, snap: WeightSnapshot) -> None:
        self.current = Identity.of(snap)

    def block(self, ident: Identity) -> None:
        key = (ident.trainer, ident.lineage)
        self.blocked[key] = max(self.blocked.get(key, -1), ident.version)

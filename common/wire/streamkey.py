"""Authenticity of the streams: a per-run secret and a MAC on every FusedSample and Odometry.

A snapshot is signed (common/wire/signing.py) because one process makes it and many trust it. The
25 Hz streams are different: the bridge's samples and inference's odometry must be checked at every
consumer, at every sample, and everything that makes or reads them belongs to one run. So they carry
an HMAC-SHA256 under a shared secret, the *stream key*: 32 random bytes in a file of mode 0600, which
`odomlearn up`/`demo` make per run directory (RUN_DIR/keys/stream.key) and hand to the bridge,
trainer, inference, metrics and the recorder (env ODOMLEARN_STREAM_KEY; `--stream-key FILE`;
`odomlearn keygen --stream -o DIR` makes one for services started by hand).

The tag travels in the Zenoh *attachment* of each put, not in the payload: the wire schema stays as it
is, a client without the key still reads every message, and nothing a publisher writes into the
payload can stand in for it. It is the first 16 bytes of HMAC-SHA256(key, DOMAIN ‖ key expression ‖
0x00 ‖ payload): bound to the key a message was put on (a sample replayed onto another robot's key,
or an odometry onto another source's, does not verify) and to the exact encoded bytes.

What a holder of the key can do: anything a bridge or inference can (it is one key for the run, not
one per process). What it does not stop: a replay of a real message. The order check stops that
(common/runtime/node.SequenceGuard): a real message is accepted once, and never after a newer one of
its stream.
"""

from __future__ import annotations

import hmac
import os
import secrets
import stat
from pathlib import Path

from odomlearn.common.wire.signing import KeyFileError

ENV_STREAM_KEY = "ODOMLEARN_STREAM_KEY"
KEY_FILE = "stream.key"
KEY_BYTES = 32
TAG_BYTES = 16
DOMAIN = b"odomlearn stream mac v1\x00"


class StreamKey:
    """The run's stream secret: tags outgoing payloads, verifies incoming ones."""

    def __init__(self, secret: bytes, path: str | None = None) -> None:
        if len(secret) != KEY_BYTES:
            where = f" {path}" if path else ""
            raise KeyFileError(f"stream key{where}: {len(secret)} bytes, expected {KEY_BYTES}")
        self._secret, self.path = secret, path

    @classmethod
    def generate(cls) -> StreamKey:
        return cls(secrets.token_bytes(KEY_BYTES))

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> StreamKey:
        """A key file: 64 hex digits (what write_stream_key writes). Refused if others may read it."""
        p = Path(path)
        try:
            mode = p.stat().st_mode
            text = p.read_text().strip()
        except (OSError, UnicodeDecodeError) as exc:
            raise KeyFileError(f"stream key {path}: {getattr(exc, 'strerror', None) or exc}") from None
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            octal = f"{stat.S_IMODE(mode):o}"
            raise KeyFileError(f"stream key {path} is readable by others (mode {octal}): chmod 600 {path}")
        try:
            secret = bytes.fromhex(text)
        except ValueError:
            raise KeyFileError(f"stream key {path}: not {2 * KEY_BYTES} hex digits") from None
        return cls(secret, str(path))

    def tag(self, key_expr: str, payload: bytes) -> bytes:
        """The attachment of a payload put on key_expr."""
        return hmac.digest(self._secret, DOMAIN + key_expr.encode() + b"\x00" + payload, "sha256")[:TAG_BYTES]

    def verify(self, key_expr: str, payload: bytes, tag: bytes) -> bool:
        return len(tag) == TAG_BYTES and hmac.compare_digest(self.tag(key_expr, payload), tag)


def write_stream_key(path: str | os.PathLike, overwrite: bool = False) -> Path:
    """A new random stream key at path (mode 0600, made so before anything is written)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    if p.exists() and not overwrite:
        raise FileExistsError(f"{p} exists (use --force to replace it)")
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_bytes(KEY_BYTES).hex() + "\n")
    os.chmod(p, 0o600)
    return p


def from_env_or_path(path: str | None) -> StreamKey | None:
    """The key a service was given (--stream-key, else env ODOMLEARN_STREAM_KEY), or None: no MACs."""
    path = path or os.environ.get(ENV_STREAM_KEY)
    return StreamKey.from_file(path) if path else None

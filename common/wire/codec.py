"""msgpack ⇄ pydantic codec: the only way bytes from the network become objects.

Decoding checks, in order: size limit, encoding (``application/msgpack;<Schema>/v<N>``), msgpack
well-formedness (with container limits, no ext types), then pydantic validation. Nothing is ever
unpickled. Every failure raises DecodeError with a short machine-readable ``reason`` so services
can count rejections per reason.
"""

from __future__ import annotations

from typing import TypeVar

import msgpack
import pydantic

from odomlearn.common.wire.messages import Message

MIME = "application/msgpack"
M = TypeVar("M", bound=Message)


class DecodeError(ValueError):
    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def encoding_for(cls: type[Message]) -> str:
    return f"{MIME};{cls.schema_id()}"


def encode(msg: Message) -> bytes:
    return msgpack.packb(msg.model_dump(mode="python"), use_bin_type=True)


def decode(payload: bytes, encoding: str | None, cls: type[M]) -> M:
    if len(payload) > cls.MAX_BYTES:
        raise DecodeError("too_large", f"{len(payload)} bytes > {cls.MAX_BYTES} for {cls.SCHEMA}")
    expected = encoding_for(cls)
    if encoding is not None and encoding != expected:
        raise DecodeError("wrong_schema", f"encoding {encoding!r}, expected {expected!r}")
    try:
        obj = msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_bin_len=cls.MAX_BYTES,
            max_str_len=65536,
            max_array_len=100_000,
            max_map_len=1024,
            ext_hook=_no_ext,
        )
    except DecodeError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types
        raise DecodeError("not_msgpack", str(exc)[:200]) from None
    if not isinstance(obj, dict):
        raise DecodeError("not_a_map", type(obj).__name__)
    try:
        return cls.model_validate(obj)
    except pydantic.ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ()))
        raise DecodeError("invalid", f"{where}: {first.get('msg')}"[:300]) from None


def _no_ext(code: int, data: bytes):
    raise DecodeError("not_msgpack", f"msgpack ext type {code} not allowed")

"""The wire format: msgpack of ``{"schema": <name/version>, "data": <fields>}``.

Decoding checks the schema name first (a wrong type or version is refused before any field is
read), then validates the fields with the message's pydantic model. Every failure is a
:class:`DecodeError` whose ``reason`` is a short kind (for counting) and whose message says why.
"""

from __future__ import annotations

from typing import TypeVar

import msgpack
from pydantic import ValidationError

from grasp_stabilizer.shared.contracts.msgs import Message

M = TypeVar("M", bound=Message)
#: The largest payload any receiver decodes (a dataset or a model artifact is a few MB).
MAX_PAYLOAD = 256 * 2**20


class DecodeError(ValueError):
    """A payload that is not a valid message of the expected type."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def encode(msg: Message) -> bytes:
    """Serialise a message (its schema name travels with it)."""
    return msgpack.packb({"schema": type(msg).SCHEMA, "data": msg.model_dump(mode="python")}, use_bin_type=True)


def decode(payload: bytes, cls: type[M]) -> M:
    """Parse ``payload`` as a ``cls``; raises :class:`DecodeError` (reason: too_large, malformed, schema, invalid)."""
    if len(payload) > MAX_PAYLOAD:
        raise DecodeError("too_large", f"{len(payload)} bytes, more than {MAX_PAYLOAD}")
    try:
        obj = msgpack.unpackb(payload, raw=False)
    except Exception as err:  # msgpack raises several types for garbage
        raise DecodeError("malformed", f"not msgpack ({type(err).__name__})") from None
    if not isinstance(obj, dict) or "schema" not in obj or "data" not in obj:
        raise DecodeError("malformed", "not a {schema, data} envelope")
    if obj["schema"] != cls.SCHEMA:
        raise DecodeError("schema", f"expected {cls.SCHEMA}, got {obj['schema']!r}")
    if not isinstance(obj["data"], dict):
        raise DecodeError("malformed", "data is not a map")
    try:
        return cls.model_validate(obj["data"])
    except ValidationError as err:
        first = err.errors()[0]
        loc = ".".join(str(p) for p in first["loc"])
        raise DecodeError("invalid", f"{loc}: {first['msg']}") from None

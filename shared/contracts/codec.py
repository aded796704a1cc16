"""The wire format: msgpack of ``{"schema": "<name>/<major>", "minor": m, "release": r, "data": <fields>}``.

Every message type has a schema version, a major (in its name, ``SCHEMA``) and a minor
(``MINOR``); the envelope also says the sender's release. The rule (docs/design.md, "Versioned
contracts"):

* a field added, optional (with a default), bumps the minor;
* anything else (a field removed, renamed, retyped, made required, or a new required field) bumps
  the major.

Decoding checks the name and major first: another type, or another major, is refused before any
field is read, and a major that is not this reader's is refused with an error naming both
versions and what to upgrade. A newer minor is read: its unknown fields are dropped and reported
(``ignored``), the rest validated with the message's pydantic model. A field this reader does not
know in a minor it does know is refused, as is anything else invalid. Every failure is a
:class:`DecodeError` whose ``reason`` is a short kind (for counting) and whose message says why.

The major travels in the name and the minor beside it (not ``<name>/1.2``) so that a reader of
release 0.1.0, which compared the name and knew no minor, still reads the messages of releases
that did not change them.
"""

from __future__ import annotations

from typing import TypeVar

import msgpack
from pydantic import ValidationError

from grasp_stabilizer.shared.contracts.msgs import Message
from grasp_stabilizer.shared.contracts.release import RELEASE

M = TypeVar("M", bound=Message)
#: The largest payload any receiver decodes (a dataset or a model artifact is a few MB).
MAX_PAYLOAD = 256 * 2**20


class DecodeError(ValueError):
    """A payload that is not a valid message of the expected type."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def version(cls: type[Message]) -> str:
    """A message type's schema version as people write it, e.g. ``grasp.HandState/1.0``."""
    return f"{cls.SCHEMA}.{cls.MINOR}"


def encode(msg: Message) -> bytes:
    """Serialise a message (its schema version and this release travel with it)."""
    cls = type(msg)
    return msgpack.packb(
        {"schema": cls.SCHEMA, "minor": cls.MINOR, "release": RELEASE, "data": msg.model_dump(mode="python")},
        use_bin_type=True,
    )


def _major(schema: str) -> tuple[str, int | None]:
    name, _, major = schema.rpartition("/")
    return (name, int(major)) if major.isascii() and major.isdigit() else (schema, None)


def decode(payload: bytes, cls: type[M], ignored: list[str] | None = None) -> M:
    """Parse ``payload`` as a ``cls``; raises :class:`DecodeError` (reason: too_large, malformed,
    schema, newer_major, older_major, invalid). The fields of a newer minor that this reader does
    not know are dropped and, when ``ignored`` is a list, appended to it."""
    if len(payload) > MAX_PAYLOAD:
        raise DecodeError("too_large", f"{len(payload)} bytes, more than {MAX_PAYLOAD}")
    try:
        obj = msgpack.unpackb(payload, raw=False)
    except Exception as err:  # msgpack raises several types for garbage
        raise DecodeError("malformed", f"not msgpack ({type(err).__name__})") from None
    if not isinstance(obj, dict) or "schema" not in obj or "data" not in obj:
        raise DecodeError("malformed", "not a {schema, data} envelope")
    schema = obj["schema"]
    if schema != cls.SCHEMA:
        _refuse_schema(schema, obj.get("release"), cls)
    minor = obj.get("minor", 0)  # release 0.1.0 sent none: its messages are the .0 of their major
    if type(minor) is not int or minor < 0:
        raise DecodeError("malformed", f"minor version {minor!r} is not an integer >= 0")
    data = obj["data"]
    if not isinstance(data, dict):
        raise DecodeError("malformed", "data is not a map")
    if minor > cls.MINOR:
        # a newer minor only adds optional fields: read the ones this reader knows
        extra = [k for k in data if k not in cls.model_fields]
        if extra:
            data = {k: v for k, v in data.items() if k in cls.model_fields}
            if ignored is not None:
                ignored.extend(str(k) for k in extra)
    try:
        return cls.model_validate(data)
    except ValidationError as err:
        first = err.errors()[0]
        loc = ".".join(str(p) for p in first["loc"])
        raise DecodeError("invalid", f"{loc}: {first['msg']}") from None


def _refuse_schema(schema: object, release: object, cls: type[Message]) -> None:
    sender = f"grasp-stabilizer {release}" if isinstance(release, str) and release else "a sender that names no release"
    name, major = _major(schema) if isinstance(schema, str) else ("", None)
    want_name, want_major = _major(cls.SCHEMA)
    if name != want_name or major is None or want_major is None or major == want_major:  # (another spelling: /01)
        raise DecodeError("schema", f"expected {cls.SCHEMA}, got {schema!r}")
    if major > want_major:
        raise DecodeError(
            "newer_major",
            f"{schema} (from {sender}) is a newer major version than this reader's {version(cls)} "
            f"(grasp-stabilizer {RELEASE}): upgrade this service to a release that reads {schema}",
        )
    raise DecodeError(
        "older_major",
        f"{schema} (from {sender}) is an older major version than this reader's {version(cls)} "
        f"(grasp-stabilizer {RELEASE}): upgrade the sender to a release that writes {cls.SCHEMA}",
    )

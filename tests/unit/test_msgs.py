"""Messages and the codec: round trips, schema checks, refusal of malformed and non-finite data."""

import math

import msgpack
import pytest
from pydantic import ValidationError

from grasp_stabilizer.shared.contracts.codec import DecodeError, decode, encode
from grasp_stabilizer.shared.contracts.keys import TABLE, key
from grasp_stabilizer.shared.contracts.msgs import ALL_MESSAGES, Command, HandState, Message


def test_every_message_field_is_described():
    for cls in ALL_MESSAGES:
        assert cls.SCHEMA.startswith("grasp.") and cls.SCHEMA.endswith("/1"), cls
        for name, f in cls.model_fields.items():
            assert f.description, f"{cls.__name__}.{name} has no description"


def test_round_trip_and_frozen():
    c = Command(step=3, controller="optimizer", u=[0.1, -0.2, 0.0, 1.5], model_version="m1")
    assert decode(encode(c), Command) == c
    with pytest.raises(ValidationError):  # frozen
        c.step = 4  # type: ignore[misc]


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_values_are_refused(bad):
    with pytest.raises(ValueError):
        Command(step=1, controller="x", u=[0.0, bad, 0.0, 0.0])
    raw = msgpack.packb(
        {"schema": Command.SCHEMA, "data": {"step": 1, "controller": "x", "u": [0.0, bad, 0.0, 0.0], "model_version": ""}}
    )
    with pytest.raises(DecodeError) as err:
        decode(raw, Command)
    assert err.value.reason == "invalid"


def test_wrong_schema_and_garbage_are_refused_with_a_reason():
    st = HandState(step=0, hand_time_s=0.0, s=[0.0] * 13, i=[0.0] * 8, u_applied=[0.0] * 4, mode="hold")
    with pytest.raises(DecodeError) as err:
        decode(encode(st), Command)
    assert err.value.reason == "schema"
    for junk in (b"", b"\xff\xfe", msgpack.packb([1, 2, 3]), msgpack.packb({"schema": Command.SCHEMA, "data": 5})):
        with pytest.raises(DecodeError) as err:
            decode(junk, Command)
        assert err.value.reason == "malformed"
    extra = msgpack.packb({"schema": Command.SCHEMA, "data": {"step": 1, "controller": "x", "u": [], "oops": 1}})
    with pytest.raises(DecodeError, match="oops"):
        decode(extra, Command)


def test_key_table_has_one_type_per_key_and_rejects_unknown_names():
    assert key("hand/state", "grasp/h1/") == "grasp/h1/hand/state"
    assert all(issubclass(k.msg, Message) for k in TABLE.values())
    with pytest.raises(KeyError):
        key("hand/nonsense", "grasp/h1/")

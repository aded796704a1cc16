"""Hostile input, property-based: every decoder is fed random bytes, wrong envelopes and schemas,
wrong shapes and types, NaN/inf, huge arrays and out-of-range values. Each is refused with a
reason (a DecodeError, never another exception); hand-IO's gate refuses what decodes but does not
fit the hand; nothing non-finite or out of limits is ever commanded. The number of cases tried is
written to runs/faults.json."""

from __future__ import annotations

import math
from collections import Counter

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from grasp_stabilizer.services.hand_io.core import HandIOCore
from grasp_stabilizer.shared.contracts import msgs
from grasp_stabilizer.shared.contracts.codec import DecodeError, decode, encode
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.contracts.msgs import Command, ControlRequest, DriverInfo
from tests.conftest import report_figures

pytestmark = pytest.mark.fault
TRIED: Counter[str] = Counter()
SETTINGS = settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
CLASSES = st.sampled_from(msgs.ALL_MESSAGES)


def _refused(payload: bytes, cls: type[msgs.Message], kind: str) -> str:
    TRIED[kind] += 1
    try:
        decode(payload, cls)
    except DecodeError as err:
        assert err.reason in ("too_large", "malformed", "schema", "newer_major", "older_major", "invalid") and str(err)
        return err.reason
    raise AssertionError(f"{kind}: decoded {payload[:60]!r} as {cls.__name__}")


@SETTINGS
@given(cls=CLASSES, payload=st.binary(max_size=512))
def test_random_bytes_are_refused(cls, payload):
    try:
        obj = msgpack.unpackb(payload, raw=False)
    except Exception:
        obj = None
    if isinstance(obj, dict) and obj.get("schema") == cls.SCHEMA:
        return  # (astronomically unlikely: a real envelope)
    _refused(payload, cls, "random_bytes")


I64 = st.integers(-(2**63), 2**63 - 1)  # what msgpack can carry
json_values = st.recursive(
    st.none() | st.booleans() | I64 | st.floats() | st.text(max_size=20) | st.binary(max_size=20),
    lambda c: st.lists(c, max_size=5) | st.dictionaries(st.text(max_size=8), c, max_size=5),
    max_leaves=20,
)


@SETTINGS
@given(cls=CLASSES, schema=st.text(max_size=40) | I64 | st.none(), data=json_values)
def test_wrong_schemas_and_envelopes_are_refused(cls, schema, data):
    if schema == cls.SCHEMA:
        schema = cls.SCHEMA + "x"
    _refused(msgpack.packb({"schema": schema, "data": data}, use_bin_type=True), cls, "wrong_schema")
    _refused(msgpack.packb(data, use_bin_type=True), cls, "no_envelope") if not (
        isinstance(data, dict) and "schema" in data
    ) else None


EXAMPLES = {
    msgs.HandState: msgs.HandState(
        step=3, hand_time_s=0.6, s=[0.5] * 13, i=[9.0] * 8, u_applied=[0.0] * 4, mode="stabilize", s_keep=[0.5] * 13
    ),
    msgs.Command: msgs.Command(step=3, controller="optimizer", u=[0.1] * 4),
    msgs.RawSensorsMsg: msgs.RawSensorsMsg(
        step=3,
        hand_time_s=0.6,
        muscle_length_m=[0.1] * 4,
        muscle_velocity_m_s=[0.0] * 4,
        muscle_tension_n=[40.0] * 4,
        loadcell_n=[2.0] * 9,
    ),
    msgs.TargetsMsg: msgs.TargetsMsg(step=3, target_length_m=[0.1] * 4),
    msgs.ControlRequest: msgs.ControlRequest(op="set_mode", mode="stabilize", controller="optimizer"),
    msgs.OptimizerControl: msgs.OptimizerControl(algorithm="mppi", model_version="m1", seed=1),
}
BAD_VALUES = st.sampled_from(
    [math.nan, math.inf, -math.inf, "x", None, [1.0] * 5000, {"a": 1}, [math.nan], [[1.0]], -1, 2**63 - 1, -(2**63), True]
)


@SETTINGS
@given(cls=st.sampled_from(list(EXAMPLES)), data=st.data())
def test_bad_fields_are_refused(cls, data):
    good = EXAMPLES[cls].model_dump(mode="python")
    field = data.draw(st.sampled_from(sorted(good)))
    bad = data.draw(BAD_VALUES)
    mutated = {**good, field: bad}
    try:
        cls.model_validate(mutated)  # some substitutions are still valid (e.g. None where optional)
        return
    except Exception:
        pass
    assert (
        _refused(msgpack.packb({"schema": cls.SCHEMA, "data": mutated}, use_bin_type=True, default=str), cls, "bad_field")
        == "invalid"
    )


@SETTINGS
@given(cls=st.sampled_from(list(EXAMPLES)), data=st.data())
def test_a_newer_minor_drops_only_the_fields_it_adds_and_still_refuses_bad_known_ones(cls, data):
    good = EXAMPLES[cls].model_dump(mode="python")
    unknown = data.draw(st.dictionaries(st.text(min_size=1, max_size=8).filter(lambda k: k not in good), json_values, max_size=4))
    minor = data.draw(st.integers(cls.MINOR + 1, 2**31))
    payload = {**good, **unknown}
    ignored: list[str] = []
    TRIED["newer_minor"] += 1
    got = decode(msgpack.packb({"schema": cls.SCHEMA, "minor": minor, "data": payload}, use_bin_type=True), cls, ignored)
    assert got == EXAMPLES[cls] and sorted(ignored) == sorted(unknown)
    # the same unknown fields under this reader's own minor are refused
    if unknown:
        same = msgpack.packb({"schema": cls.SCHEMA, "minor": cls.MINOR, "data": payload}, use_bin_type=True)
        assert _refused(same, cls, "unknown_field_same_minor") == "invalid"
    field = data.draw(st.sampled_from(sorted(good)))
    bad = {**payload, field: data.draw(BAD_VALUES)}
    try:
        cls.model_validate({**good, field: bad[field]})
        return
    except Exception:
        pass
    envelope = {"schema": cls.SCHEMA, "minor": minor, "data": bad}
    assert _refused(msgpack.packb(envelope, use_bin_type=True, default=str), cls, "bad_field_newer_minor") == "invalid"


@SETTINGS
@given(
    cls=CLASSES,
    minor=st.none() | st.booleans() | st.floats() | st.text(max_size=5) | st.integers(min_value=-(2**63), max_value=-1),
)
def test_a_minor_that_is_not_a_count_is_refused(cls, minor):
    envelope = {"schema": cls.SCHEMA, "minor": minor, "data": {}}
    assert _refused(msgpack.packb(envelope, use_bin_type=True), cls, "bad_minor") == "malformed"


def test_huge_payload_is_refused_before_parsing():
    from grasp_stabilizer.shared.contracts.codec import MAX_PAYLOAD

    TRIED["huge_payload"] += 1
    with pytest.raises(DecodeError) as e:
        decode(b"\x00" * (MAX_PAYLOAD + 1), msgs.Command)
    assert e.value.reason == "too_large"


def _core():
    cfg = build_config()
    info = DriverInfo(
        driver="sim",
        min_length_m=[0.05] * 4,
        max_length_m=[0.3] * 4,
        max_tension_n=[100.0] * 4,
        n_loadcells=9,
        rate_hz=5.0,
        clock="lockstep",
        grasp_posture_m=[0.15] * 4,
        step=0,
    )
    core = HandIOCore(cfg, info)
    core.control(ControlRequest(op="set_mode", mode="stabilize", controller="optimizer"))
    return cfg, core


@SETTINGS
@given(
    u=st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=0, max_size=12),
    step_offset=st.integers(-5, 5),
    controller=st.sampled_from(["optimizer", "intruder", "search_collector"]),
)
def test_what_decodes_but_does_not_fit_never_reaches_the_hand(u, step_offset, controller):
    TRIED["gate"] += 1
    cfg, core = _core()
    from grasp_stabilizer.shared.contracts.sensing import RawSensors

    raw = RawSensors(
        muscle_length_m=np.full(4, 0.15),
        muscle_velocity_m_s=np.zeros(4),
        muscle_tension_n=np.full(4, 40.0),
        loadcell_n=np.full(9, 2.0),
        hand_time_s=1.0,
    )
    core.on_reading(raw, 10)
    cmd = decode(encode(Command(step=max(0, 10 + step_offset), controller=controller, u=u)), Command)
    verdict = core.on_command(cmd)
    target, _ = core.advance(10)
    ok = controller == "optimizer" and step_offset in (-1, 0) and len(u) == 4  # real time: a command has until the next reading
    assert verdict.accepted == ok
    assert np.all(np.isfinite(target))
    du = core.u_cur
    assert np.all(du >= cfg.limits.u_min - 1e-12) and np.all(du <= cfg.limits.u_max + 1e-12)
    assert np.all(np.abs(du) <= cfg.hand_io.max_du_per_step + 1e-12)  # from u = 0, one step


def test_zz_report_cases_tried():
    report_figures("hostile_input", {"cases": dict(TRIED), "total": sum(TRIED.values())})
    print("hostile input cases tried:", dict(TRIED), sum(TRIED.values()))
    assert sum(TRIED.values()) > 1000

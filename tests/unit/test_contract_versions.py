"""Versioned contracts: the committed snapshot of every message type, the minor and major rules,
and what a reader does with a newer minor (reads it, counts what it ignored) or another major
(refuses it with one error naming both versions and what to upgrade)."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import ClassVar

import msgpack
import pytest
from pydantic import Field

from grasp_stabilizer.shared.contracts import schemas
from grasp_stabilizer.shared.contracts.codec import DecodeError, decode, encode, version
from grasp_stabilizer.shared.contracts.msgs import ALL_MESSAGES, Command
from grasp_stabilizer.shared.contracts.release import RELEASE
from grasp_stabilizer.shared.runtime.bus import InMemoryBus

ROOT = Path(__file__).resolve().parents[2]
CMD = Command(step=3, controller="optimizer", u=[0.1, -0.2, 0.0, 1.5], model_version="m1")


class CommandNextMinor(Command):
    """Command as a later release might write it: one optional field more, the minor bumped."""

    MINOR: ClassVar[int] = Command.MINOR + 1
    urgency: float = Field(0.0, description="A field this release does not know.")


class CommandUnbumped(Command):
    """The same field added without the bump the rule asks for."""

    urgency: float = Field(0.0, description="Added without a version bump.")


class CommandRequiredAtMinor(Command):
    """A required field added with only a minor bump: a reader of the older minor cannot fill it."""

    MINOR: ClassVar[int] = Command.MINOR + 1
    urgency: float = Field(..., description="Required: needs a new major.")


class CommandNextMajor(Command):
    """Command under a new major version."""

    SCHEMA: ClassVar[str] = "grasp.Command/2"


class CommandOlderMajor(Command):
    SCHEMA: ClassVar[str] = "grasp.Command/0"


def test_the_release_is_the_packages_version():
    assert tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"] == RELEASE


def test_every_message_type_matches_the_committed_snapshot():
    assert schemas.check() == []
    assert {cls.SCHEMA for cls in ALL_MESSAGES} <= set(schemas.load())
    assert len({cls.SCHEMA for cls in ALL_MESSAGES}) == len(ALL_MESSAGES)  # one name a type


def test_a_field_added_without_a_version_bump_fails_the_snapshot_check():
    problems = schemas.check((CommandUnbumped,))
    assert len(problems) == 1 and "grasp.Command/1.0" in problems[0]
    assert "changed without a version bump (added urgency)" in problems[0] and "bump MINOR" in problems[0]
    with pytest.raises(ValueError, match="recorded with other fields"):
        schemas.record((CommandUnbumped,))


def test_a_minor_bump_records_and_passes_and_versions_never_go_back():
    snap = schemas.record((CommandNextMinor,))
    assert set(snap["grasp.Command/1"]) == {"0", "1"} and schemas.check((CommandNextMinor,), snap) == []
    problems = schemas.check((Command,), snap)  # the code at .0 against a snapshot at .1
    assert any("records .1, the code says .0" in p for p in problems)
    assert any("not in the snapshot" in p for p in schemas.check((CommandNextMinor,)))  # not recorded yet


def test_a_required_field_or_a_retyped_field_under_a_minor_bump_needs_a_major():
    with pytest.raises(
        ValueError,
        match=r"grasp.Command/1.1 is not a minor step from .0 \(added urgency; required .* -> .*urgency.*needs a new major",
    ):
        schemas.record((CommandRequiredAtMinor,))
    snap = schemas.load()
    retyped = {**snap["grasp.Command/1"]["0"], "fields": {**snap["grasp.Command/1"]["0"]["fields"], "step": {"type": "string"}}}
    assert "changed step" in schemas.minor_step_problem(snap["grasp.Command/1"]["0"], retyped)


def test_a_reader_reads_a_newer_minor_without_the_fields_it_does_not_know_and_counts_them():
    newer = CommandNextMinor(**CMD.model_dump(), urgency=2.0)
    ignored: list[str] = []
    assert decode(encode(newer), Command, ignored) == CMD and ignored == ["urgency"]
    bus = InMemoryBus()
    got: list[Command] = []
    bus.subscribe("hand/command", got.append)
    for _ in range(3):
        bus.publish_raw("hand/command", encode(newer))
    assert got == [CMD] * 3
    assert bus.counters() == {"ignored_field:hand/command:urgency": 3}


def test_an_unknown_field_under_this_readers_own_minor_is_refused():
    data = {**CMD.model_dump(), "urgency": 2.0}
    for envelope in ({"schema": Command.SCHEMA, "minor": Command.MINOR, "data": data}, {"schema": Command.SCHEMA, "data": data}):
        with pytest.raises(DecodeError, match="urgency") as err:
            decode(msgpack.packb(envelope), Command)
        assert err.value.reason == "invalid"


def test_a_message_of_release_0_1_0_without_a_minor_reads_as_the_first_minor():
    old = msgpack.packb({"schema": "grasp.Command/1", "data": CMD.model_dump()})  # 0.1.0's envelope
    assert decode(old, Command) == CMD


def test_a_newer_major_is_refused_with_one_error_naming_both_versions_and_what_to_upgrade():
    payload = msgpack.packb({"schema": "grasp.Command/2", "minor": 0, "release": "0.9.0", "data": CMD.model_dump()})
    with pytest.raises(DecodeError) as err:
        decode(payload, Command)
    assert err.value.reason == "newer_major"
    assert str(err.value) == (
        "newer_major: grasp.Command/2 (from grasp-stabilizer 0.9.0) is a newer major version than this reader's "
        f"grasp.Command/1.0 (grasp-stabilizer {RELEASE}): upgrade this service to a release that reads grasp.Command/2"
    )
    drops: list[tuple[str, str, str]] = []
    bus = InMemoryBus(on_drop=lambda *d: drops.append(d))
    got: list[Command] = []
    bus.subscribe("hand/command", got.append)
    for _ in range(2):
        bus.publish_raw("hand/command", encode(CommandNextMajor(**CMD.model_dump())))
    assert got == [] and bus.counters() == {"dropped:hand/command:newer_major": 2}
    assert len(drops) == 1 and "upgrade this service" in drops[0][2] and f"grasp-stabilizer {RELEASE}" in drops[0][2]


def test_an_older_major_is_refused_asking_for_the_sender_to_be_upgraded():
    with pytest.raises(
        DecodeError, match=r"older major version .* upgrade the sender to a release that writes grasp.Command/1"
    ) as err:
        decode(encode(CommandOlderMajor(**CMD.model_dump())), Command)
    assert err.value.reason == "older_major"
    with pytest.raises(DecodeError) as err:  # another type is not a version question
        decode(msgpack.packb({"schema": "grasp.HandState/2", "data": {}}), Command)
    assert err.value.reason == "schema"


def test_the_envelope_says_the_version_and_the_release():
    env = msgpack.unpackb(encode(CMD))
    assert (env["schema"], env["minor"], env["release"]) == ("grasp.Command/1", 0, RELEASE)
    assert version(Command) == "grasp.Command/1.0"


def test_the_ignored_field_names_from_the_wire_are_short_and_few():
    data = {**CMD.model_dump(), **{f"f{k}" + "x" * 100: 1.0 for k in range(40)}}
    bus = InMemoryBus()
    got: list[Command] = []
    bus.subscribe("hand/command", got.append)
    bus.publish_raw("hand/command", msgpack.packb({"schema": Command.SCHEMA, "minor": 7, "data": data}))
    names = [k.split(":", 2)[2] for k in bus.counters()]
    assert got == [CMD] and len(names) == 17 and "<more>" in names and max(map(len, names)) <= 64
    assert bus.counters()["ignored_field:hand/command:<more>"] == 24


def test_another_spelling_of_the_same_major_is_a_wrong_schema_not_an_older_one():
    with pytest.raises(DecodeError) as err:
        decode(msgpack.packb({"schema": "grasp.Command/01", "data": CMD.model_dump()}), Command)
    assert err.value.reason == "schema"

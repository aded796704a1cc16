"""hand-IO and the simulated hand over real Zenoh (in one process, separate sessions): the
lockstep loop, arbitration, and the watchdog when the controller goes quiet."""

from __future__ import annotations

import threading

import pytest

from grasp_stabilizer.shared.contracts.msgs import Command, ControlRequest, HandEvent, HandState
from tests.integration.conftest import start_hand


@pytest.fixture
def hand():
    bus, close = start_hand({"hand_io.lockstep_timeout_s": 0.2})
    try:
        yield bus
    finally:
        close()


def test_commands_are_gated_and_the_watchdog_holds_when_the_controller_goes_quiet(hand):
    bus = hand
    states: list[HandState] = []
    events: list[HandEvent] = []
    answered = threading.Event()
    quiet_after = 10
    got_watchdog = threading.Event()

    def on_state(st: HandState) -> None:
        if st.mode != "stabilize":
            return
        states.append(st)
        if len(states) <= quiet_after:
            bus.publish("hand/command", Command(step=st.step, controller="test", u=[-0.3] * 4))
            bus.publish("hand/command", Command(step=st.step, controller="intruder", u=[2.0] * 4))
            answered.set()

    bus.subscribe("hand/state", on_state)
    bus.subscribe("hand/events", lambda e: (events.append(e), e.kind == "watchdog" and got_watchdog.set()))
    keep = bus.query("hand/control", ControlRequest(op="capture_keep", keep_s=0.4), timeout_s=30)
    assert keep.ok and keep.keep_id == 1 and len(keep.s_keep) == 13
    bus.query("hand/control", ControlRequest(op="set_mode", mode="stabilize", controller="test"))
    assert got_watchdog.wait(30), "the watchdog never fired"
    status = bus.query("hand/control", ControlRequest(op="status"))
    # the intruder was refused every time; the active controller's -0.3 went through, rate-limited
    assert status.counters["refused:not_active"] >= quiet_after - 1
    applied = [st.u_applied for st in states]
    assert applied[quiet_after + 1] == pytest.approx([-0.3] * 4)
    # after the controller went quiet, the last safe command is held
    assert all(u == pytest.approx([-0.3] * 4) for u in applied[quiet_after + 1 :])
    kinds = [e.kind for e in events]
    assert "refused:not_active" in kinds and kinds.count("refused:not_active") == 1  # once per kind

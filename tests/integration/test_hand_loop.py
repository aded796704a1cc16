"""hand-IO and the simulated hand over real Zenoh (in one process, separate sessions): the
lockstep loop, arbitration, and the watchdog when the controller goes quiet."""

from __future__ import annotations

import threading

import pytest

from shared.bus import ZenohBus
from shared.config import build_config
from shared.msgs import Command, ControlRequest, HandEvent, HandState
from services.hand_io import node as hand_io
from services.sim_hand import node as sim_hand
from services.system import free_port


@pytest.fixture
def hand(tmp_path):
    eps = [f"tcp/127.0.0.1:{free_port()}" for _ in range(3)]
    hid = f"loop{free_port()}"

    def cfg(k):
        return build_config(overrides={"bus.listen": [eps[k]], "bus.connect": [e for j, e in enumerate(eps) if j != k],
                                       "bus.hand_id": hid, "hand_io.lockstep_timeout_s": 0.2})

    stop = threading.Event()
    buses = [ZenohBus(cfg(k).bus) for k in range(3)]
    closers = [sim_hand.start(buses[0], cfg(0), stop)]
    buses[0].declare_alive("driver")
    closers.append(hand_io.start(buses[1], cfg(1), stop))
    buses[1].declare_alive("hand_io")
    buses[2].wait_alive(["hand_io", "driver"], 20)
    try:
        yield buses[2]
    finally:
        stop.set()
        for c in reversed(closers):
            c()
        for b in buses:
            b.close()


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

"""The bridge kit and hand-IO's loop on the in-memory bus: a fake lockstep hand served by
DriverServer, hand-IO reading it through the very same link it uses on Zenoh."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.contracts.msgs import (
    Command,
    ControlRequest,
    DriverInfo,
    HandState,
    InfoQuery,
    RawSensorsMsg,
    TargetsMsg,
)
from grasp_stabilizer.shared.contracts.sensing import RawSensors, target_length_m
from grasp_stabilizer.shared.hand.bridge import DriverServer
from grasp_stabilizer.shared.hand.driver import DriverLimits
from grasp_stabilizer.shared.runtime.bus import InMemoryBus, wait_for
from grasp_stabilizer.shared.runtime.service import ServiceStop

L0 = np.array([0.12, 0.12, 0.056, 0.013])


class FakeHand:
    """Lockstep: ``write`` advances one period; the reading's tensions follow the targets."""

    clock = "lockstep"

    def __init__(self):
        self.t = 0.0
        self.last = L0.copy()
        self.writes: list[np.ndarray] = []

    def connect(self) -> DriverLimits:
        return self.limits()

    def limits(self) -> DriverLimits:
        return DriverLimits(L0 - 0.01, L0 + 0.03, np.full(4, 100.0), 9, 5.0)

    def grasp_posture_m(self):
        return L0.copy()

    def read(self, timeout_s=None) -> RawSensors:
        return RawSensors(self.last, np.zeros(4), 40.0 + 1000.0 * (L0 - self.last), np.ones(9), self.t)

    def write(self, target):
        self.writes.append(np.asarray(target))
        self.last, self.t = np.asarray(target), self.t + 0.2
        return target

    def close(self) -> None:
        pass


def test_a_served_driver_speaks_the_contract():
    bus = InMemoryBus()
    readings: list[RawSensorsMsg] = []
    bus.subscribe("hand/raw/sensors", readings.append)
    hand = FakeHand()
    server = DriverServer(bus, hand, name="fake").start()
    try:
        assert "driver" in bus.alive()
        wait_for(lambda: readings, 5, "the first reading")
        info = bus.query("hand/raw/info", InfoQuery())
        assert isinstance(info, DriverInfo) and info.driver == "fake" and info.n_loadcells == 9 and info.clock == "lockstep"
        assert info.grasp_posture_m == pytest.approx(L0.tolist())
        bus.publish(
            "hand/raw/targets", TargetsMsg(step=readings[-1].step + 7, target_length_m=L0.tolist())
        )  # not the current step
        bus.publish("hand/raw/targets", TargetsMsg(step=0, target_length_m=(L0 - 0.005).tolist()))
        wait_for(lambda: any(r.step == 1 for r in readings), 5, "step 1")
        assert len(hand.writes) == 1 and hand.writes[0] == pytest.approx(L0 - 0.005)  # only the one naming the step advanced
        server.replace(FakeHand())  # a re-grasp: a new episode, published at once
        assert readings[-1].episode == 1 and readings[-1].step == 2
    finally:
        server.close()


def _hand_io(bus, stop, **over):
    from grasp_stabilizer.services.hand_io.node import HandIONode

    cfg = build_config(overrides=over)  # monitoring is off by default
    return HandIONode(bus, cfg, stop).start()


def test_hand_io_recovers_from_a_failing_step_and_exits_when_it_keeps_failing(monkeypatch):
    from grasp_stabilizer.services.hand_io import node as hand_io_node

    monkeypatch.setattr(hand_io_node, "MAX_LOOP_ERRORS", 4)  # the same rule, sooner
    bus = InMemoryBus()
    server = DriverServer(bus, FakeHand(), name="fake").start()
    stop = ServiceStop()
    states: list[HandState] = []
    bus.subscribe("hand/state", states.append)
    node = _hand_io(bus, stop)
    try:

        def answer(st: HandState) -> None:
            if st.mode == "stabilize":
                threading.Thread(
                    target=bus.publish, args=("hand/command", Command(step=st.step, controller="optimizer", u=[-0.1] * 4))
                ).start()

        bus.subscribe("hand/state", answer)
        bus.query("hand/control", ControlRequest(op="set_mode", mode="stabilize", controller="optimizer"))
        wait_for(lambda: len(states) > 5, 10, "states")
        real = node.core.on_reading
        fails = {"left": 1}

        def flaky(*a, **kw):  # type: ignore[no-untyped-def]
            if fails["left"] > 0:
                fails["left"] -= 1
                raise RuntimeError("injected")
            return real(*a, **kw)

        node.core.on_reading = flaky  # type: ignore[method-assign]
        n = len(states)
        wait_for(lambda: len(states) > n + 5, 10, "states after one failure")  # one failure: it goes on
        st = bus.query("hand/control", ControlRequest(op="status"))
        assert st.counters.get("loop_error") == 1 and not stop.is_set()

        fails["left"] = 10**6  # it keeps failing: the process must not look alive - it fails its stop
        wait_for(lambda: stop.is_set(), 30, "the node to give up")
        assert stop.failure and "hand-IO loop died" in stop.failure and "injected" in stop.failure
        assert node.link_counters["loop_error"] >= hand_io_node.MAX_LOOP_ERRORS
    finally:
        stop.set()
        node.close()
        server.close()


def test_a_driver_that_does_not_fit_is_refused_at_connect_naming_the_field():
    from grasp_stabilizer.services.hand_io.node import HandIONode
    from grasp_stabilizer.shared.runtime.bus import BusError

    class FiveCells(FakeHand):
        def limits(self) -> DriverLimits:
            return DriverLimits(L0 - 0.01, L0 + 0.03, np.full(4, 100.0), 5, 5.0)

    bus = InMemoryBus()
    server = DriverServer(bus, FiveCells(), name="five").start()
    try:
        with pytest.raises(
            BusError, match=r"does not fit the configured hand: DriverInfo\.n_loadcells: the driver declares 5 load cells"
        ):
            HandIONode(bus, build_config(), ServiceStop())
    finally:
        server.close()


class RealtimeHand:
    """Real time: ``read`` returns once per period (on the hand's own clock, waiting on a
    condition, as the simulated hand does); ``write`` only swaps the held target."""

    clock = "realtime"

    def __init__(self, period_s: float = 0.4, concurrent_write: bool = True):
        self.period_s = period_s
        self.concurrent_write = concurrent_write
        self.cv = threading.Condition()
        self.readings = 0  # how many readings read() has handed out
        self.writes: list[tuple[int, np.ndarray]] = []  # (readings handed out by then, target)
        self.stop = threading.Event()
        self.target = L0.copy()
        self.clock_thread = threading.Thread(target=self._tick, daemon=True)

    def connect(self) -> DriverLimits:
        if not self.clock_thread.is_alive():
            self.clock_thread.start()
        return self.limits()

    def limits(self) -> DriverLimits:
        return DriverLimits(L0 - 0.01, L0 + 0.03, np.full(4, 100.0), 9, 1.0 / self.period_s)

    def grasp_posture_m(self):
        return L0.copy()

    def _tick(self) -> None:
        self.ticks = 0
        while not self.stop.wait(self.period_s):
            with self.cv:
                self.ticks += 1
                self.cv.notify_all()

    def read(self, timeout_s=None) -> RawSensors:
        with self.cv:
            seen = getattr(self, "ticks", 0)
            if not self.cv.wait_for(lambda: getattr(self, "ticks", 0) > seen, timeout=timeout_s):
                raise TimeoutError("no tick")
            self.readings += 1
            return RawSensors(self.target, np.zeros(4), np.full(4, 40.0), np.ones(9), self.ticks * self.period_s)

    def write(self, target):
        with self.cv:
            self.writes.append((self.readings, np.asarray(target)))
            self.target = np.asarray(target)
        return target

    def close(self) -> None:
        self.stop.set()


@pytest.mark.parametrize("concurrent", [True, False])
def test_real_time_targets_reach_a_concurrent_driver_at_once_others_before_the_next_read(concurrent):
    """A target that answers reading k reaches a ``concurrent_write`` driver while the hand is
    still in period k (it acts from the next tick); any other driver gets it before the read after
    the next reading - never while it reads."""
    bus = InMemoryBus()
    readings: list[RawSensorsMsg] = []
    bus.subscribe("hand/raw/sensors", readings.append)
    hand = RealtimeHand(concurrent_write=concurrent)
    server = DriverServer(bus, hand, name="rt").start()
    try:
        assert server.write_on_arrival is concurrent
        wait_for(lambda: readings, 10, "the first reading")
        with hand.cv:
            k, handed = readings[-1].step, hand.readings
        bus.publish("hand/raw/targets", TargetsMsg(step=k, target_length_m=(L0 - 0.004).tolist()))
        wait_for(lambda: hand.writes, 10, "the targets written")
        at, target = hand.writes[0]
        assert target == pytest.approx(L0 - 0.004)
        if concurrent:
            # no reading was handed out between the publish and the write (the next comes a period later)
            assert at == handed
        else:
            assert at == handed + 1
    finally:
        server.close()


def test_real_time_hand_io_writes_a_command_as_it_arrives_not_at_the_next_reading():
    """The hand holds the latest target: a command answering state k must reach it while the hand
    is still in period k, or it acts a period late (a period of dead time the lockstep trials never
    had). Each state says how old its command was when applied and whether the hand held instead."""
    bus = InMemoryBus()
    hand = RealtimeHand(period_s=0.4)
    server = DriverServer(bus, hand, name="rt").start()
    stop = ServiceStop()
    states: list[HandState] = []

    def answer(st: HandState) -> None:
        if st.mode == "stabilize":
            states.append(st)
            with hand.cv:
                handed = hand.readings
            cmd = Command(step=st.step, controller="optimizer", u=[-0.05 * len(states)] * 4, made_s=time.time())
            answered.append((st.step, handed))
            threading.Thread(target=bus.publish, args=("hand/command", cmd)).start()

    answered: list[tuple[int, int]] = []
    bus.subscribe("hand/state", answer)
    node = _hand_io(bus, stop, **{"control.rate_hz": 2.5})
    try:
        bus.query("hand/control", ControlRequest(op="set_mode", mode="stabilize", controller="optimizer"))
        wait_for(lambda: len(states) >= 4, 10, "states")
        with hand.cv:
            writes = list(hand.writes)
        for j, (step, handed) in enumerate(answered[:3]):
            want = target_length_m(np.full(4, -0.05 * (j + 1)), L0)
            at = [n for n, w in writes if np.allclose(w, want)]
            assert at and at[0] == handed, (step, handed, at)  # written before the next reading went out
        later = states[1:4]
        assert not any(st.held for st in later)
        assert all(st.cmd_age_ms is not None and 0 <= st.cmd_age_ms < 200 for st in later)
    finally:
        stop.set()
        node.close()
        server.close()


def test_real_time_targets_for_the_grasp_before_a_regrasp_never_reach_the_new_one():
    bus = InMemoryBus()
    readings: list[RawSensorsMsg] = []
    bus.subscribe("hand/raw/sensors", readings.append)
    server = DriverServer(bus, RealtimeHand(period_s=0.2), name="rt").start()
    new = RealtimeHand(period_s=0.2)
    try:
        wait_for(lambda: readings, 10, "the first reading")
        old_step = readings[-1].step
        server.replace(new)
        wait_for(lambda: readings[-1].episode == 1, 10, "a reading of the new grasp")
        bus.publish(
            "hand/raw/targets", TargetsMsg(step=old_step, target_length_m=(L0 - 0.004).tolist())
        )  # late, for the old grasp
        bus.publish("hand/raw/targets", TargetsMsg(step=readings[-1].step, target_length_m=(L0 - 0.002).tolist()))
        wait_for(lambda: new.writes, 10, "the new grasp's targets")
        assert [w for _, w in new.writes] == [pytest.approx(L0 - 0.002)]
    finally:
        server.close()


def test_a_mode_switch_right_after_a_hold_state_went_out_does_not_stall_the_lockstep_hand():
    """set_mode can land between a state going out (stamped hold) and the loop's lockstep wait.
    The new controller never answers a state it did not see in its mode, so hand-IO must take that
    step at the held command at once, as out of the hold wait, and not wait
    ``hand_io.lockstep_timeout_s`` for it (the e2e suite's search collector gave up after 10 s)."""
    bus = InMemoryBus()
    server = DriverServer(bus, FakeHand(), name="fake").start()
    stop = ServiceStop()
    searched: list[HandState] = []

    def answer(st: HandState) -> None:  # a controller: answers only the states it saw in its mode
        if st.mode == "search":
            searched.append(st)
            threading.Thread(
                target=bus.publish, args=("hand/command", Command(step=st.step, controller="collector", u=[0.0] * 4))
            ).start()

    bus.subscribe("hand/state", answer)
    node = _hand_io(bus, stop, **{"hand_io.lockstep_timeout_s": 60.0})
    try:
        real = node.core.on_reading
        switch = {"armed": True}

        def then_switch(*a, **kw):  # type: ignore[no-untyped-def]
            state = real(*a, **kw)
            if switch["armed"] and state.mode == "hold":
                switch["armed"] = False  # the request lands now: after the stamp, before the wait
                node.core.control(ControlRequest(op="set_mode", mode="search", controller="collector"))
            return state

        node.core.on_reading = then_switch  # type: ignore[method-assign]
        bus.publish("hand/raw/targets", TargetsMsg(step=0, target_length_m=L0.tolist()))  # one more hold reading
        wait_for(lambda: len(searched) >= 3, 5, "the search's states (hand-IO waited on a hold state's command)")
        assert not switch["armed"]
        assert bus.query("hand/control", ControlRequest(op="status")).counters.get("missed", 0) == 0
    finally:
        stop.set()
        node.close()
        server.close()


def test_a_restarted_hand_io_resumes_from_the_targets_the_driver_holds():
    """Found by the chaos run: a hand-IO that restarts (or a link that comes back) must not jump the
    hand to the grasp posture; the driver says what it holds, hand-IO goes on from there."""
    bus = InMemoryBus()
    hand = SlowWriteHand()
    server = DriverServer(bus, hand, name="fake").start()
    assert bus.query("hand/raw/info", InfoQuery()).target_length_m == []  # nothing written yet
    sent: list[TargetsMsg] = []
    readings: list[RawSensorsMsg] = []
    bus.subscribe("hand/raw/targets", sent.append)
    bus.subscribe("hand/raw/sensors", readings.append)
    stop = ServiceStop()
    node = _hand_io(bus, stop)
    du = node.cfg.hand_io.max_du_per_step
    u_sent = {"u": [1.5] * 4}
    try:

        def answer(st: HandState) -> None:
            if st.mode == "stabilize":
                cmd = Command(step=st.step, controller="optimizer", u=u_sent["u"])
                threading.Thread(target=bus.publish, args=("hand/command", cmd)).start()

        bus.subscribe("hand/state", answer)
        bus.query("hand/control", ControlRequest(op="set_mode", mode="stabilize", controller="optimizer"))
        wait_for(lambda: len(hand.writes) > 6, 10, "the hand driven away from the grasp posture")
    finally:
        stop.set()
        node.close()
    assert not node.worker.is_alive()  # closed: it sends nothing more
    # The bridge writes targets on its own thread, from a queue: when hand-IO's close() returns,
    # the last targets it sent may not be written yet (the slow write makes that the usual case).
    # The hand has answered them once it publishes the reading that follows them.
    last = sent[-1].step
    wait_for(lambda: readings[-1].step > last, 5, "the hand to answer the old hand-IO's last targets")
    held = bus.query("hand/raw/info", InfoQuery()).target_length_m
    assert held == pytest.approx(hand.writes[-1].tolist()) and held[0] > L0[0] + 0.01  # 1.5 model units = 15 mm
    n = len(hand.writes)
    stop2 = ServiceStop()
    node2 = _hand_io(bus, stop2)  # a new hand-IO, in hold: it must hold what the hand has
    try:
        st = bus.query("hand/control", ControlRequest(op="status"))
        assert st.mode == "hold" and st.u_applied == pytest.approx([1.5] * 4)
        u_sent["u"] = [0.0] * 4  # a controller that wants the grasp posture back gets there at the rate limit
        bus.query("hand/control", ControlRequest(op="set_mode", mode="stabilize", controller="optimizer"))
        wait_for(lambda: len(hand.writes) > n + 3, 10, "targets from the new hand-IO")
        steps = np.array(hand.writes[n - 1 :])
        assert np.abs(np.diff(steps, axis=0)).max() <= du / 100.0 + 1e-12  # never a jump back to L0
        # lockstep: the first step out of hold may go at the held command, then down at the rate limit
        assert any(np.allclose(x, np.array(held) - du / 100.0) for x in steps[1:3])
    finally:
        stop2.set()
        node2.close()
    server.replace(FakeHand())  # a re-grasp holds its own posture: nothing to resume
    assert bus.query("hand/raw/info", InfoQuery()).target_length_m == []
    server.close()


class SlowWriteHand(FakeHand):
    """A hand whose write takes a while, as a serial link's does; ``gate`` (set by default) holds
    every write until it is set."""

    def __init__(self):
        super().__init__()
        self.gate = threading.Event()
        self.gate.set()

    def write(self, target):
        time.sleep(0.02)
        self.gate.wait(10)
        return super().write(target)


def test_the_bridge_writes_targets_after_they_are_sent_so_a_closed_hand_io_may_have_some_unwritten():
    """The order the restart test relies on, shown: a target hand-IO sent is written later, on the
    bridge's own thread; the reading after it is the proof that it was."""
    bus = InMemoryBus()
    hand = SlowWriteHand()
    server = DriverServer(bus, hand, name="fake").start()
    readings: list[RawSensorsMsg] = []
    bus.subscribe("hand/raw/sensors", readings.append)
    try:
        wait_for(lambda: readings, 5, "the first reading")
        hand.gate.clear()  # the link is busy: the write waits
        bus.publish("hand/raw/targets", TargetsMsg(step=readings[-1].step, target_length_m=L0.tolist()))
        assert hand.writes == []  # sent, not written yet: publish only queued it
        hand.gate.set()
        wait_for(lambda: readings[-1].step == 1, 5, "the reading after the write")
        assert len(hand.writes) == 1
    finally:
        server.close()


def test_hand_io_stops_at_once_while_it_waits_for_a_lockstep_command():
    """A stop wakes the loop: it neither waits out ``lockstep_timeout_s`` (10 s, past close()'s join)
    nor writes the held command after it was told to stop."""
    bus = InMemoryBus()
    hand = FakeHand()
    server = DriverServer(bus, hand, name="fake").start()
    states: list[HandState] = []
    bus.subscribe("hand/state", states.append)
    stop = ServiceStop()
    node = _hand_io(bus, stop)
    try:
        bus.query("hand/control", ControlRequest(op="set_mode", mode="stabilize", controller="optimizer"))
        wait_for(lambda: any(st.mode == "stabilize" for st in states), 5, "a state in stabilize (no one answers it)")
        n = len(hand.writes)
        t0 = time.monotonic()
        node.close()
        assert not node.worker.is_alive() and time.monotonic() - t0 < 4.0  # within close()'s join of 5 s
        assert len(hand.writes) == n  # no miss written on the way out
    finally:
        stop.set()
        server.close()


def test_held_targets_outside_the_limits_or_of_another_size_are_not_resumed():
    from grasp_stabilizer.services.hand_io.core import HandIOCore

    cfg = build_config()
    lim = DriverLimits(L0 - 0.01, L0 + 0.03, np.full(4, 100.0), 9, 5.0)
    info = dict(
        driver="fake",
        min_length_m=lim.min_length_m.tolist(),
        max_length_m=lim.max_length_m.tolist(),
        max_tension_n=[100.0] * 4,
        n_loadcells=9,
        rate_hz=5.0,
        clock="lockstep",
        grasp_posture_m=L0.tolist(),
        step=3,
    )
    far = (L0 + np.array([0.5, -0.5, 0.001, 0.0])).tolist()  # beyond u_max and u_min, then inside
    core = HandIOCore(cfg, DriverInfo(**info, target_length_m=far))
    assert core.u_cur.tolist() == pytest.approx([cfg.limits.u_max, cfg.limits.u_min, 0.1, 0.0])
    assert HandIOCore(cfg, DriverInfo(**info, target_length_m=[0.1, 0.1])).u_cur.tolist() == [0.0] * 4
    assert HandIOCore(cfg, DriverInfo(**info)).u_cur.tolist() == [0.0] * 4


class RealTimeHand(FakeHand):
    """A reading every 50 ms whether or not targets come, as a real hand."""

    clock = "realtime"

    def limits(self) -> DriverLimits:
        return DriverLimits(L0 - 0.01, L0 + 0.03, np.full(4, 100.0), 9, 20.0)

    def read(self, timeout_s=None) -> RawSensors:
        time.sleep(0.05)
        self.t += 0.05
        return RawSensors(self.last, np.zeros(4), 40.0 + 1000.0 * (L0 - self.last), np.ones(9), self.t)

    def write(self, target):
        self.last = np.asarray(target)
        return target


def test_a_recording_ends_with_its_reason_when_hand_io_leaves_search_mode(tmp_path):
    """Found by the chaos run: a hand-IO that restarted (it starts in hold) left the collector
    waiting for search states for ever. Now the recording ends, says why, and keeps its rows."""
    from grasp_stabilizer.services.search_collector.node import SearchCollectorNode
    from grasp_stabilizer.shared.contracts.msgs import CollectRequest, Progress
    from grasp_stabilizer.shared.model.dataset import load_episodes

    bus = InMemoryBus()
    server = DriverServer(bus, RealTimeHand(), name="fake").start()
    stop = ServiceStop()
    from grasp_stabilizer.services.hand_io.node import HandIONode

    node = HandIONode(bus, build_config(overrides=["control.rate_hz=20"]), stop).start()
    cfg = build_config(overrides=[f'data_dir="{tmp_path}"', "control.rate_hz=20"])
    collector = SearchCollectorNode(bus, cfg, stop)
    progress: list[Progress] = []
    bus.subscribe("collect/progress", progress.append)
    try:
        rep = bus.query("collect", CollectRequest(steps=100_000, seed=1))
        assert rep.ok
        wait_for(lambda: any(p.done >= 120 for p in progress), 20, "rows recorded")
        bus.query("hand/control", ControlRequest(op="set_mode", mode="hold"))  # what a restarted hand-IO is in
        wait_for(lambda: any(p.finished for p in progress), 10, "the recording to end")
        end = next(p for p in progress if p.finished)
        assert "left search mode" in end.error and "now hold" in end.error
        rows = sum(len(e) for e in load_episodes(tmp_path / "datasets", rep.dataset_id))
        assert end.written == rows >= 120  # the rows so far kept, whole, for --resume
        st = bus.query("hand/control", ControlRequest(op="status"))
        assert st.mode == "hold"  # the operator's hold stands: never taken back
    finally:
        stop.set()
        collector.close()
        node.close()
        server.close()


def test_a_recording_ends_with_its_reason_when_the_driver_restarts_its_step_counter(tmp_path):
    """Found by the hour's chaos run: after the simulated hand restarted (its step counter at 0
    again) a recording waited for a step above its last one - 110 s once - instead of ending."""
    from grasp_stabilizer.services.hand_io.node import HandIONode
    from grasp_stabilizer.services.search_collector.node import SearchCollectorNode
    from grasp_stabilizer.shared.contracts.msgs import CollectRequest, Progress

    bus = InMemoryBus()
    server = DriverServer(bus, RealTimeHand(), name="fake").start()
    stop = ServiceStop()
    node = HandIONode(bus, build_config(overrides=["control.rate_hz=20"]), stop).start()
    collector = SearchCollectorNode(bus, build_config(overrides=[f'data_dir="{tmp_path}"', "control.rate_hz=20"]), stop)
    progress: list[Progress] = []
    bus.subscribe("collect/progress", progress.append)
    try:
        assert bus.query("collect", CollectRequest(steps=100_000, seed=1)).ok
        wait_for(lambda: any(p.done >= 120 for p in progress), 20, "rows recorded")
        server.close()  # the driver restarts: a new process, its counter from 0
        server = DriverServer(bus, RealTimeHand(), name="fake").start()
        wait_for(lambda: any(p.finished for p in progress), 15, "the recording to end")
        end = next(p for p in progress if p.finished)
        assert "step went back" in end.error and "driver restarted" in end.error
        assert end.written >= 120
    finally:
        stop.set()
        collector.close()
        node.close()
        server.close()

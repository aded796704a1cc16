"""hand-IO's reflex (the bounded rule at the sensors' rate): what a command's reference arms, how
the gate bounds it - the reflex's own limits, [u_min, u_max] - and that it can never keep the hand
squeezed once the controller goes quiet (under the watchdog it lets go; the last safe command holds)."""

import threading

import numpy as np
import pytest

from grasp_stabilizer.services.hand_io.core import HandIOCore
from grasp_stabilizer.shared.contracts import units
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.contracts.msgs import Command, ControlRequest, DriverInfo
from grasp_stabilizer.shared.contracts.sensing import RawSensors, target_length_m

L0 = [0.12, 0.12, 0.056, 0.013]
N_CELLS = 9


def _info(rate_hz=50.0):
    return DriverInfo(
        driver="sim",
        min_length_m=[0.08, 0.08, 0.02, 0.002],
        max_length_m=[0.22, 0.22, 0.12, 0.06],
        max_tension_n=[120.0] * 4,
        n_loadcells=N_CELLS,
        rate_hz=rate_hz,
        clock="realtime",
        grasp_posture_m=L0,
        step=0,
    )


def _core(**over):
    cfg = build_config(overrides={"control.sensor_rate_hz": 50.0, **over})
    core = HandIOCore(cfg, _info())
    core.on_sensors(np.full(N_CELLS, 10.0), 0)
    core.on_reading(RawSensors(np.array(L0), np.zeros(4), np.full(4, 45.0), np.full(N_CELLS, 10.0), 0.0), 0)
    assert core.control(ControlRequest(op="set_mode", mode="stabilize", controller="optimizer")).ok
    return core


def _command(core, u, step=0, ref_n=90.0, gain=0.1):
    v = core.on_command(Command(step=step, controller="optimizer", u=list(u), reflex_ref_n=ref_n, reflex_gain_mm_per_n=gain))
    assert v.accepted
    core.apply_pending()


def _squeeze_mm(core):
    """The reflex's share of the targets now, mm (the command in effect less the targets' command)."""
    u_eff = units.length_m_to_model(core.target() - np.array(L0))
    return float(np.max(units.length_model_to_mm(core.u_cur - u_eff)))


def test_a_shortfall_squeezes_at_once_within_the_reflex_limits():
    core = _core()
    _command(core, [0.0] * 4)
    # the load cells read 9 x 10 = 90 N: on the reference, no squeeze
    assert core.on_sensors(np.full(N_CELLS, 10.0), 1) is None and core.reflex_mm == 0.0
    # 40 N short: 0.1 mm/N x 40 = 4 mm wanted; the first reading grows at most max_step_mm (1.5)
    rc = core.cfg.hand_io.reflex
    assert core.on_sensors(np.full(N_CELLS, 50.0 / N_CELLS), 2) == pytest.approx(40.0)
    assert core.reflex_mm == pytest.approx(rc.max_step_mm)
    assert _squeeze_mm(core) == pytest.approx(rc.max_step_mm)
    for r in range(3, 8):  # it keeps growing a step a reading, to max_mm (3 mm) - never to the 4 mm asked
        core.on_sensors(np.full(N_CELLS, 50.0 / N_CELLS), r)
    assert core.reflex_mm == pytest.approx(rc.max_mm)
    # the shortfall gone, it lets go at decay_per_s (per reading at 50 Hz)
    core.on_sensors(np.full(N_CELLS, 10.0), 8)
    assert core.reflex_mm == pytest.approx(rc.max_mm * rc.decay_per_s ** (1 / 50))


def test_the_gain_a_command_asks_for_is_clamped_by_the_gate():
    core = _core(**{"hand_io.reflex.max_gain_mm_per_n": 0.01, "hand_io.reflex.max_step_mm": 10.0})
    _command(core, [0.0] * 4, gain=5.0)  # asks 5 mm/N: the gate allows 0.01
    core.on_sensors(np.full(N_CELLS, 50.0 / N_CELLS), 1)
    assert core.reflex_mm == pytest.approx(0.4)  # 0.01 x 40 N


def test_the_squeezed_command_stays_inside_u_min():
    core = _core()
    lim = core.cfg.limits
    _command(core, [lim.u_min + 0.1] * 4)  # 1 mm from the tightest the gate allows
    for r in range(1, 6):
        core.on_sensors(np.zeros(N_CELLS), r)
    assert core.reflex_mm == pytest.approx(core.cfg.hand_io.reflex.max_mm)
    u_eff = units.length_m_to_model(core.target() - np.array(L0))
    assert np.all(u_eff >= lim.u_min - 1e-9)
    assert u_eff == pytest.approx([lim.u_min] * 4)  # clamped: 1 mm of squeeze, not 3
    assert np.allclose(core.target(), target_length_m(np.full(4, lim.u_min), np.array(L0)))


def test_the_reflex_is_rate_limited_beside_the_command_rate_limit():
    """A command that jumps is rate-limited as always; the reflex comes on top at its own limit."""
    core = _core()
    du = core.cfg.hand_io.max_du_per_step
    _command(core, [2.0] * 4)  # (loosening: the squeeze on top has room below it)
    assert core.u_cur == pytest.approx([du] * 4)
    core.on_sensors(np.zeros(N_CELLS), 1)
    assert _squeeze_mm(core) == pytest.approx(core.cfg.hand_io.reflex.max_step_mm)


def test_no_reference_no_reflex_and_none_in_hold():
    core = _core()
    _command(core, [0.0] * 4, ref_n=None)
    core.on_sensors(np.zeros(N_CELLS), 1)
    assert core.reflex_mm == 0.0
    core.on_reading(RawSensors(np.array(L0), np.zeros(4), np.full(4, 45.0), np.zeros(N_CELLS), 0.2), 1)
    _command(core, [0.0] * 4, step=1)
    core.control(ControlRequest(op="set_mode", mode="hold"))
    core.on_sensors(np.zeros(N_CELLS), 2)
    assert core.reflex_mm == 0.0
    # a command for a step already answered never moves the hand again (real time applies on arrival)
    assert core.on_command(Command(step=1, controller="optimizer", u=[0.3] * 4)).reason == "hold_mode"
    core.control(ControlRequest(op="set_mode", mode="stabilize", controller="optimizer"))
    _command(core, [0.1] * 4, step=1)
    v = core.on_command(Command(step=1, controller="optimizer", u=[0.5] * 4))
    assert not v.accepted and v.reason == "answered" and core.u_cur == pytest.approx([0.1] * 4)
    v = core.on_command(Command(step=0, controller="optimizer", u=[0.5] * 4))  # a late one for the step before
    assert not v.accepted and core.u_cur == pytest.approx([0.1] * 4)


def test_a_switch_to_hold_keeps_what_the_hand_has():
    core = _core()
    _command(core, [0.0] * 4)
    for r in range(1, 4):
        core.on_sensors(np.zeros(N_CELLS), r)
    before = core.target().copy()
    core.control(ControlRequest(op="set_mode", mode="hold"))
    assert core.reflex_mm == 0.0 and np.allclose(core.target(), before)  # the squeeze became the held command


def test_under_the_watchdog_the_reflex_lets_go_and_the_last_safe_command_holds():
    """The controller goes quiet while the load cells still read short: after watchdog_periods the
    gate holds the controller's last command, the reflex takes no new squeeze whatever the load
    cells read, and the squeeze there lets go at its own rate (not at once: a sudden loosening as
    the controller fails could drop the tool) until the hand holds the last safe command."""
    core = _core()
    u_last = [-0.2] * 4
    _command(core, u_last)
    safe = target_length_m(np.array(u_last), np.array(L0))
    k = core.cfg.control.readings_per_step
    reading, step = 0, 0
    events = []
    for _ in range(core.cfg.hand_io.watchdog_periods + 2):  # control steps without a command
        for _ in range(k):
            reading += 1
            core.on_sensors(np.zeros(N_CELLS), reading)
        step += 1
        core.on_reading(RawSensors(np.array(L0), np.zeros(4), np.full(4, 45.0), np.zeros(N_CELLS), step * 0.2), step)
        _, ev = core.advance(step - 1)
        events.append(ev)
    assert "watchdog" in events and core.watchdog_active
    # it lets go at its own rate from the moment the watchdog held - never at once, never again up
    was = core.reflex_mm
    assert 0 < was <= core.cfg.hand_io.reflex.max_mm
    for _ in range(15 * 50):  # 15 s at 50 Hz, still short, still quiet
        reading += 1
        assert core.on_sensors(np.zeros(N_CELLS), reading) is None  # no squeeze comes back
        assert core.reflex_mm <= was + 1e-12
        was = core.reflex_mm
    assert core.reflex_mm < 0.01 and np.allclose(core.target(), safe, atol=1e-5)  # (0.59 per s: 3 mm -> 1 um)


# --- the same through hand-IO's loop, the sensors at 10 x the control rate --------------------------
class _FakeHand:
    """What both fake hands share: the limits of a 4-tendon hand at 50 Hz and its grasp posture."""

    def limits(self):
        from grasp_stabilizer.shared.hand.driver import DriverLimits

        return DriverLimits(np.array(L0) - 0.01, np.array(L0) + 0.03, np.full(4, 100.0), N_CELLS, 50.0)

    def grasp_posture_m(self):
        return np.array(L0)


class ShortHand(_FakeHand):
    """Lockstep at 50 Hz: every reading's load cells read 9 x ``cell_n``; ``write`` advances a reading."""

    clock = "lockstep"

    def __init__(self):
        self.t, self.last, self.cell_n = 0.0, np.array(L0), 10.0
        self.writes: list[np.ndarray] = []

    def connect(self):
        return self.limits()

    def read(self, timeout_s=None):
        return RawSensors(self.last, np.zeros(4), np.full(4, 40.0), np.full(N_CELLS, self.cell_n), self.t)

    def write(self, target):
        self.writes.append(np.asarray(target))
        self.last, self.t = np.asarray(target), self.t + 0.02
        return target

    def close(self):
        pass


def test_hand_io_runs_the_reflex_between_control_steps_and_publishes_each_squeeze():
    from grasp_stabilizer.services.hand_io.node import HandIONode
    from grasp_stabilizer.shared.contracts.msgs import HandState, ReflexRecord
    from grasp_stabilizer.shared.hand.bridge import DriverServer
    from grasp_stabilizer.shared.runtime.bus import InMemoryBus, wait_for
    from grasp_stabilizer.shared.runtime.service import ServiceStop

    bus = InMemoryBus()
    hand = ShortHand()
    server = DriverServer(bus, hand, name="short", readings_per_step=10).start()
    stop = ServiceStop()
    cfg = build_config(overrides={"control.sensor_rate_hz": 50.0})
    states: list[HandState] = []
    records: list[ReflexRecord] = []
    bus.subscribe("hand/reflex", records.append)

    def answer(st: HandState) -> None:
        if st.mode == "stabilize":
            states.append(st)
            cmd = Command(step=st.step, controller="optimizer", u=[0.0] * 4, reflex_ref_n=90.0, reflex_gain_mm_per_n=0.1)
            threading.Thread(target=bus.publish, args=("hand/command", cmd)).start()

    bus.subscribe("hand/state", answer)
    node = HandIONode(bus, cfg, stop).start()
    try:
        bus.query("hand/control", ControlRequest(op="set_mode", mode="stabilize", controller="optimizer"))
        wait_for(lambda: len(states) >= 3, 10, "states")
        assert not records  # on the reference: no squeeze
        # the states are one per 10 readings, their steps the readings' / 10
        assert all((st.step if st.reading is None else st.reading) == 10 * st.step for st in states)
        n_writes = len(hand.writes)
        hand.cell_n = 5.0  # 45 N short of 90
        wait_for(lambda: len(states) >= 6, 10, "states after the loss")
        assert records and records[0].source == "hand_io" and records[0].shortfall_n == pytest.approx(45.0)
        assert max(r.reflex_mm for r in records) == pytest.approx(cfg.hand_io.reflex.max_mm)
        # between control steps the targets carried the squeeze, growing at most max_step_mm a reading
        squeeze = [float(np.max(1e3 * (np.array(L0) - w))) for w in hand.writes[n_writes:]]
        assert max(squeeze) == pytest.approx(cfg.hand_io.reflex.max_mm, abs=1e-6)
        assert max(np.diff([0.0, *squeeze])) <= cfg.hand_io.reflex.max_step_mm + 1e-6
        assert any(st.reflex_mm > 0 for st in states)
    finally:
        stop.set()
        node.close()
        server.close()


class TickingHand(_FakeHand):
    """Real time at 50 Hz: ``read`` returns once per 20 ms tick; ``write`` swaps the held target at
    once (``concurrent_write``), noting how many readings had gone out by then."""

    clock = "realtime"
    concurrent_write = True

    def __init__(self):
        self.cv = threading.Condition()
        self.ticks, self.handed, self.cell_n = 0, 0, 10.0
        self.writes: list[tuple[int, np.ndarray]] = []
        self.stop = threading.Event()
        self.target = np.array(L0)
        self.thread = threading.Thread(target=self._tick, daemon=True)

    def connect(self):
        if not self.thread.is_alive():
            self.thread.start()
        return self.limits()

    def _tick(self):
        while not self.stop.wait(0.02):
            with self.cv:
                self.ticks += 1
                self.cv.notify_all()

    def read(self, timeout_s=None):
        with self.cv:
            seen = self.ticks
            if not self.cv.wait_for(lambda: self.ticks > seen, timeout=timeout_s):
                raise TimeoutError("no tick")
            self.handed += 1
            return RawSensors(self.target, np.zeros(4), np.full(4, 40.0), np.full(N_CELLS, self.cell_n), self.ticks * 0.02)

    def write(self, target):
        with self.cv:
            self.writes.append((self.handed, np.asarray(target)))
            self.target = np.asarray(target)
        return target

    def close(self):
        self.stop.set()


def test_in_real_time_the_reflex_acts_between_control_steps_and_an_answered_step_is_refused():
    """The sensors at 10 x the control rate on the machine's clock: states go out every 10th
    reading; a loss of load is answered at the reading that shows it - targets written between
    control steps, not at the next one - and a second command for a step moves nothing."""
    from grasp_stabilizer.services.hand_io.node import HandIONode
    from grasp_stabilizer.shared.contracts.msgs import HandState, ReflexRecord
    from grasp_stabilizer.shared.hand.bridge import DriverServer
    from grasp_stabilizer.shared.runtime.bus import InMemoryBus, wait_for
    from grasp_stabilizer.shared.runtime.service import ServiceStop

    bus = InMemoryBus()
    hand = TickingHand()
    server = DriverServer(bus, hand, name="tick", readings_per_step=10).start()
    stop = ServiceStop()
    cfg = build_config(overrides={"control.sensor_rate_hz": 50.0})
    states: list[HandState] = []
    records: list[ReflexRecord] = []
    bus.subscribe("hand/reflex", records.append)

    def answer(st: HandState) -> None:
        if st.mode == "stabilize":
            states.append(st)
            cmds = [
                Command(step=st.step, controller="optimizer", u=[u] * 4, reflex_ref_n=90.0, reflex_gain_mm_per_n=0.1)
                for u in (0.0, 0.4)  # in this order: the second, for the same step, must be refused
            ]
            threading.Thread(target=lambda: [bus.publish("hand/command", c) for c in cmds]).start()

    bus.subscribe("hand/state", answer)
    node = HandIONode(bus, cfg, stop).start()
    try:
        bus.query("hand/control", ControlRequest(op="set_mode", mode="stabilize", controller="optimizer"))
        wait_for(lambda: len(states) >= 3, 10, "states")
        assert all(st.reading is None or st.reading == 10 * st.step for st in states)
        with hand.cv:
            hand.cell_n = 5.0  # 45 N short of 90, from the next reading on
            lost_at = hand.handed
        wait_for(lambda: records and any(r.source == "hand_io" for r in records), 10, "a squeeze")
        first = next(r for r in records if r.source == "hand_io")
        assert first.reading <= lost_at + 2  # at the reading that shows it (or the one after: the lock's race)
        with hand.cv:
            squeezed = [(n, w) for n, w in hand.writes if n > lost_at and np.max(np.array(L0) - w) > 1e-6]
        assert squeezed and squeezed[0][0] % 10 != 0  # between control steps
        st = bus.query("hand/control", ControlRequest(op="status"))
        assert st.counters.get("refused:answered", 0) >= 1
        # no target ever carried the refused command's u = 0.4 (4 mm looser than the grasp)
        assert all(np.max(w - np.array(L0)) < 1e-6 for _, w in hand.writes)
    finally:
        stop.set()
        node.close()
        server.close()
        hand.close()

"""hand-IO on the bus: reads the driver, publishes HandState, gates commands. The gate's logic is in
:mod:`grasp_stabilizer.services.hand_io.core`; this node adds what the link needs to be trusted:

* a reading that is misshapen, non-finite or out of order is refused, counted by reason
  (``reading:<reason>``), reported once per kind, and the loop goes on with the next good one;
* a driver restart (its step counter going back, a new grasp episode, or its liveliness token
  coming back) is detected: its ``DriverInfo`` is read again and checked, and control resumes;
* a driver that goes silent for ``hand_io.driver_timeout_periods`` (or whose token goes) is an
  event, a log line and ``driver_present=false`` in the status; hand-IO holds and waits for it;
* an exception in the loop is counted and the loop goes on; if it keeps failing, the process
  exits non-zero (its token goes, a supervisor restarts it) - it never looks alive while it does
  not control.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from typing import Any, Callable

import numpy as np

from grasp_stabilizer.services.hand_io.core import DriverMismatch, HandIOCore, check_info, check_reading
from grasp_stabilizer.services.hand_io.link import BusHandDriver
from grasp_stabilizer.shared.contracts.config import Config
from grasp_stabilizer.shared.contracts.msgs import (
    Command,
    ControlReply,
    ControlRequest,
    HandEvent,
    HandState,
    RawSensorsMsg,
    ReflexRecord,
)
from grasp_stabilizer.shared.contracts.wire import to_raw
from grasp_stabilizer.shared.monitor import FLUSH_EVERY_STEPS, Monitor, blueprint, log_hand_state
from grasp_stabilizer.shared.runtime.bus import BusError, ZenohBus
from grasp_stabilizer.shared.runtime.service import WorkerNode

log = logging.getLogger("grasp.hand_io")
LATENCY_WINDOW = 10_000
#: Consecutive loop failures after which the process gives up and exits non-zero.
MAX_LOOP_ERRORS = 20
#: While a driver is refused (or its readings are misshapen), its info is asked again at most this often, s.
INFO_RETRY_S = 0.25


class HandIONode(WorkerNode):
    """hand-IO's wiring: the link, the gate, the control queryable, the loop thread."""

    worker_name = "hand-io-loop"

    def __init__(self, bus: ZenohBus, cfg: Config, stop: threading.Event):
        self.bus, self.cfg, self.stop = bus, cfg, stop
        self.mon = Monitor(cfg.monitor, "hand_io")
        if self.mon.rec is not None:
            self.mon.submit(lambda rr, rec: rec.send_blueprint(blueprint()), sticky=True)
        self.driver = BusHandDriver(bus, cfg.hand_io.connect_timeout_s)
        info = self.driver.connect()
        try:
            check_info(cfg, info)
        except DriverMismatch as err:  # at start a driver that does not fit is an error: the service exits, naming the field
            raise BusError(f"the driver does not fit the configured hand: {err}") from None
        self.core = HandIOCore(cfg, info)
        self.cv = threading.Condition()
        self.reported: set[str] = set()
        self.lockstep = info.clock == "lockstep"
        self.period_s = 1.0 / cfg.control.rate_hz
        # the sensors may read faster than the control rate: every k-th reading is a control step's
        # (step = reading // k), the others feed the reflex and the step's load-cell average
        self.k = cfg.control.readings_per_step
        self._cells: dict[int, np.ndarray] = {}  # the load cells of the readings since the last control step's, by reading
        self._deadline_at: dict[int, float] = {}  # control step -> when the first reading its command drives arrived (wall)
        self._applied_at: dict[int, float] = {}  # control step -> when its command took effect (wall)
        self._held_next = False  # lockstep: the period now running was taken at a held command
        silence = cfg.hand_io.driver_timeout_periods * self.period_s
        self.silence_s = max(silence, 2.5) if self.lockstep else silence
        self.link_counters: Counter[str] = Counter()  # since start: never cleared by set_mode
        self.driver_present = True
        self.driver_error = ""
        self.next_info_at = 0.0
        self.bad_in_a_row = 0  # misshapen readings in a row
        self.needs_info = False  # re-read (and check) the driver's info before the next reading counts
        self.token_lost = False
        self.lost_at: float | None = None
        self.published: dict[int, float] = {}  # step -> when its state went out (perf_counter)
        # the latency figures are over the last LATENCY_WINDOW commands since the last set_mode:
        # bounded, so that a robot running for days does not grow a list without end
        self.latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self.loop_errors = 0
        bus.on_drop(lambda name, reason, detail: self.once(f"decode:{reason}", f"{name}: {detail}"))
        self.driver.on_new = self.wake
        bus.subscribe("hand/command", self.on_command)
        bus.queryable("hand/control", self.on_control)
        bus.watch_alive(self.on_token)

    # --- reporting ---------------------------------------------------------------------------------
    def event(self, kind: str, detail: str = "") -> None:
        self.bus.publish("hand/events", HandEvent(step=max(self.core.step, 0), kind=kind, detail=detail))
        self.mon.text("events", f"hand_io {kind}: {detail}", level="WARN", step=max(self.core.step, 0))

    def once(self, kind: str, detail: str) -> None:
        """Log and publish the first of each kind; the rest are only counted."""
        if kind not in self.reported:
            self.reported.add(kind)
            log.warning("%s: %s (further ones are counted, not logged)", kind, detail)
            self.event(kind, detail)

    def counters(self) -> dict[str, int]:
        return {**self.core.counters, **self.link_counters, **self.bus.counters()}

    def reply(self, reply: ControlReply) -> ControlReply:
        """A control reply with everything the status has to say: counters, latency, the driver."""
        extra: dict[str, Any] = {
            "counters": self.counters(),
            "driver_present": self.driver_present,
            "driver": self.core.info.driver,
            "driver_error": self.driver_error,
        }
        if self.latencies:
            arr = np.array(self.latencies)
            extra.update(
                latency_median_ms=float(np.median(arr)), latency_p99_ms=float(np.percentile(arr, 99)), latency_samples=len(arr)
            )
        return reply.model_copy(update=extra)

    # --- bus callbacks (zenoh's threads: short) -----------------------------------------------------
    def wake(self) -> None:
        with self.cv:
            self.cv.notify_all()

    def on_token(self, service: str, up: bool) -> None:
        if service != "driver":
            return
        with self.cv:
            if not up:
                self.token_lost = True
                self._lost("its liveliness token alive/driver went away")
            elif self.token_lost:
                self.token_lost = False
                self.needs_info = True  # a driver came (back): what it is must be read again
            self.cv.notify_all()

    def on_command(self, cmd: Command) -> None:
        t = time.perf_counter()
        rec = None
        with self.cv:
            core = self.core
            verdict = core.on_command(cmd)
            if verdict.accepted and cmd.step in self.published:
                self.latencies.append((t - self.published[cmd.step]) * 1e3)
            if verdict.accepted and not self.lockstep and self.driver_present:
                # real time: the hand holds the latest target, so a command acts from its next tick -
                # written now, not at the next reading (that would add a period of dead time)
                rec = self._apply_now(cmd.step)
                self.driver.write(core.target())
            self.cv.notify_all()
        if rec is not None:
            self.bus.publish("hand/reflex", rec)
        if not verdict.accepted:
            self.once(f"refused:{verdict.reason}", f"command from {cmd.controller!r} for step {cmd.step}")

    def _apply_now(self, step: int) -> ReflexRecord | None:
        """The pending command (answering ``step``) takes effect now, timed (called under ``cv``);
        the record to publish where the controller's reflex squeeze rose with it."""
        rose = self.core.apply_pending()
        self._applied_at[step] = time.time()
        self._applied_at.pop(step - 50, None)
        return None if rose is None else self._reflex_record(rose, "controller")

    def _reflex_record(self, mm: float, source: str, shortfall_n: float | None = None) -> ReflexRecord:
        core = self.core
        return ReflexRecord(
            step=max(core.step, 0),
            reading=max(core.reading, 0),
            at_s=time.time(),
            reflex_mm=mm,
            source=source,  # type: ignore[arg-type]
            shortfall_n=shortfall_n,
        )

    def on_control(self, req: ControlRequest) -> ControlReply:
        core, cv = self.core, self.cv
        with cv:
            if req.op == "set_mode":
                self._held_next = False
                self.latencies.clear()
                core.counters.clear()
                self.mon.text("events", f"mode {req.mode} ({req.controller or 'no controller'})", step=max(core.step, 0))
            reply = self.reply(core.control(req))
            cv.notify_all()
            if req.op == "capture_keep" and reply.ok:
                # the loop averages the next readings; answer once s_keep is captured
                if not cv.wait_for(
                    lambda: not core.capturing or self.stop.is_set(), timeout=req.keep_s * 4 + 5 * self.period_s + 5
                ):
                    why = f" ({self.driver_error})" if self.driver_error else ""
                    return self.reply(core.reply(False, f"capture of s_keep timed out: is the hand publishing?{why}"))
                reply = self.reply(core.reply(True))
        return reply

    # --- the driver's health -----------------------------------------------------------------------
    def _lost(self, why: str) -> None:
        """The driver is gone (called under ``cv``): hold - nothing is written - and wait for it."""
        if not self.driver_present and self.driver_error.startswith("driver lost"):
            return
        self.driver_present = False
        self.driver_error = f"driver lost: {why}"
        self.lost_at = time.monotonic()
        self.needs_info = True
        self.link_counters["driver:lost"] += 1
        log.warning("driver lost: %s; holding, waiting for it to come back", why)
        self.event("driver_lost", f"{why}; holding, waiting for it to come back")

    def _rebind(self, why: str, announce: bool = True) -> bool:
        """Read the driver's info again and bind to it if it fits; False (hold, reported) if not."""
        self.next_info_at = time.monotonic() + INFO_RETRY_S  # while refused, ask again at most this often
        try:
            info = self.driver.read_info()
            check_info(self.cfg, info)
        except DriverMismatch as err:
            with self.cv:
                self.link_counters["driver:refused"] += 1
                first = self.driver_error != str(err)
                self.driver_present, self.driver_error, self.needs_info = False, str(err), True
            if first:
                log.error("driver refused: %s; holding", err)
                self.event("driver_refused", str(err))
            return False
        except BusError as err:
            with self.cv:
                self.driver_present, self.driver_error, self.needs_info = False, f"driver info unreadable: {err}", True
            return False
        with self.cv:
            self.core.set_driver(info)
            self._cells, self._held_next = {}, False  # a new grasp's first step averages its own readings only
            self.lockstep = info.clock == "lockstep"
            self.driver.accepted = None
            self.driver_present, self.driver_error, self.needs_info = True, "", False
            self.lost_at = None
        if not announce:
            return True
        self.link_counters[f"driver:{why}"] += 1
        log.info("driver %s: %s (%s), control resumes", why, info.driver, "info read again")
        self.event(f"driver_{why}", f"driver {info.driver!r}: info read again, control resumes")
        return True

    def _refuse_reading(self, reason: str, msg: RawSensorsMsg, detail: str) -> None:
        self.link_counters[f"reading:{reason}"] += 1
        self.once(f"reading:{reason}", f"reading of step {msg.step}: {detail}")

    # --- the loop ----------------------------------------------------------------------------------
    def run(self) -> None:
        try:
            while not self.stop.is_set():
                try:
                    self.step_once()
                    self.loop_errors = 0
                except Exception as err:  # never a silent dead loop: count, report, go on - or exit
                    self.loop_errors += 1
                    self.link_counters["loop_error"] += 1
                    if self.loop_errors == 1:
                        log.exception("hand-IO loop failed; going on with the next reading")
                    self.once("loop_error", f"{type(err).__name__}: {err}")
                    if self.loop_errors >= MAX_LOOP_ERRORS:
                        raise
                    self.stop.wait(self.period_s)
        except BaseException as err:
            fail = getattr(self.stop, "fail", None)
            if fail is not None:
                fail(f"hand-IO loop died: {type(err).__name__}: {err}")
            else:
                self.stop.set()

    def step_once(self) -> None:
        """One reading through the gate: check it, publish the state, wait for and apply the command."""
        cv, driver, cfg = self.cv, self.driver, self.cfg
        try:
            msg = driver.read_msg(timeout_s=min(1.0, self.silence_s / 2))
        except TimeoutError:
            if driver.silent_for_s() > self.silence_s:
                with cv:
                    self._lost(
                        f"no reading for {driver.silent_for_s():.1f} s "
                        f"({cfg.hand_io.driver_timeout_periods} periods: hand_io.driver_timeout_periods)"
                    )
            return
        acc = driver.accepted
        if self.needs_info or not self.driver_present:
            if time.monotonic() < self.next_info_at or not self._rebind("back" if self.lost_at is not None else "restart"):
                return
            acc = None
        elif acc is not None and msg.episode > acc[0]:
            # a new grasp episode (a re-grasp): the feedforward posture may have changed
            if not self._rebind("regrasp", announce=False):
                return
            acc = None
        elif acc is not None and (msg.episode < acc[0] or msg.step < acc[1]):
            # checked before the reading's shape: a restarted driver may have come back different
            if not self._restarted():
                what = (
                    f"step {msg.step} after step {acc[1]}" if msg.episode == acc[0] else f"episode {msg.episode} after {acc[0]}"
                )
                self._refuse_reading("step_backwards" if msg.episode == acc[0] else "old_episode", msg, what)
                return
        reason = check_reading(cfg, msg)
        if reason is not None:
            self._refuse_reading(
                reason,
                msg,
                f"{len(msg.muscle_tension_n)} tensions, {len(msg.loadcell_n)} load cells; "
                f"the configured hand has {cfg.hand.n_muscles} and {cfg.hand.n_loadcells}",
            )
            self.bad_in_a_row += 1
            if self.bad_in_a_row >= 3 and time.monotonic() >= self.next_info_at:
                # not one stray reading: has the driver changed under us? (then it is refused, naming the field)
                self.next_info_at = time.monotonic() + INFO_RETRY_S
                try:
                    check_info(cfg, driver.read_info())
                except DriverMismatch:
                    self._rebind("restart")  # refuses it, and says why
                except BusError:
                    pass
            return
        self.bad_in_a_row = 0
        self._publish_and_apply(msg)

    def _restarted(self) -> bool:
        """A step (or episode) that went back: a restarted driver if its own info says its counter
        is back there too (then bound again), else a stray old reading (refused)."""
        acc = self.driver.accepted
        try:
            info = self.driver.read_info()
        except BusError:
            return False
        if acc is not None and info.step < acc[1]:
            return self._rebind("restart")
        return False

    def _publish_and_apply(self, msg: RawSensorsMsg) -> None:
        """One reading: the reflex sees it; a control step's reading (every k-th) becomes the state
        the controllers answer - in lockstep the hand then waits for that answer - and the target
        goes out."""
        records = self._sense(msg)
        if msg.step % self.k:
            for rec in records:
                self.bus.publish("hand/reflex", rec)
            with self.cv:  # (under the lock: a command that arrives meanwhile is never overwritten by an older target)
                if self.driver_present and not self.stop.is_set():
                    self.driver.write(self.core.target())  # lockstep: on to the next reading; real time: the reflex's squeeze
            return
        step = msg.step // self.k
        state, ev = self._state_of(msg, step)
        self.bus.publish("hand/state", state)
        for rec in records:
            self.bus.publish("hand/reflex", rec)
        self.log_state(state)
        if self.lockstep:
            self._answer_lockstep(step)
            return
        if ev:
            self._watchdog(ev)
        with self.cv:
            if self.driver_present and not self.stop.is_set():
                self.driver.write(self.core.target())
        if self.mon.enabled and step % FLUSH_EVERY_STEPS == 0:
            self.mon.flush_rows()

    def _sense(self, msg: RawSensorsMsg) -> list[ReflexRecord]:
        """Every reading: accepted, timed (the first reading a step's command drives), shown to the
        reflex; a reading between control steps is kept for the step's load-cell average."""
        core, k = self.core, self.k
        with self.cv:
            if msg.step % k:
                self.driver.accept(msg)  # (a control step's reading once it became a state: its repeat is tried again)
            if (msg.step - 1) % k == 0:
                self._deadline_at[(msg.step - 1) // k] = time.time()
                self._deadline_at.pop((msg.step - 1) // k - 50, None)
            cells = np.asarray(msg.loadcell_n, dtype=np.float64)
            rose = core.on_sensors(cells, msg.step)
            self._cells[msg.step] = cells
        return [] if rose is None else [self._reflex_record(core.reflex_mm, "hand_io", rose)]

    def _state_of(self, msg: RawSensorsMsg, step: int) -> tuple[HandState, str | None]:
        """A control step's state: its load cells the mean over its readings (each the mean over its
        own period), stamped; in real time the command for the step before is settled first - in
        time, late (held: it came after the first reading it should have driven) or missed."""
        core, cv = self.core, self.cv
        if self.k > 1 and len(self._cells) > 1:
            mine = [c for r, c in self._cells.items() if step * self.k - self.k < r <= step * self.k]  # this step's readings
            msg = msg.model_copy(update={"loadcell_n": np.mean(mine, axis=0).tolist()})
        self._cells = {}
        ev = None
        with cv:
            held, age = self._held_next, None
            if not self.lockstep:
                due = step - 1
                missed = core.counters["missed"]
                _, ev = core.advance(due)
                applied, deadline = self._applied_at.pop(due, None), self._deadline_at.get(due)
                late = core.awaits_command(due) and applied is not None and deadline is not None and applied > deadline
                held = core.counters["missed"] > missed or late
                if core.counters["missed"] > missed:
                    self._log_miss(due, step)
                if applied is not None and core.applied_made_s is not None:
                    age = (applied - core.applied_made_s) * 1e3
            elif core.applied_made_s is not None and core.applied_step == step - 1 and step - 1 in self._applied_at:
                age = (self._applied_at[step - 1] - core.applied_made_s) * 1e3
            state = core.on_reading(to_raw(msg), step, msg.episode).model_copy(
                update={"sent_s": time.time(), "held": held, "cmd_age_ms": age}
            )
            # accepted only once it became a state: if that failed, its repeat (lockstep) is tried again
            self.driver.accept(msg)
            cv.notify_all()
            self.published[step] = time.perf_counter()
            self.published.pop(step - 50, None)
        return state, ev

    def _answer_lockstep(self, step: int) -> None:
        """Lockstep: the hand advances only for a reason - a command from the active controller (or
        its timeout, a miss), an s_keep capture, or a switch out of hold (one step at the held
        command, so that the controller sees a state in its mode). In hold, simulated time stands
        still: a trial's course never depends on wall time."""
        core, cv, driver = self.core, self.cv, self.driver
        with cv:
            if core.mode == "hold" and not core.capturing:
                # a reading that arrives unasked (a re-grasp) is published at once, so a
                # capture of s_keep requested after it always starts after it
                while not (core.capturing or core.mode != "hold" or driver.has_new() or self.stop.is_set()):
                    cv.wait(timeout=0.5)
                if driver.has_new() and not core.capturing and core.mode == "hold":
                    return
            elif core.awaits_command(step):
                # not for a state stamped in another mode (set_mode landed after it went out):
                # no one answers it, so that step is taken at the held command at once
                cv.wait_for(
                    lambda: (
                        core.has_command()
                        or not core.awaits_command(step)  # a switch meanwhile (hold, or another controller)
                        or self.stop.is_set()
                        or not self.driver_present
                    ),
                    timeout=self.cfg.hand_io.lockstep_timeout_s,
                )
        rec = None
        with cv:
            if not self.driver_present:
                return  # gone while we waited: nothing to write to
            if self.stop.is_set() and not core.has_command():
                return  # stopping: the hand keeps what it holds; a miss written on the way out is no command
            missed = core.counters["missed"]
            if core.has_command():
                rec = self._apply_now(step)
            target, ev = core.advance(step)
            self._held_next = core.counters["missed"] > missed
            if self._held_next:
                self._log_miss(step, step)
        if rec is not None:
            self.bus.publish("hand/reflex", rec)
        if ev:
            self._watchdog(ev)
        driver.write(target)
        if self.mon.enabled and step % FLUSH_EVERY_STEPS == 0:
            self.mon.flush_rows()  # now: the command is out, the next state is a period away

    def _log_miss(self, due: int, step: int) -> None:
        t_pub = self.published.get(due)
        log.info(
            "deadline miss: no command for step %d by step %d (its state went out %.1f ms ago)",
            due,
            step,
            (time.perf_counter() - t_pub) * 1e3 if t_pub is not None else float("nan"),
        )

    def _watchdog(self, ev: str) -> None:
        log.warning("watchdog: no valid command for %d periods; holding the last safe command", self.cfg.hand_io.watchdog_periods)
        self.event(ev, f"no valid command from {self.core.controller!r}; holding the last safe command")

    def close(self) -> None:
        """Stop the loop at once: the stop wakes a wait for a lockstep command (which may last
        ``hand_io.lockstep_timeout_s``, longer than the join), so the loop never outlives close()."""
        self.stop.set()
        with self.cv:
            self.cv.notify_all()
        super().close()

    def log_state(self, st: HandState) -> None:
        log_hand_state(self.mon, st, self.cfg.hand.n_muscles, self.cfg.stabilizer.c_loss, self.core.counters.get("missed", 0))


def start(bus: ZenohBus, cfg: Config, stop: threading.Event) -> Callable[[], None]:
    return HandIONode(bus, cfg, stop).start().close


def main(argv: list[str] | None = None) -> None:
    from grasp_stabilizer.shared.runtime.service import parse_config, run_service

    cfg = parse_config(argv, "hand-IO: the one gate to the hand")
    run_service("hand_io", start, cfg, realtime_priority=cfg.control.realtime_priority)

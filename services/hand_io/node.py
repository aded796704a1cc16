"""hand-IO on the bus: reads the driver, publishes HandState, gates commands. ~Thin: the logic is
in :mod:`services.hand_io.core`."""

from __future__ import annotations

import logging
from collections import deque
import threading
import time
from typing import Any, Callable

import numpy as np

from shared.bus import ZenohBus
from shared.config import Config
from shared.losses import l_eval
from shared.monitor import Monitor, blueprint
from shared.msgs import Command, ControlRequest, ControlReply, HandEvent
from services.hand_io.core import HandIOCore
from services.hand_io.link import BusHandDriver, to_raw

log = logging.getLogger("grasp.hand_io")
LATENCY_WINDOW = 10_000


def start(bus: ZenohBus, cfg: Config, stop: threading.Event) -> Callable[[], None]:
    mon = Monitor(cfg.monitor, "hand_io")
    if mon.rec is not None:
        mon.submit(lambda rr, rec: rec.send_blueprint(blueprint()))
    driver = BusHandDriver(bus, cfg.hand_io.connect_timeout_s)
    driver.connect()
    assert driver.info is not None
    core = HandIOCore(cfg, driver.info)
    cv = threading.Condition()
    reported: set[str] = set()
    lockstep = driver.info.clock == "lockstep"
    period = 1.0 / driver.info.rate_hz  # for timeouts only

    def event(kind: str, detail: str = "") -> None:
        bus.publish("hand/events", HandEvent(step=max(core.step, 0), kind=kind, detail=detail))
        mon.text("events", f"hand_io {kind}: {detail}", level="WARN", step=max(core.step, 0))

    def once(kind: str, detail: str) -> None:
        if kind not in reported:
            reported.add(kind)
            log.warning("%s: %s (further ones are counted, not logged)", kind, detail)
            event(kind, detail)

    bus.on_drop(lambda name, reason, detail: once(f"decode:{reason}", f"{name}: {detail}"))

    published: dict[int, float] = {}  # step -> when its state went out (perf_counter)
    # the latency figures are over the last LATENCY_WINDOW commands since the last set_mode:
    # bounded, so that a robot running for days does not grow a list without end
    latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)

    def on_command(cmd: Command) -> None:
        t = time.perf_counter()
        with cv:
            verdict = core.on_command(cmd)
            if verdict.accepted and cmd.step in published:
                latencies.append((t - published[cmd.step]) * 1e3)
            cv.notify_all()
        if not verdict.accepted:
            once(f"refused:{verdict.reason}", f"command from {cmd.controller!r} for step {cmd.step}")

    def with_latency(reply: ControlReply) -> ControlReply:
        if not latencies:
            return reply
        arr = np.array(latencies)
        return reply.model_copy(update={"latency_median_ms": float(np.median(arr)), "latency_p99_ms": float(np.percentile(arr, 99)),
                                        "latency_samples": len(arr)})

    def on_control(req: ControlRequest) -> ControlReply:
        with cv:
            if req.op == "set_mode":
                latencies.clear()
                core.counters.clear()
                mon.text("events", f"mode {req.mode} ({req.controller or 'no controller'})", step=max(core.step, 0))
            reply = with_latency(core.control(req))
            cv.notify_all()
            if req.op == "capture_keep" and reply.ok:
                # the loop averages the next readings; answer once s_keep is captured
                if not cv.wait_for(lambda: not core.capturing or stop.is_set(), timeout=req.keep_s * 4 + 5 * period + 5):
                    return core.reply(False, "capture of s_keep timed out: is the hand publishing?")
                reply = with_latency(core.reply(True))
        return reply

    def log_state(st: Any) -> None:
        if not mon.enabled:
            return
        n = cfg.hand.n_muscles
        k, t = st.step, st.hand_time_s
        mon.row("hand/F", k, t, st.s[:n])
        mon.row("hand/C", k, t, st.s[n:])
        mon.row("hand/l", k, t, st.i[:n])
        mon.row("hand/l_dot", k, t, st.i[n:])
        mon.row("command/u", k, t, st.u_applied)
        mon.row("timing/deadline_misses", k, t, core.counters.get("missed", 0))
        if st.s_keep is not None:
            mon.row("keep/F", k, t, st.s_keep[:n])
            mon.row("keep/C", k, t, st.s_keep[n:])
            mon.row("loss/L_eval", k, t, l_eval(np.array(st.s), np.array(st.s_keep), cfg.stabilizer.c_loss))

    def wake() -> None:
        with cv:
            cv.notify_all()

    driver.on_new = wake
    bus.subscribe("hand/command", on_command)
    bus.queryable("hand/control", on_control)

    def loop() -> None:
        episode = None
        while not stop.is_set():
            try:
                msg = driver.read_msg(timeout_s=1.0)
            except TimeoutError:
                continue
            if msg.episode != episode:
                info = driver.refresh_info() if episode is not None else driver.info
                assert info is not None
                with cv:
                    core.set_driver(info)
                episode = msg.episode
            with cv:
                state = core.on_reading(to_raw(msg), msg.step, msg.episode)
                cv.notify_all()
                published[msg.step] = time.perf_counter()
                published.pop(msg.step - 50, None)
            bus.publish("hand/state", state)
            log_state(state)
            if lockstep:
                # lockstep: the hand advances only for a reason - a command from the active
                # controller (or its timeout, a miss), an s_keep capture, or a switch out of hold
                # (one step at the held command, so that the controller sees a state in its mode).
                # In hold, simulated time stands still: a trial's course never depends on wall time.
                with cv:
                    if core.mode == "hold" and not core.capturing:
                        # a reading that arrives unasked (a re-grasp) is published at once, so a
                        # capture of s_keep requested after it always starts after it
                        while not (core.capturing or core.mode != "hold" or driver.has_new() or stop.is_set()):
                            cv.wait(timeout=0.5)
                        if driver.has_new() and not core.capturing and core.mode == "hold":
                            continue
                    elif core.mode != "hold":
                        cv.wait_for(lambda: core.has_command() or core.mode == "hold" or stop.is_set(),
                                    timeout=cfg.hand_io.lockstep_timeout_s)
            with cv:
                missed = core.counters["missed"]
                target, ev = core.advance(msg.step if lockstep else msg.step - 1)
                if core.counters["missed"] > missed:
                    log.info("deadline miss: no command for step %d by step %d", msg.step if lockstep else msg.step - 1, msg.step)
            if ev:
                log.warning("watchdog: no valid command for %d periods; holding the last safe command", cfg.hand_io.watchdog_periods)
                event(ev, f"no valid command from {core.controller!r}; holding the last safe command")
            driver.write(target)
            if mon.enabled and msg.step % 25 == 0:
                mon.flush_rows()  # now: the command is out, the next state is a period away

    worker = threading.Thread(target=loop, name="hand-io-loop", daemon=True)
    worker.start()

    def close() -> None:
        stop.set()
        worker.join(timeout=5)
        mon.close()

    return close


def main(argv: list[str] | None = None) -> None:
    from shared.service import parse_config, run_service

    cfg = parse_config(argv, "hand-IO: the one gate to the hand")
    run_service("hand_io", start, cfg)

"""Running a service: config from the command line, one bus, a liveliness token, clean shutdown.

``run_service(name, start)`` opens the bus, calls ``start(bus, cfg, stop)`` (which declares the
node's subscriptions and starts its workers, returning a closer), declares ``alive/<name>``, prints
one clear line when up, and on SIGINT/SIGTERM (or ``stop``) closes the node and the session - a
zenoh session left open would hang the process at exit.
"""

from __future__ import annotations

import argparse
import gc
import logging
import os
import signal
import sys
import threading
import time
from typing import Any, Callable

from grasp_stabilizer.shared.contracts.config import Config, ConfigError, load_config
from grasp_stabilizer.shared.runtime.bus import BusError, ZenohBus, open_bus
from grasp_stabilizer.shared.runtime.realtime import enter_realtime_and_say

log = logging.getLogger(__name__)

StartFn = Callable[[ZenohBus, Config, threading.Event], Callable[[], None]]


class ServiceStop(threading.Event):
    """The stop signal a node gets: ``set()`` for a clean stop, ``fail(reason)`` when the node can
    no longer do its job (a worker thread died): the process then exits non-zero, its liveliness
    token goes, and a supervisor restarts it - never a process that looks alive but does nothing."""

    def __init__(self) -> None:
        super().__init__()
        self.failure: str | None = None

    def fail(self, reason: str) -> None:
        if self.failure is None:
            self.failure = reason
        self.set()


class WorkerNode:
    """A node whose work runs on one worker thread (``run``): ``start()`` starts it, ``close()``
    stops it and closes the node's monitor. Subclasses set ``self.worker_name`` and ``self.mon``."""

    worker_name = "worker"
    stop: threading.Event
    mon: Any

    def run(self) -> None:
        raise NotImplementedError

    def start(self) -> "WorkerNode":
        self.worker = threading.Thread(target=self.run, name=self.worker_name, daemon=True)
        self.worker.start()
        return self

    def close(self) -> None:
        self.stop.set()
        self.worker.join(timeout=5)
        self.mon.close()


class BusProbe:
    """A liveness probe of a service as its peers reach it: every ``period_s`` a second session
    (the same user, the same router) asks one of the service's own queryables through the router,
    and when no reply has come for ``dead_s`` the service fails (:meth:`ServiceStop.fail`: exit 1,
    its supervisor restarts it). Why: after a partition, a router can keep a link to the service
    on which queries go out and nothing comes back - its liveliness token is there, every query
    to it times out, for minutes (found by the chaos run, docs/reliability.md); a fresh process is a
    fresh link. Any decoded reply counts, a refusal too: it proves the path. A query that hangs
    past its own timeout counts as no reply.

    Silence counts only while it says something of the link: not while the probe's own session
    sees no router (``router_seen`` false: the router is away, every service waits for it alike, and
    a restart would only throw away a recording or a training run in progress), and not across a
    time this process did not run (a pause, a stall of the machine: the loop's own wait overran by
    more than a probe's time), after which the quiet time starts again."""

    #: a round of the probe's loop this much longer than it can take while the process runs is a
    #: pause of the process (or a stall of the machine), s
    STALL_SLACK_S = 5.0

    def __init__(
        self,
        name: str,
        request: Any,
        stop: ServiceStop,
        query: Callable[[str, Any, float], Any],
        period_s: float,
        dead_s: float,
        clock: Callable[[], float] = time.monotonic,
        grace_s: float = 5.0,
        router_seen: Callable[[], bool] | None = None,
    ):
        self.name, self.request, self.stop, self._query = name, request, stop, query
        self.period_s, self.dead_s, self.clock, self.grace_s = period_s, dead_s, clock, grace_s
        self.router_seen = router_seen
        self.answered_at = clock()
        self.last_error = ""
        self._pending: threading.Thread | None = None

    def _ask(self) -> None:
        try:
            self._query(self.name, self.request, min(self.period_s, 10.0))
        except Exception as err:  # noqa: BLE001 - any failure is "no answer"; its text goes in the reason
            self.last_error = f"{type(err).__name__}: {err}"
            return
        self.answered_at, self.last_error = self.clock(), ""

    def check(self) -> bool:
        """One probe (or, while the last one hangs, none): its query's timeout is
        ``min(period_s, 10 s)``, and it is waited for that plus ``grace_s``. False once the
        service was failed, or is stopping anyway."""
        if self._pending is None or not self._pending.is_alive():
            self._pending = threading.Thread(target=self._ask, name="bus-probe-query", daemon=True)
            self._pending.start()
            self._pending.join(timeout=min(self.period_s, 10.0) + self.grace_s)
        if self.stop.is_set():  # a clean stop while it waited is not a failure
            return False
        if self.router_seen is not None and not self._router_seen():
            self.answered_at = self.clock()  # the router is away: silence says nothing of the link
            return True
        quiet_s = self.clock() - self.answered_at
        if quiet_s >= self.dead_s:
            why = self.last_error or "the query hung"
            self.stop.fail(
                f"no reply on {self.name} through the router for {quiet_s:.0f} s ({why}): "
                "its link to the router is stale (bus.probe_dead_s)"
            )
            return False
        return True

    def _router_seen(self) -> bool:
        try:
            return bool(self.router_seen())  # type: ignore[misc]
        except Exception:  # noqa: BLE001 - a session being closed: as if away
            return False

    def run(self) -> None:
        # the longest one round of the loop takes while this process runs: its wait, a hung query
        # and its grace, with room for a loaded machine
        round_s = 2 * self.period_s + min(self.period_s, 10.0) + self.grace_s + self.STALL_SLACK_S
        before = time.monotonic()
        while not self.stop.wait(self.period_s):
            now = time.monotonic()
            if now - before > round_s:  # paused or stalled: that time was not the link's silence
                self.answered_at = self.clock()
            before = now
            if not self.check():
                break


def start_probe(
    name: str, cfg: Config, stop: ServiceStop, probe: tuple[str, Any, str] | tuple[str, Any] | None
) -> Callable[[], None]:
    """Start the :class:`BusProbe` of ``probe`` (a key this service serves, a request, and the hand
    it serves it under: default ``bus.hand_id``) where the service reaches its peers through a
    router (client mode) and ``bus.probe_dead_s`` > 0. The probe's session opens on its own
    thread (retried until the stop), so a router that is away delays nothing. Returns its closer."""
    if probe is None or cfg.bus.mode != "client" or cfg.bus.probe_dead_s <= 0:
        return lambda: None
    key, request = probe[0], probe[1]
    hand = probe[2] if len(probe) > 2 else cfg.bus.hand_id
    lock, buses, closed = threading.Lock(), [], threading.Event()

    def run() -> None:
        while not stop.is_set():
            try:
                bus = open_bus(cfg.bus, log_fn=lambda m: log.info("probe: %s", m), stop=stop)
                break
            except BusError as err:  # the router away for bus.open_retry_s: try again, never give up probing
                log.warning("probe: no session yet (%s)", err)
                if stop.wait(cfg.bus.probe_period_s):
                    return
        else:
            return
        with lock:  # a stop while the session opened: close it here, close() has run already
            if closed.is_set():
                bus.close()
                return
            buses.append(bus)
        try:
            ask = bus.query if hand == cfg.bus.hand_id else bus.view(hand).query
            routers = lambda: bool(list(bus.session.info.routers_zid()))  # noqa: E731 - the probe's own session
            BusProbe(key, request, stop, ask, cfg.bus.probe_period_s, cfg.bus.probe_dead_s, router_seen=routers).run()
        except Exception:  # noqa: BLE001 - a fault of the probe must not pass in silence
            log.exception("probe: stopped by a fault; the service runs on unprobed")

    threading.Thread(target=run, name=f"{name}-bus-probe", daemon=True).start()

    def close() -> None:
        with lock:
            closed.set()
            for bus in buses:
                bus.close()

    return close


def parse_config(argv: list[str] | None, description: str) -> Config:
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--config", "-c", default=None, help="JSON config file (defaults: the paper's parameters)")
    ap.add_argument("--set", "-s", action="append", default=[], help='override, e.g. bus.mode="client"')
    args = ap.parse_args(argv)
    try:
        return load_config(args.config, args.set)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None


def run_service(
    name: str,
    start: StartFn,
    cfg: Config,
    extra_tokens: tuple[str, ...] = (),
    realtime_priority: int = 0,
    probe: tuple[str, Any, str] | tuple[str, Any] | None = None,
) -> None:
    """Run a node as this process's service (see the module's docstring). ``realtime_priority``:
    the process's threads at that ``SCHED_FIFO`` priority (0: normal scheduling), asked before the
    bus opens so that zenoh's threads inherit it (:mod:`grasp_stabilizer.shared.runtime.realtime`).
    ``probe``: (a key the node serves, a request[, the hand]) for its :class:`BusProbe`."""
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {name} %(levelname)s %(message)s")
    enter_realtime_and_say(realtime_priority, name)
    stop = ServiceStop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        bus = open_bus(cfg.bus, log_fn=lambda m: print(f"{name}: {m}", file=sys.stderr, flush=True), stop=stop)
    except BusError as err:
        print(f"{name}: error: {err}", file=sys.stderr, flush=True)
        raise SystemExit(1) from None
    with bus:
        try:
            close = start(bus, cfg, stop)
        except (BusError, TimeoutError) as err:
            # e.g. hand_io with no driver on the bus: one clear line, not a traceback
            print(f"{name}: error: {err}", file=sys.stderr, flush=True)
            raise SystemExit(1) from None
        # everything imported and built at start (torch alone is ~200k objects) out of the cyclic
        # garbage collector's reach: a full collection over it stalls the process for ~0.1 s,
        # two control periods at 20 Hz - a deadline miss that has nothing to do with the work
        gc.collect()
        gc.freeze()
        close_probe: Callable[[], None] = lambda: None  # noqa: E731 - replaced once the service is up
        try:
            bus.declare_alive(name)
            for tok in extra_tokens:
                bus.declare_alive(tok)
            print(f"{name} up (hand {cfg.bus.hand_id}, {cfg.bus.mode})", flush=True)
            close_probe = start_probe(name, cfg, stop, probe)
            stop.wait()
        finally:
            # a shutdown that hangs (a callback stuck on a dead link) must not leave an orphan
            timer = threading.Timer(
                15.0, lambda: (print(f"{name}: shutdown hung for 15 s, exiting hard", flush=True), os._exit(3))
            )
            timer.daemon = True
            timer.start()
            close_probe()
            close()
    if stop.failure is not None:
        print(f"{name}: error: {stop.failure}; exiting so that a supervisor restarts it", file=sys.stderr, flush=True)
        raise SystemExit(1)
    print(f"{name} stopped", flush=True)

"""The bridge kit: serve any :class:`grasp_stabilizer.shared.hand.driver.HandDriver` on the bus as the raw driver link.

Writing a real hand's bridge is writing one driver class - ``connect`` (open the link, return the
:class:`~grasp_stabilizer.shared.hand.driver.DriverLimits`), ``read`` (the next reading, SI units), ``write`` (target
muscle lengths, m), ``grasp_posture_m`` (what ``u = 0`` means), ``close`` - and calling
:func:`run_bridge` on it. The kit does the rest, exactly as ``docs/bridge.md`` writes the wire
contract down:

* ``hand/raw/sensors``: every reading as a ``RawSensorsMsg`` with a step counter that rises by one
  per reading (real time: at the hand's rate; lockstep: one per accepted targets message);
* ``hand/raw/targets``: the newest ``TargetsMsg`` is written to the driver (lockstep: only one
  naming the current step advances the hand). Real time: before the next ``read``, or - for a
  driver whose ``concurrent_write`` attribute is true (``write`` may run while ``read`` waits) -
  as soon as it arrives, from a writer thread of the kit's own: a target then acts from the
  hand's next tick instead of a period later;
* ``hand/raw/info``: answered with a ``DriverInfo`` built from the driver's limits;
* the liveliness token ``alive/driver`` while served, gone on close (or when the process dies);
* a clean shutdown on SIGINT/SIGTERM.

The simulated hand (``services/sim_hand``) is served by this very class, so every test that runs
the simulator exercises the bridge path. Light: numpy, pydantic, msgpack, zenoh - no torch,
mujoco or rerun.
"""

from __future__ import annotations

import logging
import queue
import threading
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from grasp_stabilizer.shared.contracts.msgs import DriverInfo, InfoQuery, TargetsMsg
from grasp_stabilizer.shared.contracts.wire import to_msg
from grasp_stabilizer.shared.hand.driver import ClockMode, HandDriver

log = logging.getLogger("grasp.bridge")

#: Lockstep: with no targets for this long, the current reading is published again (a reader that
#: joined late, or a lost message, would otherwise wait forever; readers ignore a step they have seen).
IDLE_REPEAT_S = 0.5


class DriverServer:
    """One :class:`HandDriver` served on the bus (see the module's docstring for the contract).

    ``clock``: ``"realtime"`` for a real hand (the default, or the driver's ``clock`` attribute);
    ``"lockstep"`` for a simulator that advances one period per targets message. ``on_published``
    is called after every reading goes out (under :attr:`lock`: the simulator adds its ground
    truth there), ``before_published`` just before it (the arm's plan for the step goes out there,
    ahead of the reading it belongs to); ``on_write_error`` when the driver refuses targets or fails.
    """

    def __init__(
        self,
        bus,
        driver: HandDriver,
        *,
        name: str = "bridge",
        clock: ClockMode | None = None,  # type: ignore[no-untyped-def]
        on_published: Callable[[int, int], None] | None = None,
        before_published: Callable[[int, int], None] | None = None,
        on_write_error: Callable[[int, Exception], None] | None = None,
        readings_per_step: int = 1,
    ):
        """``readings_per_step``: the readings of one control step (control.readings_per_step):
        a new grasp's first reading then starts a control step (its step counter a multiple of it)."""
        self.bus = bus
        self.readings_per_step = max(1, int(readings_per_step))
        self.driver = driver
        self.name = name
        self.clock: ClockMode = clock or getattr(driver, "clock", "realtime")
        self.on_published = on_published or (lambda step, episode: None)
        self.before_published = before_published or (lambda step, episode: None)
        self.on_write_error = on_write_error or (lambda step, err: log.error("step %d: targets refused: %s", step, err))
        self.lock = threading.RLock()  # one lock: the driver is never read, written or replaced at once
        self.step = 0
        self.episode = 0
        self.hook_errors = 0  # faults of before_published / on_published (logged, counted)
        self._todo: queue.Queue[TargetsMsg] = queue.Queue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._writer: threading.Thread | None = None
        # real time, a driver that takes a write while a read waits: targets go out on arrival
        self.write_on_arrival = self.clock == "realtime" and bool(getattr(driver, "concurrent_write", False))
        self._episode_from_step = 0  # the first step of the current episode: older targets are the old grasp's
        self._held_m: NDArray[np.float64] | None = None  # the last targets written: DriverInfo.target_length_m

    # --- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> "DriverServer":
        """Connect the driver, serve it, and declare ``alive/driver`` (last: a reader that sees the
        token finds the info queryable already there)."""
        self.driver.connect()
        self.bus.subscribe("hand/raw/targets", self._on_targets)
        self.bus.queryable("hand/raw/info", self._on_info)
        loop = self._lockstep_loop if self.clock == "lockstep" else self._realtime_loop
        self._thread = threading.Thread(target=loop, name=f"{self.name}-link", daemon=True)
        self._thread.start()
        if self.write_on_arrival:
            self._writer = threading.Thread(target=self._writer_loop, name=f"{self.name}-write", daemon=True)
            self._writer.start()
        self.bus.declare_alive("driver")
        return self

    def replace(self, driver: HandDriver) -> None:
        """Swap in a new driver (a re-grasp): a new episode, its first reading published at once."""
        driver.connect()
        with self.lock:
            old, self.driver = self.driver, driver
            old.close()
            k = self.readings_per_step
            first = (self.step // k + 1) * k  # the new grasp's first reading starts a control step (k = 1: the next)
            # (lockstep publishes it below; the real-time loop counts it up as it goes out)
            self.step = first if self.clock == "lockstep" else first - 1
            self.episode += 1
            self._episode_from_step = first
            self._held_m = None  # the new grasp holds its own posture
            while not self._todo.empty():  # targets meant for the old grasp never reach the new one
                self._todo.get_nowait()
            if self.clock == "lockstep":
                self._publish(self.driver.read(timeout_s=5.0))

    def close(self) -> None:
        self._stop.set()
        for t in (self._thread, self._writer):
            if t is not None:
                t.join(timeout=5)
        with self.lock:
            self.driver.close()

    # --- the link ----------------------------------------------------------------------------------
    def info(self) -> DriverInfo:
        """The ``DriverInfo`` of the served driver."""
        with self.lock:
            lim = self.driver.limits()
            return DriverInfo(
                driver=self.name,
                min_length_m=lim.min_length_m.tolist(),
                max_length_m=lim.max_length_m.tolist(),
                max_tension_n=lim.max_tension_n.tolist(),
                n_loadcells=lim.n_loadcells,
                rate_hz=float(lim.rate_hz),
                clock=self.clock,
                grasp_posture_m=np.asarray(self.driver.grasp_posture_m(), float).tolist(),
                step=self.step,
                channel_names=list(getattr(lim, "channel_names", ())),
                loadcell_names=list(getattr(lim, "loadcell_names", ())),
                target_length_m=self._held(),
            )

    def _held(self) -> list[float]:
        """What the hand holds: the driver's own word (an optional ``held_targets_m()``, for a
        driver that may let go by itself, e.g. back to the grasp posture on a timeout of its own;
        None: nothing held), else the last targets written."""
        own = getattr(self.driver, "held_targets_m", None)
        if own is not None:
            held = own()
            return [] if held is None else np.asarray(held, dtype=np.float64).tolist()
        return [] if self._held_m is None else self._held_m.tolist()

    def _on_info(self, _: InfoQuery) -> DriverInfo:
        return self.info()

    def _on_targets(self, msg: TargetsMsg) -> None:
        self._todo.put(msg)  # never touch the hardware (or step the physics) on zenoh's thread

    def _publish(self, raw) -> None:  # type: ignore[no-untyped-def]
        self._hook(self.before_published)
        self.bus.publish("hand/raw/sensors", to_msg(raw, self.step, self.episode))
        self._hook(self.on_published)

    def _hook(self, fn: Callable[[int, int], None]) -> None:
        """A hook's fault (the simulator's plan or ground truth) is logged and counted, never the end
        of the loop that serves the hand's readings."""
        try:
            fn(self.step, self.episode)
        except Exception:  # noqa: BLE001
            self.hook_errors += 1
            if self.hook_errors <= 3 or self.hook_errors % 1000 == 0:
                log.exception("step %d: a reading's hook failed (%d so far); the readings go on", self.step, self.hook_errors)

    def _write(self, msg: TargetsMsg) -> bool:
        if msg.step < self._episode_from_step:
            return False  # answers a reading of the grasp before a re-grasp: never for this one
        try:
            target = np.asarray(msg.target_length_m, dtype=np.float64)
            self.driver.write(target)
            self._held_m = target
            return True
        except Exception as err:  # invalid targets, a failed link: say so, stay up
            self.on_write_error(self.step, err)
            return False

    def _lockstep_loop(self) -> None:
        with self.lock:
            self._publish(self.driver.read(timeout_s=5.0))
        while not self._stop.is_set():
            try:
                msg = self._todo.get(timeout=IDLE_REPEAT_S)
            except queue.Empty:
                with self.lock:
                    self._publish(self.driver.read(timeout_s=5.0))
                continue
            with self.lock:
                if msg.step != self.step:
                    continue  # stale or duplicate: the hand already moved on
                if not self._write(msg):
                    continue
                self.step += 1
                self._publish(self.driver.read(timeout_s=5.0))

    def _newest(self, first: TargetsMsg | None) -> TargetsMsg | None:
        """``first`` or any targets queued after it, the newest: an older one is already out of date."""
        newest = first
        while True:
            try:
                newest = self._todo.get_nowait()
            except queue.Empty:
                return newest

    def _write_newest(self, first: TargetsMsg | None) -> None:
        """The newest of ``first`` and what is queued after it, written to the driver (if any)."""
        newest = self._newest(first)
        if newest is not None:
            with self.lock:
                self._write(newest)

    def _writer_loop(self) -> None:
        """Real time, ``write_on_arrival``: each target to the driver as it comes (not on zenoh's
        thread, which must never wait for the hardware)."""
        while not self._stop.is_set():
            try:
                first = self._todo.get(timeout=IDLE_REPEAT_S)
            except queue.Empty:
                continue
            self._write_newest(first)

    def _realtime_loop(self) -> None:
        while not self._stop.is_set():
            if not self.write_on_arrival:  # the driver is never written while it reads
                self._write_newest(None)
            with self.lock:
                drv = self.driver
            try:
                raw = drv.read(timeout_s=1.0)  # the hand paces the loop: this waits for the next period
            except TimeoutError:
                continue
            except Exception as err:
                log.error("reading failed: %s", err)
                self._stop.wait(0.1)
                continue
            with self.lock:
                if drv is not self.driver:
                    continue  # replaced while reading: the new grasp publishes its own
                self.step += 1
                self._publish(raw)


def serve_driver(bus, driver: HandDriver, **kw) -> DriverServer:  # type: ignore[no-untyped-def]
    """Serve ``driver`` on ``bus`` (started); ``close()`` the result to stop."""
    return DriverServer(bus, driver, **kw).start()


def run_bridge(
    make_driver: Callable[[], HandDriver],
    argv: list[str] | None = None,
    name: str = "bridge",
    description: str = "A hardware bridge for grasp-stabilizer",
) -> None:
    """A bridge's ``main()``: config from the command line (``--config``, ``--set``), the bus (as
    user ``bridge`` where the deployment authenticates), the driver served until SIGINT/SIGTERM."""
    from grasp_stabilizer.shared.runtime.service import parse_config, run_service

    cfg = parse_config(argv, description)

    def start(bus, cfg, stop):  # type: ignore[no-untyped-def]
        driver = make_driver()
        # the DriverInfo names the driver (its ``name`` attribute), the process is the service ``name``
        server = serve_driver(bus, driver, name=getattr(driver, "name", name))
        return server.close

    run_service(name, start, cfg)

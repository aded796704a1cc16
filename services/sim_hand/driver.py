"""The simulated hand behind the :class:`grasp_stabilizer.shared.hand.driver.HandDriver` protocol, with both clocks.

* lockstep: ``write`` advances the physics one control period; deterministic, as fast as the CPU.
* realtime: a worker thread advances one period per wall-clock period, holding the latest target;
  ``read`` waits for the next period's reading. A late period is counted (``overruns``).
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any, Callable, TypeVar

import numpy as np
from numpy.typing import NDArray

from grasp_stabilizer.services.sim_hand.scene import TaskName, ToolParams
from grasp_stabilizer.services.sim_hand.sim import HandSim, SimParams, TargetError
from grasp_stabilizer.shared.contracts.sensing import RawSensors
from grasp_stabilizer.shared.hand.driver import ClockMode, DriverLimits

T = TypeVar("T")

__all__ = ["SimHandDriver", "TargetError"]


def next_tick(after_s: float, period_s: float, phase: float) -> float:
    """The first tick after ``after_s`` on the grid ``k * period_s + phase * period_s`` of the
    monotonic clock: hands on one machine with different phases never tick together."""
    offset = phase * period_s
    return (math.floor((after_s - offset) / period_s) + 1) * period_s + offset


class SimHandDriver:
    """MuJoCo hand + tool + task as a hand driver. ``connect`` grasps the tool."""

    #: a write only swaps the held target under the clock's lock, so it may come while a read
    #: waits: the bridge kit then writes each target as it arrives, acting from the next tick
    concurrent_write = True

    def __init__(
        self,
        task: TaskName = "hammer",
        tool: ToolParams | None = None,
        seed: int = 0,
        clock: ClockMode = "lockstep",
        params: SimParams | None = None,
        phase: float = 0.0,
        hand: str | None = None,
        hand_settings: dict | None = None,
    ):
        """``phase``: real time, where in each period the ticks fall (a fraction of the period on the
        monotonic clock; see ``sim_hand.clock_phase``). ``hand``: which simulated hand (default: the
        project's), ``hand_settings``: its ``hands.<name>`` config section."""
        if clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock must be 'lockstep' or 'realtime', got {clock!r}")
        if not 0.0 <= phase < 1.0:
            raise ValueError(f"phase must be in [0, 1), got {phase}")
        self.phase = phase
        self._args = (task, tool, seed, params)
        self._hand = (hand, hand_settings)
        self.clock = clock
        self.sim: HandSim | None = None
        self._last: RawSensors | None = None
        self._lock = threading.Lock()
        self._fresh = threading.Condition(self._lock)
        self._target: NDArray[np.float64] | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self.overruns = 0

    @classmethod
    def from_config(
        cls, cfg: Any, task: TaskName, tool: ToolParams | None, seed: int = 0, *, in_process: bool = False
    ) -> SimHandDriver:
        """The simulated hand the config describes (``sim_hand``: which hand and its ``hands.<name>``
        section, its clock and phase, whether it records the tool's load; ``control.rate_hz``) holding
        ``tool`` for ``task``: the one place a simulated hand is built from a config. ``in_process``:
        driven by a loop in this process (the pipeline, ``sim run``), so lockstep whatever the
        config's clock says."""
        sc = cfg.sim_hand
        return cls(
            task,
            tool,
            seed=seed,
            clock="lockstep" if in_process else sc.clock,
            # served to hand-IO, the physics reads the sensors at their rate (control.sensor_rate_hz);
            # a loop in this process reads it once per control step
            params=SimParams(rate_hz=cfg.control.rate_hz if in_process else cfg.control.sensor_hz, record_load=sc.record_load),
            phase=0.0 if in_process else sc.clock_phase,
            hand=sc.hand,
            hand_settings=cfg.hands.get(sc.hand),
        )

    # --- HandDriver ---------------------------------------------------------------------------
    def connect(self) -> DriverLimits:
        if self.sim is None:
            task, tool, seed, params = self._args
            self.sim = HandSim(task, tool, seed, params, *self._hand)
            self._last = self.sim.grasp()
            self._target = self.sim.l_target_0_m.copy()
        return self.limits()

    def _start_clock(self) -> None:
        """Real time: the physics starts on the machine's clock at the first read - so a new grasp's
        first published reading is its first period however long it waited to be served (a re-grasp
        is connected before it replaces the old one), and a trial's count of periods is its count
        of readings."""
        if self._thread is None and not self._stop.is_set():
            self._thread = threading.Thread(target=self._run, name="sim-hand-clock", daemon=True)
            self._thread.start()

    def limits(self) -> DriverLimits:
        sim = self._sim()
        return DriverLimits(
            min_length_m=sim.ctrl_min_m.copy(),
            max_length_m=sim.ctrl_max_m.copy(),
            max_tension_n=sim.max_tension_n.copy(),
            n_loadcells=sim.n_loadcells,
            rate_hz=sim.params.rate_hz,
            channel_names=sim.io.channels,
            loadcell_names=sim.io.loadcells,
        )

    def grasp_posture_m(self) -> NDArray[np.float64]:
        return self._sim().l_target_0_m.copy()

    def read(self, timeout_s: float | None = None) -> RawSensors:
        self._sim()
        if self.clock == "lockstep":
            assert self._last is not None
            return self._last
        with self._fresh:
            seen = self._last
            self._start_clock()
            if not self._fresh.wait_for(
                lambda: self._last is not seen or self._error is not None or self._stop.is_set(), timeout=timeout_s
            ):
                raise TimeoutError(f"no reading from the simulated hand within {timeout_s} s")
            if self._stop.is_set() and self._last is seen:
                raise TimeoutError("the simulated hand was closed")
            if self._error is not None:
                raise self._error
            assert self._last is not None
            return self._last

    def write(self, target_length_m: NDArray[np.float64]) -> NDArray[np.float64]:
        sim = self._sim()
        t = sim.check_targets(target_length_m)
        if self.clock == "lockstep":
            self._last = sim.step(t)
        else:
            with self._lock:
                if self._error is not None:
                    raise self._error
                self._target = t.copy()
        return t.copy()

    def close(self) -> None:
        self._stop.set()
        with self._fresh:  # a read that waits (the bridge's loop on a grasp just replaced) returns at once
            self._fresh.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    def __enter__(self) -> "SimHandDriver":
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- SimulatedHand -----------------------------------------------------------------------
    def start_task(self) -> None:
        with self._lock:
            self._sim().start_task()

    def with_physics(self, fn: Callable[[Any, Any], T]) -> T:
        """``fn(model, data)`` while the physics stands still: in real time the clock thread steps
        ``data`` concurrently, and a reader beside it sees it half-updated (a contact count
        that no longer matches the contact array)."""
        with self._lock:
            sim = self._sim()
            return fn(sim.m, sim.d)

    @property
    def tool_slide_mm(self) -> float:
        return self._sim().tool_pose().slide_mm

    @property
    def tool_rot_deg(self) -> float:
        return self._sim().tool_pose().rot_deg

    @property
    def released_at_s(self) -> float | None:
        return self._sim().released_at_s

    @property
    def phase_rad(self) -> float | None:
        return self._sim().phase_rad

    def draws_next_period(self) -> bool:
        """Whether the next period draws the arm's next stroke (:meth:`HandSim.draws_next_period`)."""
        with self._lock:
            return self._sim().draws_next_period()

    def scale_strokes(self, scale: float) -> None:
        """The arm's strokes drawn from now on at ``scale`` x the tool's ``arm_scale`` (an arm that listens)."""
        with self._lock:
            sim = self._sim()
            sim.stroke_scale = sim.tool.arm_scale * float(scale)

    def plan(self, steps: int, periods_per_row: int = 1) -> Any:
        """The arm's planned motion over the next ``steps`` rows of ``periods_per_row`` periods (:meth:`HandSim.plan`)."""
        with self._lock:
            return self._sim().plan(steps, periods_per_row)

    @property
    def plan_features(self) -> tuple[str, ...]:
        return HandSim.PLAN_FEATURES

    # --- internals ---------------------------------------------------------------------------
    def _sim(self) -> HandSim:
        if self.sim is None:
            raise RuntimeError("driver is not connected: call connect() first")
        return self.sim

    def _run(self) -> None:
        sim = self._sim()
        period = 1.0 / sim.params.rate_hz
        next_t = next_tick(time.monotonic(), period, self.phase)
        while not self._stop.is_set():
            with self._fresh:  # one lock: the physics never runs beside start_task or a write
                try:
                    self._last = sim.step(self._target)
                except BaseException as err:  # surfaced to the reader, never swallowed
                    self._error = err
                    self._fresh.notify_all()
                    return
                self._fresh.notify_all()
            delay = next_t - time.monotonic()
            if delay < 0:  # late: on to the next tick of the grid, no burst of catch-up steps
                self.overruns += 1
                next_t = next_tick(time.monotonic(), period, self.phase)
                delay = next_t - time.monotonic()
            self._stop.wait(max(0.0, delay))
            next_t += period

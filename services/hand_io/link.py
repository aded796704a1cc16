"""The driver link as hand-IO sees it: whatever publishes ``hand/raw/sensors`` and answers
``hand/raw/info`` - the sim_hand service or a hardware bridge (both served by
:mod:`grasp_stabilizer.shared.hand.bridge`). hand-IO cannot tell which is behind it.

This class only receives and sends; deciding what a reading is worth (its shape, its step, a
restart) is the node's job, so that every refusal is counted and reported in one place.
"""

from __future__ import annotations

import threading
import time

import numpy as np
from numpy.typing import NDArray

from grasp_stabilizer.shared.contracts.msgs import DriverInfo, InfoQuery, RawSensorsMsg, TargetsMsg
from grasp_stabilizer.shared.runtime.bus import ZenohBus


class BusHandDriver:
    """The raw driver link over the bus: readings in arrival order, targets out, the info query."""

    def __init__(self, bus: ZenohBus, connect_timeout_s: float = 30.0):
        self.bus = bus
        self.connect_timeout_s = connect_timeout_s
        self.info: DriverInfo | None = None
        self._cv = threading.Condition()
        self._inbox: RawSensorsMsg | None = None  # the newest reading to arrive
        self._arrived = 0  # readings arrived (a counter: the inbox may hold the same step twice)
        self._taken = 0  # the arrival number of the last one read
        self.accepted: tuple[int, int] | None = None  # (episode, step) of the last reading hand-IO accepted
        self.last_seen = time.monotonic()  # when any reading last arrived (a repeat counts: the hand is there)
        self.on_new = lambda: None  # called (on zenoh's thread) when a reading arrives
        bus.subscribe("hand/raw/sensors", self._on_sensors)

    def _fresh(self) -> bool:
        m = self._inbox
        return m is not None and self._arrived > self._taken and (m.episode, m.step) != self.accepted

    def has_new(self) -> bool:
        """Whether a reading other than the last accepted one is waiting."""
        with self._cv:
            return self._fresh()

    def _on_sensors(self, msg: RawSensorsMsg) -> None:
        with self._cv:
            self._inbox = msg
            self._arrived += 1
            self.last_seen = time.monotonic()
            self._cv.notify_all()
        self.on_new()

    def connect(self, setting: str = "hand_io.connect_timeout_s") -> DriverInfo:
        """Wait for ``alive/driver`` and read the driver's info (not yet checked against the hand)."""
        self.bus.wait_alive(["driver"], timeout_s=self.connect_timeout_s, setting=setting)
        return self.read_info()

    def read_info(self, timeout_s: float = 5.0) -> DriverInfo:
        """Ask the driver for its ``DriverInfo`` now (after a restart its limits may have changed)."""
        info = self.bus.query("hand/raw/info", InfoQuery(), timeout_s=timeout_s)
        self.info = info
        return info

    def read_msg(self, timeout_s: float | None = None) -> RawSensorsMsg:
        """The newest reading that arrived since the last call and is not the accepted one
        (a lockstep driver's idle repeats of it are skipped); :class:`TimeoutError` if none."""
        with self._cv:
            if not self._cv.wait_for(self._fresh, timeout=timeout_s):
                raise TimeoutError(f"no new reading from the hand within {timeout_s} s")
            self._taken = self._arrived
            assert self._inbox is not None
            return self._inbox

    def accept(self, msg: RawSensorsMsg) -> None:
        """Mark ``msg`` as the reading in effect (its repeats are not news)."""
        with self._cv:
            self.accepted = (msg.episode, msg.step)

    def silent_for_s(self) -> float:
        with self._cv:
            return time.monotonic() - self.last_seen

    def write(self, target_length_m: NDArray[np.float64]) -> NDArray[np.float64]:
        t = np.asarray(target_length_m, dtype=np.float64)
        step = self.accepted[1] if self.accepted else 0
        self.bus.publish("hand/raw/targets", TargetsMsg(step=step, target_length_m=t.tolist()))
        return t

"""A :class:`shared.driver.HandDriver` whose hand is on the bus: the sim_hand service or a
hardware bridge publishing ``hand/raw/sensors`` and taking ``hand/raw/targets``. hand-IO cannot
tell which is behind it."""

from __future__ import annotations

import threading

import numpy as np
from numpy.typing import NDArray

from shared.bus import BusError, ZenohBus
from shared.driver import DriverLimits
from shared.msgs import DriverInfo, InfoQuery, RawSensorsMsg, TargetsMsg
from shared.sensing import RawSensors


class BusHandDriver:
    """The hand driver protocol over the bus (both clocks: the driver paces, this follows)."""

    def __init__(self, bus: ZenohBus, connect_timeout_s: float = 30.0):
        self.bus = bus
        self.connect_timeout_s = connect_timeout_s
        self.info: DriverInfo | None = None
        self._cv = threading.Condition()
        self._last: RawSensorsMsg | None = None
        self._read_step = -1
        self.on_new = lambda: None  # called (on zenoh's thread) when a newer reading arrives
        bus.subscribe("hand/raw/sensors", self._on_sensors)

    def has_new(self) -> bool:
        """Whether a reading newer than the last one read is waiting."""
        with self._cv:
            return self._last is not None and self._last.step > self._read_step

    def _on_sensors(self, msg: RawSensorsMsg) -> None:
        with self._cv:
            newer = self._last is None or msg.step > self._last.step
            if newer:
                self._last = msg
                self._cv.notify_all()
        if newer:
            self.on_new()

    def connect(self) -> DriverLimits:
        self.bus.wait_alive(["driver"], timeout_s=self.connect_timeout_s)
        self.refresh_info()
        return self.limits()

    def refresh_info(self) -> DriverInfo:
        self.info = self.bus.query("hand/raw/info", InfoQuery(), timeout_s=10.0)
        return self.info

    def limits(self) -> DriverLimits:
        if self.info is None:
            raise BusError("driver is not connected: call connect() first")
        i = self.info
        return DriverLimits(np.array(i.min_length_m), np.array(i.max_length_m), np.array(i.max_tension_n), i.n_loadcells, i.rate_hz)

    def grasp_posture_m(self) -> NDArray[np.float64]:
        assert self.info is not None
        return np.array(self.info.grasp_posture_m)

    def read_msg(self, timeout_s: float | None = None) -> RawSensorsMsg:
        """The next reading newer than the last one read."""
        with self._cv:
            ok = self._cv.wait_for(lambda: self._last is not None and self._last.step > self._read_step, timeout=timeout_s)
            if not ok:
                raise TimeoutError(f"no reading from the hand within {timeout_s} s (last step {self._read_step})")
            assert self._last is not None
            self._read_step = self._last.step
            return self._last

    def read(self, timeout_s: float | None = None) -> RawSensors:
        return to_raw(self.read_msg(timeout_s))

    def write(self, target_length_m: NDArray[np.float64]) -> NDArray[np.float64]:
        t = np.asarray(target_length_m, dtype=np.float64)
        self.bus.publish("hand/raw/targets", TargetsMsg(step=max(self._read_step, 0), target_length_m=t.tolist()))
        return t

    def close(self) -> None:
        pass


def to_raw(msg: RawSensorsMsg) -> RawSensors:
    return RawSensors(
        muscle_length_m=np.array(msg.muscle_length_m), muscle_velocity_m_s=np.array(msg.muscle_velocity_m_s),
        muscle_tension_n=np.array(msg.muscle_tension_n), loadcell_n=np.array(msg.loadcell_n), hand_time_s=msg.hand_time_s,
    )


def to_msg(raw: RawSensors, step: int, episode: int) -> RawSensorsMsg:
    return RawSensorsMsg(
        step=step, episode=episode, hand_time_s=float(raw.hand_time_s), muscle_length_m=raw.muscle_length_m.tolist(),
        muscle_velocity_m_s=raw.muscle_velocity_m_s.tolist(), muscle_tension_n=raw.muscle_tension_n.tolist(),
        loadcell_n=raw.loadcell_n.tolist(),
    )

"""The one protocol every hand speaks: the simulated hand and a real hardware bridge alike.

hand-IO talks to a :class:`HandDriver` and cannot tell which is behind it. Readings are SI
(:class:`grasp_stabilizer.shared.contracts.sensing.RawSensors`); targets are muscle lengths in metres; the conversion to model
units is hand-IO's job. Light: numpy only, no torch, mujoco or rerun.

Clocks (docs/design.md): a driver runs either in **lockstep** - ``write`` advances the hand one
control period, deterministically, and the next ``read`` is that period's reading - or in **real
time** - the hand runs at its own rate, ``write`` sets the target held from now on, and ``read``
waits for the next period's reading. A real-time driver may declare a class attribute
``concurrent_write = True`` when ``write`` may be called while a ``read`` waits: the bridge kit
then writes each target the moment it arrives instead of before the next ``read`` (a period sooner).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from grasp_stabilizer.shared.contracts.sensing import RawSensors

ClockMode = Literal["lockstep", "realtime"]


@dataclass(frozen=True)
class DriverLimits:
    """What the hand accepts and reports, per muscle (SI)."""

    min_length_m: NDArray[np.float64]  # shortest target length each muscle accepts
    max_length_m: NDArray[np.float64]  # longest target length
    max_tension_n: NDArray[np.float64]  # tension limit of each muscle
    n_loadcells: int
    rate_hz: float  # the hand's control rate
    channel_names: tuple[str, ...] = ()  # each channel's name (a muscle, or a group of muscles); () unnamed
    loadcell_names: tuple[str, ...] = ()  # each load cell's name; () unnamed

    @property
    def n_muscles(self) -> int:
        return len(self.min_length_m)


@runtime_checkable
class HandDriver(Protocol):
    """A hand: connect, read raw sensors, write actuator targets, limits, close."""

    def connect(self) -> DriverLimits:
        """Open the link (and, for a simulated hand, grasp the tool); returns the limits."""
        ...

    def limits(self) -> DriverLimits:
        """The limits of the connected hand."""
        ...

    def grasp_posture_m(self) -> NDArray[np.float64]:
        """The tool's feedforward posture ``l_target_0`` (m): what ``u = 0`` means."""
        ...

    def read(self, timeout_s: float | None = None) -> RawSensors:
        """The newest reading (lockstep: of the period the last ``write`` advanced)."""
        ...

    def write(self, target_length_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """Command muscle target lengths; returns what was really applied. Refuses invalid targets."""
        ...

    def close(self) -> None:
        """Release the link; idempotent."""
        ...


@runtime_checkable
class SimulatedHand(HandDriver, Protocol):
    """A simulated hand adds what the real one cannot: the task's motion and ground truth."""

    def start_task(self) -> None:
        """Begin the scripted tool-use motion."""
        ...

    @property
    def tool_slide_mm(self) -> float: ...

    @property
    def tool_rot_deg(self) -> float: ...

    @property
    def released_at_s(self) -> float | None: ...

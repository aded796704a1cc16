"""Raw hand readings (SI units) and their conversion to the model's state (s, i).

A driver - the simulated hand or a real hardware bridge - reports :class:`RawSensors` in SI units;
converting them to model units is hand-IO's job (docs/design.md), done here once for everyone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from grasp_stabilizer.shared.contracts import units


@dataclass(frozen=True)
class RawSensors:
    """One reading of the hand's sensors, SI units."""

    muscle_length_m: NDArray[np.float64]  # l, per muscle
    muscle_velocity_m_s: NDArray[np.float64]  # l_dot, per muscle
    muscle_tension_n: NDArray[np.float64]  # F, per muscle, pulling is positive
    loadcell_n: NDArray[np.float64]  # C, fingertips then palm zones
    hand_time_s: float  # the hand's own clock


def contact_state(raw: RawSensors) -> NDArray[np.float64]:
    """``s = (F [N/200], C [N/10])``."""
    return np.concatenate([units.tension_n_to_model(raw.muscle_tension_n), units.loadcell_n_to_model(raw.loadcell_n)])


def control_state(raw: RawSensors) -> NDArray[np.float64]:
    """``i = (l [mm/10], l_dot [mm/10/s])``."""
    return np.concatenate([units.length_m_to_model(raw.muscle_length_m), units.length_m_to_model(raw.muscle_velocity_m_s)])


def target_length_m(u: NDArray[np.float64], l_target_0_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Actuator target muscle lengths (m) for a command ``u`` (model units, relative to l_target_0)."""
    return np.asarray(l_target_0_m, dtype=np.float64) + units.length_model_to_m(u)

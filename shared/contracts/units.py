"""Units: the one place where the paper's model units are defined and converted.

The paper (§III-B) expresses values inside the predictive model in scaled units "to align their
average values": muscle length ``l`` in mm/10, load-cell force ``C`` in N/10 and muscle tension
``F`` in N/200. A value of 1.0 in model units is therefore 10 mm of muscle length, 10 N on a load
cell or 200 N of tendon tension.

Everything outside the model (drivers, raw sensor messages, config files) speaks SI or millimetres
with the unit in the name (``length_mm``, ``tension_n``); only the conversion functions below turn
those into model units. Muscle length velocity ``l_dot`` uses the length unit per second
(mm/10 per s), a choice the paper leaves open.
"""

from __future__ import annotations

from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: millimetres per model length unit (the paper's mm/10: 1.0 model unit = 10 mm).
MM_PER_LENGTH_UNIT: Final[float] = 10.0
#: newtons per model load-cell unit (the paper's N/10).
N_PER_LOADCELL_UNIT: Final[float] = 10.0
#: newtons per model tension unit (the paper's N/200).
N_PER_TENSION_UNIT: Final[float] = 200.0
#: metres per millimetre.
M_PER_MM: Final[float] = 1e-3

FloatArray = NDArray[np.float64]


def _arr(x: ArrayLike) -> FloatArray:
    return np.asarray(x, dtype=np.float64)


def length_mm_to_model(length_mm: ArrayLike) -> FloatArray:
    """Muscle length (or length difference) in mm -> model units (mm/10)."""
    return _arr(length_mm) / MM_PER_LENGTH_UNIT


def length_model_to_mm(length_model: ArrayLike) -> FloatArray:
    """Model length units (mm/10) -> mm."""
    return _arr(length_model) * MM_PER_LENGTH_UNIT


def length_m_to_model(length_m: ArrayLike) -> FloatArray:
    """Muscle length in metres (what MuJoCo and SI drivers report) -> model units."""
    return _arr(length_m) / (M_PER_MM * MM_PER_LENGTH_UNIT)


def length_model_to_m(length_model: ArrayLike) -> FloatArray:
    """Model length units -> metres."""
    return _arr(length_model) * (M_PER_MM * MM_PER_LENGTH_UNIT)


def loadcell_n_to_model(force_n: ArrayLike) -> FloatArray:
    """Load-cell force in N -> model units (N/10)."""
    return _arr(force_n) / N_PER_LOADCELL_UNIT


def loadcell_model_to_n(force_model: ArrayLike) -> FloatArray:
    """Model load-cell units (N/10) -> N."""
    return _arr(force_model) * N_PER_LOADCELL_UNIT


def tension_n_to_model(tension_n: ArrayLike) -> FloatArray:
    """Muscle tension in N -> model units (N/200)."""
    return _arr(tension_n) / N_PER_TENSION_UNIT


def tension_model_to_n(tension_model: ArrayLike) -> FloatArray:
    """Model tension units (N/200) -> N."""
    return _arr(tension_model) * N_PER_TENSION_UNIT


#: Units of every model-side quantity, written into model headers and dataset metadata so that a
#: reader never has to guess.
MODEL_UNITS: Final[dict[str, str]] = {
    "l": "mm/10",
    "l_dot": "mm/10/s",
    "F": "N/200",
    "C": "N/10",
    "u": "mm/10 (difference from l_target_0)",
}

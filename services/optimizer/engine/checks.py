"""What every controller's step checks first, and the penalty matrix every objective shares.

No torch here: the numpy objective, the torch one and the model-free controllers import it alike.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

_add_reduce = np.add.reduce


class StabilizerInputError(ValueError):
    """A state passed to the stabilizer is malformed or not finite; no command is produced."""


def check_vector(name: str, x: Any, dim: int) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (dim,):
        raise StabilizerInputError(f"{name} must have shape ({dim},), got {a.shape}")
    # one reduction first (a NaN or inf anywhere makes the sum non-finite; this runs per hand per
    # step); only then the element-wise look, which also clears a sum that merely overflowed
    if not math.isfinite(_add_reduce(a)) and not np.all(np.isfinite(a)):
        bad = np.flatnonzero(~np.isfinite(a)).tolist()
        raise StabilizerInputError(f"{name} holds non-finite values at indices {bad}; refusing to command the hand")
    return a


def check_step_inputs(
    h: Any, s_t: Any, i_t: Any, s_keep: Any, u_sent: Any, u_min: float, u_max: float
) -> tuple[NDArray[np.float64], ...]:
    """A step's inputs validated against the model header ``h`` (misshapen or non-finite raises
    :class:`StabilizerInputError`); ``u_sent`` clipped to the limits. For a motion-aware model
    ``i_t`` is the control state followed by the arm's plan over the horizon (``plan_dim * T``)."""
    return (
        check_vector("s_t", s_t, h.contact_dim),
        check_vector("i_t", i_t, h.context_control_dim),
        check_vector("s_keep", s_keep, h.contact_dim),
        np.minimum(np.maximum(check_vector("u_sent", u_sent, h.n_muscles), u_min), u_max),  # np.clip's wrapper costs 2x
    )


def per_step_of(weight_per: str) -> bool:
    """Whether ``L_grasp``'s ``C_loss`` weighs whole steps (``step``) or elements (``element``);
    anything else is refused (every objective reads the setting through here)."""
    if weight_per not in ("element", "step"):
        raise ValueError(f"weight_per must be 'element' or 'step', got {weight_per!r}")
    return weight_per == "step"


def keep_of(keep_map: NDArray[np.float64] | None, s_keep: NDArray[Any]) -> NDArray[Any]:
    """A step's ``s_keep`` as the network's output extends it (the holding term's ``keep_map``:
    engine/holding.py), or ``s_keep`` itself without one."""
    return s_keep if keep_map is None else keep_map @ s_keep


def penalty_matrix(T: int, m: int, c_min: float, c_adj: float) -> NDArray[np.float64]:
    """``Q = C_min I + C_adj D^T D`` over a flattened step-major ``u_seq`` (D: step differences):
    ``u^T Q u`` is L_opt's two command penalties in one quadratic form."""
    n_u = T * m
    D = np.zeros(((T - 1) * m, n_u))
    for k in range((T - 1) * m):
        D[k, k], D[k, k + m] = 1.0, -1.0
    return c_min * np.eye(n_u) + c_adj * D.T @ D

"""The reactive baseline (``reactive``): what a roboticist would try first without a model - a PI
controller that regulates the summed load-cell force to its value in ``s_keep`` through a common
tightening of all muscles (negative u is a shorter target length, a firmer grip)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from grasp_stabilizer.services.optimizer.engine.checks import check_vector
from grasp_stabilizer.services.optimizer.engine.core import StepResult
from grasp_stabilizer.shared.contracts.config import Config
from grasp_stabilizer.shared.contracts.controllers import ControllerSettings, ControllerSpec, settings_for

#: This file's controller, as the registry reads it from the source without importing the file
#: (literals only: shared/contracts/controllers.py).
CONTROLLER = ControllerSpec(
    name="reactive",
    impl="ReactiveGrip",
    summary="PI on the summed load cells, no model",
    needs_model=False,
    conditions={"reactive": None},
    settings="Settings",
    colours={"reactive": "#2ca02c"},
    order=80,
)


class Settings(ControllerSettings):
    """``controllers.reactive``: the PI's gains."""

    kp: float = Field(0.05, ge=0, description="Proportional gain, u (mm/10) per unit of summed load-cell shortfall (N/10).")
    ki: float = Field(0.02, ge=0, description="Integral gain per control step.")


class ReactiveGrip:
    """PI on the summed load cells; one command for every muscle, clamped to [u_min, u_max]."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        st: Settings = settings_for(cfg, "reactive")
        self.kp, self.ki = st.kp, st.ki
        self.u_min, self.u_max = cfg.limits.u_min, cfg.limits.u_max
        self.n_m = cfg.hand.n_muscles
        self.integral = 0.0

    def reset(self) -> None:
        self.integral = 0.0

    def step(self, s_t: Any, i_t: Any, s_keep: Any, u_sent: Any = None) -> StepResult:
        """The optimisers' interface: the next command as a :class:`StepResult` (no model, so no
        ``L_opt`` and no planned sequence; ``i_t`` and ``u_sent`` are not needed)."""
        t0 = time.perf_counter()
        u = self.command(s_t, s_keep)
        return StepResult.model_free(u, t0)

    def command(self, s_t: NDArray[np.float64], s_keep: NDArray[np.float64]) -> NDArray[np.float64]:
        """The next command: squeeze when the grip force falls below its value at the grasp."""
        m = self.n_m
        s_t = check_vector("s_t", s_t, self.cfg.hand.contact_dim)
        s_keep = check_vector("s_keep", s_keep, self.cfg.hand.contact_dim)
        shortfall = float(np.sum(s_keep[m:]) - np.sum(s_t[m:]))  # > 0: less force than at the grasp
        u_raw = -(self.kp * shortfall + self.ki * (self.integral + shortfall))
        u = float(np.clip(u_raw, self.u_min, self.u_max))
        if u == u_raw:  # anti-windup: integrate only while the output is not saturated
            self.integral += shortfall
        return np.full(m, u)

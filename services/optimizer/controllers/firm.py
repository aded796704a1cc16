"""A firmer grasp as a controller: the grasp posture with every muscle shortened by a constant
``controllers.firm.squeeze_mm`` (4 mm by default; the condition ``firm:K`` sets it to K), no model. The honest baseline for a stabilizer:
simply squeezing harder from the start holds many tools better - at the price of grip effort."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from pydantic import Field

from grasp_stabilizer.services.optimizer.engine.core import StepResult
from grasp_stabilizer.shared.contracts.config import Config
from grasp_stabilizer.shared.contracts.controllers import ControllerSettings, ControllerSpec, settings_for
from grasp_stabilizer.shared.contracts.units import length_mm_to_model

#: This file's controller, as the registry reads it from the source without importing the file
#: (literals only: shared/contracts/controllers.py).
CONTROLLER = ControllerSpec(
    name="firm",
    impl="Firm",
    summary="the grasp posture squeezed by controllers.firm.squeeze_mm (4 mm; firm:K for K mm) throughout, no model",
    needs_model=False,
    timed=False,
    conditions={"firm": None},
    colours={"firm": "#8c564b"},
    param="controllers.firm.squeeze_mm",
    settings="Settings",
    frontier=True,
    order=30,
)


class Settings(ControllerSettings):
    """``controllers.firm``: how hard it squeezes."""

    squeeze_mm: float = Field(
        4.0, ge=0, le=20, description="Every muscle this much shorter than the grasp posture for the whole trial, mm."
    )


class Firm:
    """Holds ``u = -squeeze_mm`` (model units: negative = shorter = tighter) on every muscle."""

    def __init__(self, cfg: Config):
        st: Settings = settings_for(cfg, "firm")
        u = float(length_mm_to_model(-st.squeeze_mm))
        self.u = np.clip(np.full(cfg.hand.n_muscles, u), cfg.limits.u_min, cfg.limits.u_max)

    def reset(self) -> None:
        pass

    def step(self, s_t: Any, i_t: Any, s_keep: Any, u_sent: Any = None) -> StepResult:
        t0 = time.perf_counter()
        return StepResult.model_free(self.u.copy(), t0)

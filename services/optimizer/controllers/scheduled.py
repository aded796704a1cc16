"""The scripted squeeze a user who knows the arm's plan would write by hand (``scheduled``, no model).

``level_mm`` on every muscle while the arm works, from ``lead_s`` before each bout, and
``rest_mm`` at rest (its settings, ``controllers.scheduled``): the baseline the anticipatory stabilizer must beat
without being told the tool's level. "Works" means the plan's first feature (the planned stroke
amplitude) is above zero at some step within the lead time. Without a plan it holds the working
level: never looser than the script would be while working.
"""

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
    name="scheduled",
    impl="Scheduled",
    summary="the firm squeeze (controllers.scheduled.level_mm; scheduled:K for K mm) while the arm's plan says it works, from a lead time before each bout; relaxed at rest; no model",
    needs_model=False,
    timed=False,
    conditions={"scheduled": None},
    colours={"scheduled": "#17becf"},
    param="controllers.scheduled.level_mm",
    uses_plan=True,
    settings="Settings",
    order=40,
)


class Settings(ControllerSettings):
    """``controllers.scheduled``: the script's levels and lead."""

    level_mm: float = Field(
        3.0,
        ge=0,
        le=20,
        description="Squeeze while the arm works, mm (the tool's T_min level where the frontier was measured on it).",
    )
    rest_mm: float = Field(0.0, ge=-5, le=20, description="Squeeze at rest, mm (negative: looser than the grasp posture).")
    lead_s: float = Field(0.6, ge=0, le=10, description="How long before the arm moves the squeeze comes, s.")


class Scheduled:
    """``u = -level`` while the plan says the arm works within the lead time, ``u = -rest`` otherwise."""

    uses_plan = True

    def __init__(self, cfg: Config):
        sc: Settings = settings_for(cfg, "scheduled")
        m = cfg.hand.n_muscles
        clip = lambda mm: np.clip(np.full(m, float(length_mm_to_model(-mm))), cfg.limits.u_min, cfg.limits.u_max)  # noqa: E731
        self.u_work, self.u_rest = clip(sc.level_mm), clip(sc.rest_mm)
        # the command chosen now acts from the next step: look one step further than the lead
        self.lead_steps = round(sc.lead_s * cfg.control.rate_hz) + 1
        self.rows: np.ndarray | None = None

    def reset(self) -> None:
        self.rows = None

    def set_plan(self, rows: Any | None, features: Any = None) -> None:
        self.rows = None if rows is None else np.asarray(rows, dtype=np.float64)

    def working(self) -> bool:
        if self.rows is None or not len(self.rows):
            return True  # no plan: hold as if working
        return bool(np.any(self.rows[: self.lead_steps + 1, 0] > 0.0))

    def step(self, s_t: Any, i_t: Any, s_keep: Any, u_sent: Any = None) -> StepResult:
        t0 = time.perf_counter()
        u = (self.u_work if self.working() else self.u_rest).copy()
        return StepResult.model_free(u, t0, plan_fallback=int(self.rows is None))

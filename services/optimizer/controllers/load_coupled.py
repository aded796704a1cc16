"""The grip a user scripts from the arm's plan (``load-coupled``, no model): the squeeze follows the
load the plan predicts. The load of a stroke grows with its amplitude, so the squeeze is
``rest_mm`` at rest and rises with the largest stroke amplitude the plan announces within
``lead_s``: ``rest_mm + (work_mm - rest_mm) * amplitude / amplitude_ref_m``, at most
``max_scale`` times the work level's rise. People set their grip from the planned motion this
way, without lag and at a margin over slip (Johansson & Westling 1984): ``work_mm`` is the
squeeze that holds the tool at its nominal amplitude, plus ``margin``, fitted on tuning data
(docs/method.md). Without a plan it holds the work level."""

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
    name="load-coupled",
    impl="LoadCoupled",
    summary="a squeeze that follows the load the arm's plan predicts (its stroke amplitude ahead), at a margin; relaxed at rest; no model",
    needs_model=False,
    timed=False,
    conditions={"load-coupled": None},
    colours={"load-coupled": "#aec7e8"},
    uses_plan=True,
    settings="Settings",
    order=60,
)


class Settings(ControllerSettings):
    """``controllers.load-coupled``: the map from the plan's amplitude to a squeeze."""

    work_mm: float = Field(3.0, ge=0, le=20, description="Squeeze at the reference amplitude, mm, before the margin.")
    margin: float = Field(0.2, ge=0, le=1, description="Grip margin over work_mm's rise above rest (0.2: 20 % more).")
    rest_mm: float = Field(0.0, ge=-5, le=20, description="Squeeze at rest (the plan's amplitude 0), mm.")
    amplitude_ref_m: float = Field(
        0.0, ge=0, le=0.5, description="The amplitude at which the squeeze is work_mm, m (0: the first non-zero the plan gives)."
    )
    max_scale: float = Field(1.5, ge=1, le=5, description="The squeeze's rise is at most this many times the work level's.")
    lead_s: float = Field(0.6, ge=0, le=10, description="How far ahead the plan is read for the coming load, s.")


class LoadCoupled:
    """``u = -(rest + (work (1 + margin) - rest) * min(a / a_ref, max_scale))`` on every channel."""

    uses_plan = True

    def __init__(self, cfg: Config):
        self.st: Settings = settings_for(cfg, "load-coupled")
        self.m, self.lim = cfg.hand.n_muscles, cfg.limits
        # the command chosen now acts from the next step: read one step further than the lead
        self.lead_steps = round(self.st.lead_s * cfg.control.rate_hz) + 1
        self.rows: np.ndarray | None = None
        self.a_ref = self.st.amplitude_ref_m

    def reset(self) -> None:
        self.rows = None
        self.a_ref = self.st.amplitude_ref_m

    def set_plan(self, rows: Any | None, features: Any = None) -> None:
        self.rows = None if rows is None else np.asarray(rows, dtype=np.float64)

    def squeeze_mm(self) -> float:
        st = self.st
        work = st.rest_mm + (st.work_mm - st.rest_mm) * (1.0 + st.margin)
        if self.rows is None or not len(self.rows):
            return work  # no plan: never looser than working
        a = float(np.max(self.rows[: self.lead_steps + 1, 0]))
        if a <= 0.0:
            return st.rest_mm
        if self.a_ref <= 0.0:
            self.a_ref = a  # the first stroke the plan announces is the reference
        return st.rest_mm + (work - st.rest_mm) * min(a / self.a_ref, st.max_scale)

    def step(self, s_t: Any, i_t: Any, s_keep: Any, u_sent: Any = None) -> StepResult:
        t0 = time.perf_counter()
        u = np.clip(np.full(self.m, float(length_mm_to_model(-self.squeeze_mm()))), self.lim.u_min, self.lim.u_max)
        return StepResult.model_free(u, t0, plan_fallback=int(self.rows is None))

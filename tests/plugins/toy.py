"""A plug-in, exactly as docs/extending.md writes one: a toy controller and a toy task, in one
module named in the config's ``plugins`` (every process imports it at start)."""

from __future__ import annotations

import time

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from grasp_stabilizer.services.optimizer.engine.core import StepResult
from grasp_stabilizer.services.sim_hand.tasks import register as register_task
from grasp_stabilizer.services.sim_hand.tasks.hammer import Hammer
from grasp_stabilizer.shared.contracts.controllers import ControllerSettings, ControllerSpec, settings_for


class Settings(ControllerSettings):
    """``controllers.squeeze``."""

    squeeze_mm: float = Field(2.0, ge=0, le=20, description="How much tighter than the grasp posture, mm.")
    ramp_steps: int = Field(0, ge=0, description="Steps over which the squeeze comes on (0: at once).")


class Squeeze:
    """A controller: ``squeeze_mm`` tighter than the grasp posture, ramped over ``ramp_steps``, no model."""

    def __init__(self, cfg):  # type: ignore[no-untyped-def]
        self.m = cfg.hand.n_muscles
        self.st: Settings = settings_for(cfg, "squeeze")
        self.k = 0

    def reset(self) -> None:
        self.k = 0  # a new trial (a new s_keep)

    def step(self, s_t, i_t, s_keep, u_sent=None) -> StepResult:  # type: ignore[no-untyped-def]
        t0 = time.perf_counter()
        self.k += 1
        share = min(1.0, self.k / self.st.ramp_steps) if self.st.ramp_steps else 1.0
        return StepResult.model_free(np.full(self.m, -self.st.squeeze_mm / 10.0 * share), t0)


#: The controller this module declares: registered when the config's plug-ins are loaded (its
#: ``impl`` and ``settings`` name classes of this module).
CONTROLLER = ControllerSpec(
    name="squeeze",
    impl="Squeeze",
    summary="controllers.squeeze.squeeze_mm tighter than the grasp (squeeze:K for K mm)",
    needs_model=False,
    conditions={"squeeze": None},
    colours={"squeeze": "#ff7f0e"},
    param="controllers.squeeze.squeeze_mm",
    settings="Settings",
)


class TapTool(BaseModel):
    """The tap's own tool parameter (beyond every tool's)."""

    model_config = ConfigDict(extra="forbid")
    plate_gap_m: float = Field(0.02, ge=0.0, le=0.1, description="The plate's top above the head's lowest point, m.")


class Tap(Hammer):
    """A task: light taps - the hammer's scene, a short quick stroke, the plate as high as its tool says."""

    name = "tap"
    tool = {**Hammer.tool, "amplitude_m": 0.03, "period_s": 0.5}
    own_tool = TapTool
    trial_s = 20.0
    order = 50

    def plate_gap_m(self, tool) -> float:  # type: ignore[no-untyped-def]
        return tool.task_params["plate_gap_m"]


register_task(Tap())

"""The feedforward grasp as a controller: u = 0 (the grasp posture) at every step, no model.

The experiments' ``none`` condition; it runs through the optimizer service like every other
controller, so a deployment with access control needs no operator commanding the hand."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from grasp_stabilizer.services.optimizer.engine.core import StepResult
from grasp_stabilizer.shared.contracts.config import Config
from grasp_stabilizer.shared.contracts.controllers import ControllerSpec

#: This file's controller, as the registry reads it from the source without importing the file
#: (literals only: shared/contracts/controllers.py).
CONTROLLER = ControllerSpec(
    name="feedforward",
    impl="Feedforward",
    summary="the grasp posture only (u = 0), no model",
    needs_model=False,
    timed=False,
    conditions={"none": None},
    colours={"none": "#7f7f7f"},
    order=0,
)


class Feedforward:
    """Holds the grasp posture: the command is always zero."""

    def __init__(self, cfg: Config):
        self.m = cfg.hand.n_muscles

    def reset(self) -> None:
        pass

    def step(self, s_t: Any, i_t: Any, s_keep: Any, u_sent: Any = None) -> StepResult:
        t0 = time.perf_counter()
        return StepResult.model_free(np.zeros(self.m), t0)

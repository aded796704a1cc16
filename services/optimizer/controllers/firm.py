"""A firmer grasp as a controller: the grasp posture with every muscle shortened by a constant
``baselines.firm_squeeze_mm`` (4 mm by default), no model. The honest baseline for a stabilizer:
simply squeezing harder from the start holds many tools better - at the price of grip effort."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from grasp_stabilizer.services.optimizer.engine.core import StepResult
from grasp_stabilizer.shared.config import Config
from grasp_stabilizer.shared.units import length_mm_to_model


class Firm:
    """Holds ``u = -firm_squeeze_mm`` (model units: negative = shorter = tighter) on every muscle."""

    def __init__(self, cfg: Config):
        u = float(length_mm_to_model(-cfg.baselines.firm_squeeze_mm))
        self.u = np.clip(np.full(cfg.hand.n_muscles, u), cfg.limits.u_min, cfg.limits.u_max)

    def reset(self) -> None:
        pass

    def step(self, s_t: Any, i_t: Any, s_keep: Any, u_sent: Any = None) -> StepResult:
        t0 = time.perf_counter()
        return StepResult.model_free(self.u.copy(), t0)

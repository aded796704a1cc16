"""A constant squeeze shaped per channel (``firm-shaped``, no model): each tendon its own level,
``controllers.firm-shaped.levels_mm``, throughout. The firm curve squeezes every channel the same;
a user who tries a few shapes (the fingers harder than the thumb, say) before reaching for a
stabilizer finds this one. Its settings are chosen per tool on tuning seeds (docs/method.md)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from pydantic import Field

from grasp_stabilizer.services.optimizer.engine.core import StepResult
from grasp_stabilizer.shared.contracts.config import Config
from grasp_stabilizer.shared.contracts.controllers import ControllerSettings, ControllerSpec, settings_for
from grasp_stabilizer.shared.contracts.errors import ConfigError
from grasp_stabilizer.shared.contracts.units import length_mm_to_model

#: This file's controller, as the registry reads it from the source without importing the file
#: (literals only: shared/contracts/controllers.py).
CONTROLLER = ControllerSpec(
    name="firm-shaped",
    impl="FirmShaped",
    summary="a constant squeeze shaped per channel (controllers.firm-shaped.levels_mm), throughout; no model",
    needs_model=False,
    timed=False,
    conditions={"firm-shaped": None},
    colours={"firm-shaped": "#c49c94"},
    settings="Settings",
    order=50,
)


class Settings(ControllerSettings):
    """``controllers.firm-shaped``: the squeeze of each channel."""

    levels_mm: list[float] = Field(
        default_factory=list,
        description="Squeeze of each channel (its muscles this much shorter than the grasp posture), mm; one per channel "
        "of the hand. Empty: every channel uniform_mm.",
    )
    uniform_mm: float = Field(4.0, ge=0, le=20, description="The squeeze of every channel when levels_mm is empty, mm.")


class FirmShaped:
    """Holds ``u = -levels_mm`` (model units, clipped to [u_min, u_max]) channel by channel."""

    def __init__(self, cfg: Config):
        st: Settings = settings_for(cfg, "firm-shaped")
        m = cfg.hand.n_muscles
        levels = np.array(st.levels_mm if st.levels_mm else [st.uniform_mm] * m, dtype=np.float64)
        if levels.shape != (m,) or not np.all(np.isfinite(levels)) or np.any(levels < 0) or np.any(levels > 20):
            raise ConfigError(
                f"invalid configuration: controllers.firm-shaped.levels_mm: {len(st.levels_mm)} levels for the hand's "
                f"{m} channels, each 0-20 mm (got {st.levels_mm})"
            )
        self.u = np.clip(np.array([length_mm_to_model(-x) for x in levels]), cfg.limits.u_min, cfg.limits.u_max)

    def reset(self) -> None:
        pass

    def step(self, s_t: Any, i_t: Any, s_keep: Any, u_sent: Any = None) -> StepResult:
        t0 = time.perf_counter()
        return StepResult.model_free(self.u.copy(), t0)

"""A plug-in, exactly as docs/extending.md writes one: a toy controller and a toy task, in one
module named in the config's ``plugins`` (every process imports it at start)."""

from __future__ import annotations

import time

import numpy as np

from grasp_stabilizer.services.optimizer.engine.core import StepResult
from grasp_stabilizer.services.sim_hand.tasks import register as register_task
from grasp_stabilizer.services.sim_hand.tasks.hammer import Hammer
from grasp_stabilizer.shared.controllers import ControllerSpec, register


class Squeeze:
    """A controller: always 2 mm tighter than the grasp posture (u = -0.2), no model."""

    def __init__(self, cfg):  # type: ignore[no-untyped-def]
        self.m = cfg.hand.n_muscles

    def reset(self) -> None:
        pass

    def step(self, s_t, i_t, s_keep, u_sent=None) -> StepResult:  # type: ignore[no-untyped-def]
        t0 = time.perf_counter()
        return StepResult(
            u_next=np.full(self.m, -0.2),
            u_seq=None,
            l_opt=None,
            l_opt_initial=None,
            epochs_run=0,
            elapsed_ms=(time.perf_counter() - t0) * 1e3,
            flops=0,
        )


register(
    ControllerSpec(
        "squeeze",
        "tests.plugins.toy:Squeeze",
        "2 mm tighter than the grasp, always",
        needs_model=False,
        conditions={"squeeze": None},
        colours={"squeeze": "#ff7f0e"},
    )
)


class Tap(Hammer):
    """A task: light taps - the hammer's scene, a short quick stroke."""

    name = "tap"
    tool = {**Hammer.tool, "amplitude_m": 0.03, "period_s": 0.5}
    trial_s = 20.0
    order = 50


register_task(Tap())

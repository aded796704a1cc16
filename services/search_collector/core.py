"""Random search behaviour (paper §III-C): the pure core, no zenoh.

Variable Search::

    du = C_rand * sin(C_time * t)        # t in control steps
    u  = u + Random(-|du|, |du|)         # uniform, per muscle
    u  = clip(u, u_min, u_max)

Constant Search uses ``du = C_rand`` at every step. Variable Search passes through phases where
``u`` barely moves, which gives the model the data of "keep the command constant", the best action
when nothing disturbs the grasp; Constant Search never shows it that.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from grasp_stabilizer.shared.contracts.config import LimitsConfig, SearchConfig


class RandomSearch:
    """Generates the search's command sequence ``u_t`` (model units), seeded and clipped."""

    def __init__(self, search: SearchConfig, limits: LimitsConfig, n_muscles: int, seed: int | None = None):
        self.cfg = search
        self.u_min, self.u_max = limits.u_min, limits.u_max
        self.n_muscles = n_muscles
        self.rng = np.random.default_rng(search.seed if seed is None else seed)
        self.u = np.zeros(n_muscles)  # starts at the feedforward posture l_target_0
        self.t = 0

    def step_size(self, t: int) -> float:
        """The bound ``|du|`` on the per-step change at step ``t``."""
        if self.cfg.mode == "constant":
            return self.cfg.c_rand
        return self.cfg.c_rand * abs(float(np.sin(self.cfg.c_time_per_step * t)))

    def next(self) -> NDArray[np.float64]:
        """The command for the current step; advances the step counter."""
        du = self.step_size(self.t)
        self.u = np.clip(self.u + self.rng.uniform(-du, du, size=self.n_muscles), self.u_min, self.u_max)
        self.t += 1
        return self.u.copy()

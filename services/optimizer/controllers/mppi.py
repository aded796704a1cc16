"""The sampling baseline (``mppi``): a model-predictive path integral optimiser over the same
learned model and the same ``L_opt`` as the stabilizer, with a comparable per-step budget of
candidate evaluations (``samples * iters`` against the stabilizer's 26 + 10 * 13 = 156), and the
same rule that the first step is the command already sent."""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np
from pydantic import Field

from grasp_stabilizer.services.optimizer.engine.core import StepResult
from grasp_stabilizer.services.optimizer.engine.objective import LOptObjective
from grasp_stabilizer.shared.contracts.config import Config
from grasp_stabilizer.shared.contracts.controllers import ControllerSettings, ControllerSpec, settings_for
from grasp_stabilizer.shared.model.predictive_model import FoldedNetwork

#: This file's controller, as the registry reads it from the source without importing the file
#: (literals only: shared/contracts/controllers.py).
CONTROLLER = ControllerSpec(
    name="mppi",
    impl="MPPI",
    summary="sampling (MPPI) over the same model and L_opt",
    conditions={"mppi": "variable"},
    settings="Settings",
    colours={"mppi": "#9467bd"},
    order=90,
)


class Settings(ControllerSettings):
    """``controllers.mppi``: the sampler's budget and shape."""

    samples: int = Field(40, ge=1, description="Sampled sequences per iteration.")
    iters: int = Field(
        4, ge=1, description="Iterations per control step (samples x iters ~ the stabilizer's 156 candidate evaluations)."
    )
    temperature: float = Field(0.5, gt=0, description="Temperature of the exponential weights, in L_opt units.")
    sigma: float = Field(0.15, gt=0, description="Std of the sampling noise, model units (1.5 mm).")


class MPPI:
    """Sampling optimiser over ``L_opt``; keeps its mean sequence between steps (shifted)."""

    def __init__(
        self,
        net: FoldedNetwork,
        cfg: Config,
        rng: np.random.Generator | int | None = 0,
        objective_factory: Callable[[int, Config], Any] | None = None,
    ):
        st = settings_for(cfg, "mppi")
        h = net.header
        self.cfg = cfg
        self.T, self.m = h.horizon_T, h.n_muscles
        self.u_min, self.u_max = cfg.limits.u_min, cfg.limits.u_max
        self.K, self.iters, self.lam, self.sigma = st.samples, st.iters, st.temperature, st.sigma
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        # from the one factory in the service: on the configured device, as the stabilizer's
        self.objective = (
            objective_factory(self.K + 1, cfg) if objective_factory else LOptObjective.for_config(net, cfg, self.K + 1)
        )
        self.dtype = net.A_u.dtype
        self.mean = np.zeros((self.T, self.m))
        self.step_index = 0

    def reset(self) -> None:
        self.mean = np.zeros((self.T, self.m))
        self.step_index = 0

    def step(self, s_t, i_t, s_keep, u_sent=None) -> StepResult:  # type: ignore[no-untyped-def]
        t0 = time.perf_counter()
        if u_sent is None:
            u_sent = self.mean[1] if self.step_index > 0 else np.zeros(self.m)
        obj = self.objective
        u_sent = obj.begin_step(s_t, i_t, s_keep, u_sent, self.u_min, self.u_max)
        mean = np.concatenate([self.mean[1:], self.mean[-1:]])  # warm start, shifted one step
        mean[0] = u_sent
        l_initial = float(obj.evaluate(mean.reshape(1, -1).astype(self.dtype))[0])
        best_u, best_l = mean.copy(), l_initial
        for _ in range(self.iters):
            noise = self.rng.normal(0.0, self.sigma, size=(self.K, self.T, self.m))
            noise[:, 0, :] = 0.0  # the first step is already on its way
            U = np.clip(mean[None] + noise, self.u_min, self.u_max)
            U[0] = mean  # the current mean is always a candidate
            losses = obj.evaluate(U.reshape(self.K, -1).astype(self.dtype)).astype(np.float64)
            k = int(np.argmin(losses))
            if losses[k] < best_l:
                best_l, best_u = float(losses[k]), U[k].copy()
            w = np.exp(-(losses - losses.min()) / self.lam)
            mean = np.clip(np.tensordot(w / w.sum(), U, axes=1), self.u_min, self.u_max)
            mean[0] = u_sent
        l_mean = float(obj.evaluate(mean.reshape(1, -1).astype(self.dtype))[0])
        if l_mean <= best_l:
            best_u, best_l = mean, l_mean
        self.mean = best_u
        self.step_index += 1
        return StepResult(
            u_next=best_u[1].copy(),
            u_seq=best_u.copy(),
            l_opt=best_l,
            l_opt_initial=l_initial,
            epochs_run=self.iters,
            elapsed_ms=(time.perf_counter() - t0) * 1e3,
            flops=obj.flops_per_row() * obj.n_forward_rows,
            info={"candidates": obj.n_forward_rows},
        )

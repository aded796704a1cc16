"""The adaptive stabilizer: the project's best, built on the paper's optimiser (``adaptive``).

Three things beyond the paper, each chosen by measurement (docs/results.md):

* its model has seen the task: the experiment trains it on the static Variable Search mixed with
  search during the task motion (``search.task_*``);
* it adapts online: it keeps a rolling window of what the hand did (``adapt.window_steps``) and,
  every ``adapt.every_steps``, the optimizer node asks the trainer to fine-tune the model on it;
  the fine-tune is kept only if it predicts the newest held-out steps better, and is swapped in
  under the running controller (:meth:`use_model`: the plan and the random stream go on);
* it aims at a risk-aware target: the model's recent prediction errors ``r`` (what came minus what
  it predicted, T steps back) show how far the contact state strays from the prediction. Under
  the asymmetric ``L_grasp`` (``C_loss`` x where the state falls below ``s_keep``), the best
  prediction to aim at is not ``s_keep`` but ``s_keep + mu``, per element
  ``mu = argmin_mu sum_k w(mu + r_k) (mu + r_k)^2``: the expected ``L_grasp`` under those errors is
  lowest there. Where the model is sure, ``mu ~ 0`` and this is the paper's stabilizer; where the
  task shakes the contact state, it aims higher, i.e. grips before the loss comes.

``C_min`` is ``controllers.adaptive.c_min`` (0 by default: the paper's 0.1 taxes every squeeze).
"""

from __future__ import annotations

from collections import deque
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from grasp_stabilizer.services.optimizer.engine.core import GraspStabilizer, StepJob, StepResult
from grasp_stabilizer.shared.contracts.config import Config
from grasp_stabilizer.shared.contracts.controllers import ControllerSettings, ControllerSpec, settings_for
from grasp_stabilizer.shared.model.predictive_model import FoldedNetwork

#: This file's controllers, as the registry reads it from the source without importing the file
#: (literals only: shared/contracts/controllers.py).
CONTROLLERS = (
    ControllerSpec(
        name="adaptive",
        impl="AdaptiveStabilizer",
        summary="the project's best: the paper's optimiser over a model that saw the task, fine-tuned online, aiming at a risk-aware target",
        conditions={"adaptive": "task"},
        settings="Settings",
        colours={"adaptive": "#ff7f0e"},
        order=20,
    ),
    ControllerSpec(
        name="adaptive-frozen",
        impl="FrozenAdaptive",
        summary="the adaptive stabilizer without its online fine-tunes (the ablation)",
        conditions={"adaptive-frozen": "task"},
        settings="Settings",
        section="adaptive",
        colours={"adaptive-frozen": "#e6b800"},
        order=21,
    ),
)


def risk_offset(residuals: NDArray[np.float64], c_loss: float) -> NDArray[np.float64]:
    """Per element, ``mu = argmin sum_k w(mu + r_k)(mu + r_k)^2`` with ``w = C_loss`` below zero,
    1 above (an expectile of ``-r``). ``residuals (K, dim)``.

    In closed form: with ``x = -r`` sorted, the derivative on the interval ``[x_(j), x_(j+1)]`` is
    linear, ``(j mu - S_j) + C_loss ((K - j) mu - (S_K - S_j))`` (``S_j``: the sum of the j smallest),
    so its zero there is ``mu_j = (S_j + C_loss (S_K - S_j)) / (j + C_loss (K - j))``; the answer is
    the mu_j of the interval where the derivative crosses zero (it rises with mu). One sort a
    column instead of a 40-step bisection: ~20x faster at 1000 x 13, and exact."""
    r = np.asarray(residuals, dtype=np.float64)
    if r.size == 0:
        return np.zeros(r.shape[1] if r.ndim == 2 else 0)
    x = np.sort(-r, axis=0)
    K, D = x.shape
    S = np.zeros((K + 1, D))
    np.cumsum(x, axis=0, out=S[1:])
    j = np.arange(K + 1, dtype=np.float64)[:, None]
    mu = (S + c_loss * (S[-1] - S)) / (j + c_loss * (K - j))
    # the interval: how many sorted points the derivative is still negative at (it rises with mu)
    g = (j[1:] * x - S[1:]) + c_loss * ((K - j[1:]) * x - (S[-1] - S[1:]))
    return mu[np.count_nonzero(g < 0.0, axis=0), np.arange(D)]


def risk_offset_newton(
    residuals: NDArray[np.float64], c_loss: float, start: NDArray[np.float64] | None = None, max_iter: int = 30
) -> NDArray[np.float64]:
    """:func:`risk_offset` by Newton's method from ``start`` (the previous step's offset: the
    controller's target moves little from step to step). The objective is a convex piecewise
    quadratic in each element, so each Newton step lands on the minimiser of the quadratic piece
    it is on, and once the pieces stop changing the answer is exact: from the previous offset that
    takes 1-3 passes over the residuals, against a sort a column. Not settled in ``max_iter``
    passes: the closed form."""
    r = np.asarray(residuals, dtype=np.float64)
    mu = np.zeros(r.shape[1]) if start is None else np.array(start, dtype=np.float64)
    d = np.empty_like(r)
    for _ in range(max_iter):
        np.add(r, mu, out=d)
        w = np.where(d < 0.0, c_loss, 1.0)
        step = np.einsum("kd,kd->d", w, d) / w.sum(axis=0)
        mu -= step
        if np.all(np.abs(step) <= 1e-13 * (1.0 + np.abs(mu))):
            return mu
    return risk_offset(r, c_loss)


def risk_offset_bisection(residuals: NDArray[np.float64], c_loss: float, iters: int = 40) -> NDArray[np.float64]:
    """The same minimiser by bisection on the monotone derivative (the reference the closed form is
    tested against; it was the controller's own until 2026-12-17 and cost ~2 ms a step)."""
    r = np.asarray(residuals, dtype=np.float64)
    span = float(np.max(np.abs(r))) + 1e-9 if r.size else 0.0
    lo, hi = np.full(r.shape[1], -span), np.full(r.shape[1], span)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        d = mid + r
        g = np.sum(np.where(d < 0.0, c_loss, 1.0) * d, axis=0)  # half the derivative; rises with mu
        below = g < 0.0
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    return 0.5 * (lo + hi)


class Settings(ControllerSettings):
    """``controllers.adaptive``: its risk-aware target and its objective (the fine-tunes' schedule and
    training are the service's ``adapt`` section: any controller that adapts gets them)."""

    robust_target: bool = Field(
        True,
        description="Aim the adaptive stabilizer at the risk-aware target: s_keep shifted, per element, by the offset that minimises the asymmetric L_grasp under the model's recent prediction errors (where the model errs, aim where an error costs less).",
    )
    residual_steps: int = Field(
        100, ge=10, description="Recent prediction errors (T-step windows) the risk-aware target is computed from."
    )
    c_min: float = Field(
        0.0,
        ge=0,
        description="C_min of the adaptive stabilizer (the paper's 0.1 taxes every squeeze; settled by measurement, docs/results.md).",
    )


class AdaptiveStabilizer(GraspStabilizer):
    """The paper's optimiser with online adaptation and a risk-aware target (see the module doc)."""

    adapts = True  # the optimizer node runs the fine-tune loop for controllers that say so

    @staticmethod
    def configure(cfg: Config) -> Config:
        """The config this controller (and its objective) runs under: ``C_min`` from its settings."""
        c_min = settings_for(cfg, "adaptive").c_min
        return cfg.model_copy(update={"stabilizer": cfg.stabilizer.model_copy(update={"c_min": c_min})})

    def __init__(
        self,
        net: FoldedNetwork,
        cfg: Config,
        rng: np.random.Generator | int | None = 0,
        objective_factory: Callable[[int, Config], Any] | None = None,
    ):
        super().__init__(net, cfg, rng, objective_factory)
        cfg = self.cfg  # as configure() made it
        self.net = net
        ac = cfg.adapt
        self.ac = ac
        self.settings: Settings = settings_for(cfg, "adaptive")
        self.history: deque[tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]] = deque(maxlen=ac.window_steps)
        self.residuals: deque[NDArray[np.float64]] = deque(maxlen=self.settings.residual_steps)
        # the same windows in one array, oldest overwritten (the offset does not depend on their order)
        self._res = np.empty((self.settings.residual_steps * self.T, cfg.hand.contact_dim))
        self._res_n = 0
        self.offset = np.zeros(cfg.hand.contact_dim)

    def use_model(self, net: FoldedNetwork, objective_factory: Callable[[int, Config], Any] | None = None) -> None:
        super().use_model(net, objective_factory)
        self.net = net

    def reset(self, u_prev: NDArray[Any] | None = None) -> None:
        super().reset(u_prev)
        self.history.clear()
        self.residuals.clear()
        self._res_n = 0
        self.offset = np.zeros_like(self.offset)

    def due(self) -> bool:
        """Whether a fine-tune is due now (every ``adapt.every_steps`` once ``adapt.min_steps`` are in)."""
        k = self.step_index
        return k >= self.ac.min_steps and k % self.ac.every_steps == 0 and len(self.history) >= self.ac.min_steps

    def window(self) -> tuple[list[list[float]], list[list[float]], list[list[float]]]:
        """The rolling window (s, i, u_applied rows, oldest first) a fine-tune learns from."""
        rows = list(self.history)
        return [r[0].tolist() for r in rows], [r[1].tolist() for r in rows], [r[2].tolist() for r in rows]

    def prepare(
        self, s_t: Any, i_t: Any, s_keep: Any, u_sent: Any | None = None, noise: NDArray[np.float64] | None = None
    ) -> StepJob:
        """The window and the model's recent errors grow by this step; the search aims at the
        risk-aware target (``s_keep`` + offset) instead of ``s_keep``. (A hook of the base step, so
        that this controller is batched with other hands like the plain stabilizer.)"""
        s = np.asarray(s_t, dtype=np.float64)
        i = np.asarray(i_t, dtype=np.float64)
        u = np.zeros(self.m) if u_sent is None else np.asarray(u_sent, dtype=np.float64)
        self.history.append((s, i, u))
        T = self.T
        if len(self.history) > T:
            # the prediction made T steps back, with the commands that were then applied, against what came
            h = [self.history[k] for k in range(-T - 1, 0)]  # no copy of the whole window per step
            pred = np.asarray(self.net.predict(h[0][0], h[0][1], np.stack([x[2] for x in h[:-1]])), dtype=np.float64)
            err = np.stack([x[0] for x in h[1:]]) - pred
            self.residuals.append(err)
            slot = (self._res_n % self.settings.residual_steps) * T
            self._res[slot : slot + T] = err
            self._res_n += 1
        target = np.asarray(s_keep, dtype=np.float64)
        if self.settings.robust_target and len(self.residuals) >= 10:
            n = min(self._res_n, self.settings.residual_steps) * T
            self.offset = risk_offset_newton(self._res[:n], self.sc.c_loss, self.offset)
            target = target + self.offset
        return super().prepare(s, i, target, u_sent=u_sent, noise=noise)

    def finish(self, job: StepJob) -> StepResult:
        res = super().finish(job)
        res.info["target_offset_l1"] = float(np.sum(np.abs(self.offset)))
        return res


class FrozenAdaptive(AdaptiveStabilizer):
    """The adaptive stabilizer with online adaptation off (its model stays the one it started
    with): the ablation that shows what the fine-tunes themselves add (``adaptive-frozen``)."""

    adapts = False

"""The grasping stabilizer (paper §III-E) as a fast, pure numpy core: no zenoh, no rerun, no torch.

Per control step, with the predictive model f folded into a few matrices
(:class:`grasp_stabilizer.shared.predictive_model.FoldedNetwork`):

1. Initial batch: ``C_const`` constant sequences evenly spaced in [u_min, u_max] and ``C_opt``
   copies of the previous solution shifted one step (last step repeated) plus uniform noise in
   [-init_noise, init_noise]. (choice) The first step of every candidate is the command already
   sent, ``u_opt[t]``, and is never changed: it went out the step before.
2. ``L_opt`` of every candidate in one batched forward pass; the best becomes ``u_opt``.
3. ``C_epoch`` times: ``g = dL_opt/du_opt`` (analytic backward through the folded network, first
   step masked); ``C_batch`` candidates ``u_opt - gamma * g/||g||`` with gamma evenly spaced in
   [0, gamma_max], clipped to [u_min, u_max]; keep the best. gamma = 0 is among them, so L_opt
   never rises.
4. Return ``u_opt[t+1]``, the command to send now.

The objective (:class:`LOptObjective`) and the search over it (:class:`GraspStabilizer`) are
separate, so other optimisers (sampling baselines) can share the same model and loss.
Buffers are preallocated and reused: at the paper's sizes a step is a few dozen small BLAS calls.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from grasp_stabilizer.shared.config import Config
from grasp_stabilizer.shared.predictive_model import FoldedNetwork
from grasp_stabilizer.services.optimizer.checks import StabilizerInputError, check_step_inputs, check_vector
from grasp_stabilizer.services.optimizer.objective import LOptObjective

__all__ = ["GraspStabilizer", "LOptObjective", "StabilizerInputError", "StepResult", "check_step_inputs", "check_vector"]


@dataclass
class StepResult:
    """One stabilizer step: the command to send and what the optimiser saw."""

    u_next: NDArray[np.float64]  # u_opt[t+1], model units, the command to send now
    u_seq: NDArray[np.float64] | None  # u_opt[t..t+T-1], (T, n_muscles); None for a controller without a plan
    l_opt: float | None  # L_opt of u_seq; None for a controller without a model (reactive)
    l_opt_initial: float | None  # best L_opt among the initial candidates
    epochs_run: int
    elapsed_ms: float
    flops: int  # floating-point work of this step (matmuls, forward and backward)
    info: dict[str, Any] = field(default_factory=dict)


class GraspStabilizer:
    """The paper's optimiser: keeps ``s_keep`` by choosing ``u[t+1]`` every control step.

    State between steps is the previous solution ``u_opt[t-1..t+T-2]`` (zeros at t = 0).
    ``rng`` draws the candidates' noise; the same seed gives the same commands.
    """

    def __init__(self, net: FoldedNetwork, cfg: Config, rng: np.random.Generator | int | None = 0,
                 objective_factory: Callable[[int], Any] | None = None):
        """``objective_factory(max_batch)`` gives the objective (the optimizer service passes the
        one factory's, on the configured device); by default the numpy core's."""
        h = net.header
        if h.n_muscles != cfg.hand.n_muscles or h.contact_dim != cfg.hand.contact_dim or h.horizon_T != cfg.model.horizon_T:
            raise ValueError("model does not match the configured hand (n_muscles, contact_dim, T)")
        sc = cfg.stabilizer
        if net.A_u.dtype != np.dtype(sc.dtype):
            raise ValueError(f"network folded as {net.A_u.dtype}, config asks for {sc.dtype}")
        self.cfg = cfg
        self.sc = sc
        self.T, self.m = h.horizon_T, h.n_muscles
        self.u_min, self.u_max = cfg.limits.u_min, cfg.limits.u_max
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self.dtype = np.dtype(sc.dtype)
        n_init = sc.c_const + sc.c_opt
        batch = max(n_init, sc.c_batch)
        # on any device the algorithm below is unchanged: only the objective moves
        self.objective: Any = objective_factory(batch) if objective_factory else LOptObjective(net, sc.c_loss, sc.c_min, sc.c_adj, batch)
        self.device = getattr(self.objective, "device_name", "numpy")
        self._gammas = np.linspace(0.0, sc.gamma_max, sc.c_batch).astype(self.dtype)[:, None]
        self._const_levels = np.linspace(self.u_min, self.u_max, sc.c_const)
        self._U0 = np.empty((n_init, self.T * self.m), self.dtype)
        self._Ug = np.empty((sc.c_batch, self.T * self.m), self.dtype)
        self.u_prev = np.zeros((self.T, self.m))
        self.step_index = 0

    def use_model(self, net: FoldedNetwork, objective_factory: Callable[[int], Any] | None = None) -> None:
        """Swap the model under a running controller (online adaptation): the previous solution,
        the step count and the random stream go on, so a swap does not restart the plan."""
        h = net.header
        if h.n_muscles != self.m or h.horizon_T != self.T or h.contact_dim != self.cfg.hand.contact_dim:
            raise ValueError("the new model does not match the running one (n_muscles, contact_dim, T)")
        sc = self.sc
        batch = max(sc.c_const + sc.c_opt, sc.c_batch)
        self.objective = objective_factory(batch) if objective_factory else LOptObjective(net, sc.c_loss, sc.c_min, sc.c_adj, batch)

    def reset(self, u_prev: NDArray[Any] | None = None) -> None:
        """Forget the previous solution (start of a new trial)."""
        self.u_prev = np.zeros((self.T, self.m)) if u_prev is None else np.array(u_prev, dtype=np.float64)
        self.step_index = 0

    def initial_candidates(self, u_sent: NDArray[np.float64], noise: NDArray[np.float64]) -> NDArray[Any]:
        """The initial batch ``(C_const + C_opt, T, m)``: constants, then shifted previous + noise."""
        sc = self.sc
        U = self._U0.reshape(-1, self.T, self.m)
        U[: sc.c_const] = self._const_levels[:, None, None]
        shifted = np.concatenate([self.u_prev[1:], self.u_prev[-1:]], axis=0)
        U[sc.c_const :] = shifted[None] + noise
        if sc.fix_first_step:
            U[:, 0, :] = u_sent
        np.clip(U, self.u_min, self.u_max, out=U)
        return U

    def draw_noise(self) -> NDArray[np.float64]:
        """The noise of the shifted candidates for one step, ``(C_opt, T, m)``; first step zero."""
        sc = self.sc
        noise = self.rng.uniform(-sc.init_noise, sc.init_noise, size=(sc.c_opt, self.T, self.m))
        if sc.fix_first_step:
            noise[:, 0, :] = 0.0
        return noise

    def step(
        self,
        s_t: Any,
        i_t: Any,
        s_keep: Any,
        u_sent: Any | None = None,
        noise: NDArray[np.float64] | None = None,
    ) -> StepResult:
        """Optimise ``u[t..t+T-1]`` for state ``(s_t, i_t)`` and return ``u_opt[t+1]``.

        ``u_sent`` is the command already in effect for this step (default: the previous
        solution's ``u[t]``); pass what the hand really applied when it was clamped on the way.
        ``noise`` overrides the random draw (tests use it to compare implementations).
        """
        t0 = time.perf_counter()
        if u_sent is None:
            u_sent = self.u_prev[1] if self.step_index > 0 else np.zeros(self.m)
        obj = self.objective
        u_sent = obj.begin_step(s_t, i_t, s_keep, u_sent, self.u_min, self.u_max)
        if noise is None:
            noise = self.draw_noise()

        U0 = self.initial_candidates(u_sent, noise).reshape(self._U0.shape)
        losses = obj.evaluate(U0)
        b = int(np.argmin(losses))
        best_l = float(losses[b])
        l_initial = best_l
        u_opt = U0[b].copy()
        g = obj.gradient(b) if self.sc.c_epoch > 0 else None
        epochs = 0
        for epoch in range(self.sc.c_epoch):
            assert g is not None
            if self.sc.fix_first_step:
                g[: self.m] = 0.0  # u_opt[t] is already on its way to the hand
            norm = float(np.sqrt(np.dot(g, g)))
            epochs = epoch + 1
            if not np.isfinite(norm) or norm == 0.0:
                break  # no descent direction: every gamma gives u_opt itself
            Ug = self._Ug
            g *= 1.0 / norm
            np.multiply(self._gammas, g, out=Ug)
            np.subtract(u_opt, Ug, out=Ug)
            np.minimum(Ug, self.u_max, out=Ug)  # clip, as two ufuncs: np.clip's wrapper costs more
            np.maximum(Ug, self.u_min, out=Ug)
            losses = obj.evaluate(Ug)
            b = int(np.argmin(losses))
            # argmin keeps the first of equal values, i.e. gamma = 0 on a tie: L_opt never rises.
            best_l = float(losses[b])
            u_opt = Ug[b].copy()
            if epoch + 1 < self.sc.c_epoch:
                g = obj.gradient(b)

        u_seq = u_opt.astype(np.float64).reshape(self.T, self.m)
        self.u_prev = u_seq
        self.step_index += 1
        flops = obj.flops_per_row() * (obj.n_forward_rows + obj.n_backward)
        return StepResult(
            u_next=u_seq[1].copy() if self.T > 1 else u_seq[0].copy(),
            u_seq=u_seq,
            l_opt=best_l,
            l_opt_initial=l_initial,
            epochs_run=epochs,
            elapsed_ms=(time.perf_counter() - t0) * 1e3,
            flops=flops,
        )

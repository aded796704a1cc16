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
from typing import Any

import numpy as np
from numpy.typing import NDArray

from grasp_stabilizer.shared.config import Config
from grasp_stabilizer.shared.predictive_model import FoldedNetwork


class StabilizerInputError(ValueError):
    """A state passed to the stabilizer is malformed or not finite; no command is produced."""


def _check_vector(name: str, x: Any, dim: int) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (dim,):
        raise StabilizerInputError(f"{name} must have shape ({dim},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = np.flatnonzero(~np.isfinite(a)).tolist()
        raise StabilizerInputError(f"{name} holds non-finite values at indices {bad}; refusing to command the hand")
    return a


def check_step_inputs(h: Any, s_t: Any, i_t: Any, s_keep: Any, u_sent: Any, u_min: float, u_max: float) -> tuple[NDArray[np.float64], ...]:
    """A step's inputs validated against the model header ``h`` (misshapen or non-finite raises
    :class:`StabilizerInputError`); ``u_sent`` clipped to the limits."""
    return (_check_vector("s_t", s_t, h.contact_dim), _check_vector("i_t", i_t, h.control_dim),
            _check_vector("s_keep", s_keep, h.contact_dim), np.clip(_check_vector("u_sent", u_sent, h.n_muscles), u_min, u_max))


class LOptObjective:
    """``L_opt`` over candidate sequences, with its input gradient, for one bound state.

    ``bind(s_t, i_t, s_keep)`` fixes the state; ``evaluate(U)`` takes ``U (B, T*m)`` (flattened
    step-major ``u_seq``) and returns ``L_opt (B,)``, keeping activations so that
    ``gradient(b)`` can backpropagate candidate ``b`` without another forward pass.

    Folded for speed: the output layer is pre-scaled by 1/sqrt(T) and shifted by ``s_keep`` at
    bind time, so the network emits ``d = (s_pred - s_keep)/sqrt(T)`` directly, and
    ``L_grasp = sum(d^2) + (C_loss - 1) * sum(min(d, 0)^2)``; the two ``u`` penalties are one
    quadratic form ``u^T Q u`` with ``Q = C_min I + C_adj D^T D`` (D: step differences).
    """

    def __init__(self, net: FoldedNetwork, c_loss: float, c_min: float, c_adj: float, max_batch: int):
        h = net.header
        self.net = net
        self.T, self.m, self.n_s = h.horizon_T, h.n_muscles, h.contact_dim
        self.c_loss, self.c_min, self.c_adj = float(c_loss), float(c_min), float(c_adj)
        dt = net.A_u.dtype
        self.dtype = dt
        n_u = self.T * self.m
        widths = [net.A_u.shape[1]] + [a.shape[1] for a in net.hidden_AT]
        self._t = [np.empty((max_batch, w), dt) for w in widths]  # tanh activations per layer
        self._d = np.empty((max_batch, h.output_dim), dt)
        self._neg = np.empty((max_batch, h.output_dim), dt)
        self._uq = np.empty((max_batch, n_u), dt)
        self._c1 = np.empty(widths[0], dt)
        scale = 1.0 / np.sqrt(self.T)
        self._out_AT = np.ascontiguousarray(net.out_AT * scale, dtype=dt)
        self._out_c = np.empty(h.output_dim, dt)
        D = np.zeros(((self.T - 1) * self.m, n_u))
        for k in range((self.T - 1) * self.m):
            D[k, k], D[k, k + self.m] = 1.0, -1.0
        self.Q = np.ascontiguousarray(self.c_min * np.eye(n_u) + self.c_adj * D.T @ D, dtype=dt)
        self._U: NDArray[Any] | None = None
        self._B = 0
        self.n_forward_rows = 0  # candidates evaluated since the last reset (for FLOP accounting)
        self.n_backward = 0

    def bind(self, s_t: NDArray[Any], i_t: NDArray[Any], s_keep: NDArray[Any]) -> None:
        si = np.concatenate([s_t, i_t]).astype(self.dtype)
        # The (s_t, i_t) part of the first layer is the same for every candidate: once per step.
        np.add(si @ self.net.A_si, self.net.c_first, out=self._c1)
        keep = np.tile(np.asarray(s_keep, dtype=np.float64), self.T)
        self._out_c[:] = (self.net.out_c - keep) / np.sqrt(self.T)

    def evaluate(self, U: NDArray[Any]) -> NDArray[Any]:
        """``L_opt`` for each row of ``U (B, T*m)``."""
        B = U.shape[0]
        net = self.net
        t = self._t[0][:B]
        np.dot(U, net.A_u, out=t)
        t += self._c1
        np.tanh(t, out=t)
        for k, (A, c) in enumerate(zip(net.hidden_AT, net.hidden_c)):
            nxt = self._t[k + 1][:B]
            np.dot(t, A, out=nxt)
            nxt += c
            np.tanh(nxt, out=nxt)
            t = nxt
        d = self._d[:B]
        np.dot(t, self._out_AT, out=d)
        d += self._out_c
        neg = self._neg[:B]
        np.minimum(d, 0.0, out=neg)
        loss = np.einsum("ij,ij->i", d, d)
        loss += (self.c_loss - 1.0) * np.einsum("ij,ij->i", neg, neg)
        uq = self._uq[:B]
        np.dot(U, self.Q, out=uq)
        loss += np.einsum("ij,ij->i", uq, U)
        self._U, self._B = U, B
        self.n_forward_rows += B
        return loss

    def gradient(self, b: int) -> NDArray[Any]:
        """``dL_opt/du`` (flattened) at candidate ``b`` of the last :meth:`evaluate`."""
        assert self._U is not None and 0 <= b < self._B
        net = self.net
        # dL/dd = 2 (d + (C_loss - 1) min(d, 0)); the factor 2 is applied once at the end
        delta = self._neg[b] * (self.c_loss - 1.0)
        delta += self._d[b]
        g_t = self._out_AT @ delta
        for k in range(len(net.hidden_AT), -1, -1):
            tk = self._t[k][b]
            g_a = g_t - (g_t * tk) * tk  # tanh' = 1 - t^2
            g_t = (net.hidden_AT[k - 1] if k > 0 else net.A_u) @ g_a
        g_t += self._uq[b]  # Q u, from the forward pass
        g_t *= 2.0
        self.n_backward += 1
        return g_t

    def begin_step(self, s_t: Any, i_t: Any, s_keep: Any, u_sent: Any, u_min: float, u_max: float) -> NDArray[np.float64]:
        """Validate a step's inputs (non-finite or misshapen state raises), bind the state, reset the
        work counters; returns ``u_sent`` clipped to the limits. Every optimiser over this
        objective starts its step here."""
        s_t, i_t, s_keep, u = check_step_inputs(self.net.header, s_t, i_t, s_keep, u_sent, u_min, u_max)
        self.n_forward_rows = self.n_backward = 0
        self.bind(s_t, i_t, s_keep)
        return u

    def flops_per_row(self) -> int:
        """Multiply-add FLOPs of one candidate's forward pass (the backward costs the same)."""
        n = self.net
        mats = [n.A_u, *n.hidden_AT, n.out_AT, self.Q]
        return int(sum(2 * a.shape[0] * a.shape[1] for a in mats))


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

    def __init__(self, net: FoldedNetwork, cfg: Config, rng: np.random.Generator | int | None = 0):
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
        from grasp_stabilizer.services.optimizer.torch_objective import TorchLOptObjective, resolve_device

        self.device = resolve_device(sc.device)
        if self.device == "numpy":
            self.objective: Any = LOptObjective(net, sc.c_loss, sc.c_min, sc.c_adj, max(n_init, sc.c_batch))
        else:  # the same objective on a torch device (a GPU): the algorithm below is unchanged
            self.objective = TorchLOptObjective(net, sc.c_loss, sc.c_min, sc.c_adj, max(n_init, sc.c_batch), self.device)
        self._gammas = np.linspace(0.0, sc.gamma_max, sc.c_batch).astype(self.dtype)[:, None]
        self._const_levels = np.linspace(self.u_min, self.u_max, sc.c_const)
        self._U0 = np.empty((n_init, self.T * self.m), self.dtype)
        self._Ug = np.empty((sc.c_batch, self.T * self.m), self.dtype)
        self.u_prev = np.zeros((self.T, self.m))
        self.step_index = 0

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

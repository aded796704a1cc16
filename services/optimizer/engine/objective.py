"""``L_opt`` as a numpy objective over candidate sequences (the fast single-thread CPU core).

:class:`LOptObjective` is what the model-based controllers optimise; the same interface runs on a
torch device in :mod:`grasp_stabilizer.services.optimizer.engine.torch_objective`, and
:func:`grasp_stabilizer.services.optimizer.service.factory.make_objective` picks one of the two.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from grasp_stabilizer.services.optimizer.engine import holding
from grasp_stabilizer.services.optimizer.engine.checks import check_step_inputs, keep_of, penalty_matrix, per_step_of
from grasp_stabilizer.shared.model.predictive_model import FoldedNetwork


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

    def __init__(
        self,
        net: FoldedNetwork,
        c_loss: float,
        c_min: float,
        c_adj: float,
        max_batch: int,
        weight_per: str = "element",
        keep_map: NDArray[Any] | None = None,
    ):
        """``weight_per``: where ``L_grasp``'s ``C_loss`` applies - ``element`` (each sensor below
        ``s_keep``: the project's reading) or ``step`` (a whole predicted step, when its summed
        deviation is below: the paper's text, ``w_i`` per time step). ``keep_map (n_o, n_s)``: the
        map of a step's ``s_keep`` to the network's extended output (the holding term,
        :mod:`.holding`: ``net`` is then the augmented network); None: the output is ``s``."""
        self.per_step = per_step_of(weight_per)
        h = net.header
        self.net = net
        self.T, self.m, self.n_s = h.horizon_T, h.n_muscles, h.contact_dim
        self.keep_map = None if keep_map is None else np.asarray(keep_map, dtype=np.float64)
        n_out = net.out_AT.shape[1]
        self.n_o = n_out // self.T  # output elements per step: s, and the holding rows if any
        if n_out != self.T * (self.n_s if self.keep_map is None else len(self.keep_map)):
            raise ValueError(f"the network emits {n_out} values, not T x {self.n_s if keep_map is None else len(keep_map)}")
        self.c_loss, self.c_min, self.c_adj = float(c_loss), float(c_min), float(c_adj)
        dt = net.A_u.dtype
        self.dtype = dt
        n_u = self.T * self.m
        widths = [net.A_u.shape[1]] + [a.shape[1] for a in net.hidden_AT]
        self._t = [np.empty((max_batch, w), dt) for w in widths]  # tanh activations per layer
        self._d = np.empty((max_batch, n_out), dt)
        self._neg = np.empty((max_batch, n_out), dt)
        self._uq = np.empty((max_batch, n_u), dt)
        self._c1 = np.empty(widths[0], dt)
        scale = 1.0 / np.sqrt(self.T)
        self._out_AT = np.ascontiguousarray(net.out_AT * scale, dtype=dt)
        self._out_c = np.empty(n_out, dt)
        self.Q = np.ascontiguousarray(penalty_matrix(self.T, self.m, self.c_min, self.c_adj), dtype=dt)
        self._U: NDArray[Any] | None = None
        self._B = 0
        self.n_forward_rows = 0  # candidates evaluated since the last reset (for FLOP accounting)
        self.n_backward = 0

    @classmethod
    def for_config(cls, net: FoldedNetwork, cfg: Any, max_batch: int) -> "LOptObjective":
        """``L_opt`` over ``net`` as ``cfg.stabilizer`` sets it, the holding term included."""
        sc = cfg.stabilizer
        net_o, keep_map = holding.for_objective(net, cfg)
        return cls(net_o, sc.c_loss, sc.c_min, sc.c_adj, max_batch, sc.weight_per, keep_map)

    def bind(self, s_t: NDArray[Any], i_t: NDArray[Any], s_keep: NDArray[Any]) -> None:
        si = np.concatenate([s_t, i_t]).astype(self.dtype)
        # The (s_t, i_t) part of the first layer is the same for every candidate: once per step.
        np.add(si @ self.net.A_si, self.net.c_first, out=self._c1)
        keep = np.tile(keep_of(self.keep_map, np.asarray(s_keep, dtype=np.float64)), self.T)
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
        if self.per_step:  # the whole step counts as below when its summed deviation is
            dv = d.reshape(B, self.T, self.n_o)
            np.multiply(dv, dv.sum(axis=2, keepdims=True) < 0.0, out=neg.reshape(B, self.T, self.n_o))
        else:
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

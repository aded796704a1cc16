"""``L_opt`` and its input gradient in torch, on any torch device (a CUDA GPU on the compute box).

The same objective as :class:`grasp_stabilizer.services.optimizer.engine.core.LOptObjective` and the same interface
(``begin_step``, ``evaluate``, ``gradient``), so :class:`GraspStabilizer` runs its unchanged
algorithm with the network on the GPU: candidates are built on the host (they are tiny), each
batch goes to the device once, and the gradient is the same analytic backward pass through the
folded tanh layers. At the paper's sizes (26 candidates, a 61-100-100-100-130 network) the numpy
core on one CPU thread is faster than a round trip to a GPU; the GPU pays off for larger batches
and networks, and when the CPU is needed for other things.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from grasp_stabilizer.services.optimizer.engine.checks import check_step_inputs, keep_of, penalty_matrix, per_step_of
from grasp_stabilizer.shared.model.devices import torch_device
from grasp_stabilizer.shared.model.predictive_model import FoldedNetwork


@lru_cache(maxsize=None)
def resolve_device(device: str) -> str:
    """The optimizer's device (``stabilizer.device``): ``numpy`` (the fast CPU core) as is;
    ``auto``: ``cuda`` when torch sees a GPU, else ``numpy``; any other string must be a torch
    device that exists (:func:`grasp_stabilizer.shared.model.devices.torch_device`)."""
    if device == "numpy":
        return device
    if device == "auto":
        try:
            return "cuda" if torch_device("auto") == "cuda" else "numpy"
        except ValueError:  # no torch at all: the numpy core needs none
            return "numpy"
    try:
        return torch_device(device)
    except ValueError as err:
        raise ValueError(f"stabilizer.device={device!r}: {err}") from None


class TorchLOptObjective:
    """:class:`LOptObjective` on a torch device (see the module doc). A stabilizer on it searches
    with :func:`torch_search`, many hands in one pass (``supports_batch``)."""

    supports_batch = True

    def __init__(
        self,
        net: FoldedNetwork,
        c_loss: float,
        c_min: float,
        c_adj: float,
        max_batch: int,
        device: str,
        weight_per: str = "element",
        keep_map: NDArray[Any] | None = None,
    ):
        import torch

        self.torch = torch
        h = net.header
        self.net = net
        self.device = torch.device(device)
        self.device_name = str(self.device)
        self.T, self.m, self.n_s = h.horizon_T, h.n_muscles, h.contact_dim
        self.c_loss = float(c_loss)
        self.per_step = per_step_of(weight_per)
        self.dtype = net.A_u.dtype
        tdt = torch.float32 if self.dtype == np.float32 else torch.float64
        self.tdt = tdt
        on = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=tdt, device=self.device)  # noqa: E731
        self.A_si, self.A_u, self.c_first = on(net.A_si), on(net.A_u), on(net.c_first)
        self.hidden = [(on(a), on(c)) for a, c in zip(net.hidden_AT, net.hidden_c)]
        self.out_AT = on(net.out_AT / np.sqrt(self.T))
        self.Q = on(penalty_matrix(self.T, self.m, c_min, c_adj))
        self.keep_map = None if keep_map is None else np.asarray(keep_map, dtype=np.float64)  # the holding term's (.holding)
        self._c1: Any = None
        self._out_c: Any = None
        self._acts: list[Any] = []
        self._d: Any = None
        self._uq: Any = None
        self._B = 0
        self.n_forward_rows = 0
        self.n_backward = 0

    def begin_step(self, s_t: Any, i_t: Any, s_keep: Any, u_sent: Any, u_min: float, u_max: float) -> NDArray[np.float64]:
        s_t, i_t, s_keep, u = check_step_inputs(self.net.header, s_t, i_t, s_keep, u_sent, u_min, u_max)
        self.n_forward_rows = self.n_backward = 0
        torch = self.torch
        si = torch.as_tensor(np.concatenate([s_t, i_t]), dtype=self.tdt, device=self.device)
        self._c1 = si @ self.A_si + self.c_first
        keep = torch.as_tensor(np.tile(keep_of(self.keep_map, s_keep), self.T), dtype=self.tdt, device=self.device)
        self._out_c = (torch.as_tensor(self.net.out_c, dtype=self.tdt, device=self.device) - keep) / float(np.sqrt(self.T))
        return u

    def evaluate(self, U: NDArray[Any]) -> NDArray[Any]:
        torch = self.torch
        Ut = torch.as_tensor(np.ascontiguousarray(U), dtype=self.tdt, device=self.device)
        t = torch.tanh(Ut @ self.A_u + self._c1)
        acts = [t]
        for A, c in self.hidden:
            t = torch.tanh(t @ A + c)
            acts.append(t)
        d = t @ self.out_AT + self._out_c
        neg = self._below(d)
        uq = Ut @ self.Q
        loss = (d * d).sum(1) + (self.c_loss - 1.0) * (neg * neg).sum(1) + (uq * Ut).sum(1)
        self._acts, self._d, self._uq, self._B = acts, d, uq, U.shape[0]
        self.n_forward_rows += U.shape[0]
        return loss.cpu().numpy().astype(self.dtype)

    def _below(self, d: Any) -> Any:
        """The part of ``d (B, T*n_s)`` that ``C_loss`` weighs (see the numpy objective)."""
        if not self.per_step:
            return self.torch.clamp(d, max=0.0)
        dv = d.reshape(d.shape[0], self.T, -1)
        return (dv * (dv.sum(2, keepdim=True) < 0.0)).reshape(d.shape)

    def gradient(self, b: int) -> NDArray[Any]:
        assert 0 <= b < self._B
        d = self._d[b]
        delta = d + (self.c_loss - 1.0) * self._below(d[None])[0]
        g_t = self.out_AT @ delta
        for k in range(len(self.hidden), -1, -1):
            tk = self._acts[k][b]
            g_a = g_t - (g_t * tk) * tk
            g_t = (self.hidden[k - 1][0] if k > 0 else self.A_u) @ g_a
        g = 2.0 * (g_t + self._uq[b])
        self.n_backward += 1
        return g.cpu().numpy().astype(self.dtype)

    def flops_per_row(self) -> int:
        n = self.net
        mats = [n.A_u, *n.hidden_AT, n.out_AT, np.empty(tuple(self.Q.shape))]
        return int(sum(2 * a.shape[0] * a.shape[1] for a in mats))


def torch_search(pairs: list[tuple[Any, Any]]) -> None:
    """The stabilizer's search for many hands at once on their torch device: ``pairs`` of
    (GraspStabilizer, StepJob), every controller on a :class:`TorchLOptObjective` over the same
    network and settings. The hands go in lockstep as tensors ``(hands, candidates, T*m)``: one
    product a layer per stage for all of them, no transfer to the host until the end (a hand whose
    gradient vanishes or is not finite stops searching by a mask, as it would alone). The same
    algorithm as :meth:`GraspStabilizer.search`; fills each job's results."""
    st0 = pairs[0][0]
    obj: TorchLOptObjective = st0.objective
    torch = obj.torch
    sc, dev, tdt = st0.sc, obj.device, obj.tdt
    T, m = obj.T, obj.m
    H = len(pairs)
    on = lambda a: torch.as_tensor(np.asarray(a), dtype=tdt, device=dev)  # noqa: E731
    si = on(np.stack([np.concatenate([j.s_t, j.i_t]) for _, j in pairs]))
    keep = on(np.stack([np.tile(keep_of(obj.keep_map, j.s_keep), T) for _, j in pairs]))
    u_sent = on(np.stack([j.u_sent for _, j in pairs]))
    shifted = np.stack([np.concatenate([st.u_prev[1:], st.u_prev[-1:]]) for st, _ in pairs])  # (H, T, m)
    noise = np.stack([j.noise for _, j in pairs])  # (H, C_opt, T, m)
    lo, hi = float(st0.u_min), float(st0.u_max)
    const = np.broadcast_to(st0._const_levels[None, :, None, None], (H, sc.c_const, T, m))
    U0 = on(np.concatenate([const, shifted[:, None] + noise], axis=1))  # (H, n0, T, m)
    if sc.fix_first_step:
        U0[:, :, 0, :] = u_sent[:, None, :]
    U0 = U0.clamp(lo, hi).reshape(H, -1, T * m)
    c1 = si @ obj.A_si + obj.c_first  # (H, W)
    out_c = (on(obj.net.out_c)[None] - keep) / float(np.sqrt(T))
    w = obj.c_loss - 1.0

    def forward(U: Any) -> tuple[Any, list[Any], Any, Any]:
        t = torch.tanh(U @ obj.A_u + c1[:, None])
        acts = [t]
        for A, c in obj.hidden:
            t = torch.tanh(t @ A + c)
            acts.append(t)
        d = t @ obj.out_AT + out_c[:, None]
        neg = obj._below(d.reshape(-1, d.shape[-1])).reshape(d.shape)
        uq = U @ obj.Q
        loss = (d * d).sum(-1) + w * (neg * neg).sum(-1) + (uq * U).sum(-1)
        return loss, acts, d + w * neg, uq

    def gradient(b: Any, acts: list[Any], delta: Any, uq: Any) -> Any:
        idx = torch.arange(H, device=dev)
        g_t = delta[idx, b] @ obj.out_AT.T
        for k in range(len(obj.hidden), -1, -1):
            tk = acts[k][idx, b]
            g_a = g_t - (g_t * tk) * tk
            g_t = g_a @ (obj.hidden[k - 1][0] if k > 0 else obj.A_u).T
        return 2.0 * (g_t + uq[idx, b])

    idx = torch.arange(H, device=dev)
    loss, acts, delta, uq = forward(U0)
    b = torch.argmin(loss, dim=1)  # the first of equal values, as numpy's argmin
    best = loss[idx, b]
    l_initial = best.clone()
    u_opt = U0[idx, b]
    gammas = on(st0._gammas.reshape(-1))[None, :, None]
    running = torch.ones(H, dtype=torch.bool, device=dev)
    epochs = torch.zeros(H, dtype=torch.int64, device=dev)
    n_fwd = torch.full((H,), U0.shape[1], dtype=torch.int64, device=dev)
    n_bwd = torch.zeros(H, dtype=torch.int64, device=dev)
    g = gradient(b, acts, delta, uq) if sc.c_epoch > 0 else None
    if g is not None:
        n_bwd += 1
    for epoch in range(sc.c_epoch):
        assert g is not None
        if sc.fix_first_step:
            g[:, :m] = 0.0
        norm = torch.linalg.vector_norm(g, dim=1)
        epochs = torch.where(running, epoch + 1, epochs)
        running = running & torch.isfinite(norm) & (norm > 0)
        step = torch.where(running[:, None], g / torch.where(running, norm, 1.0)[:, None], 0.0)
        Ug = (u_opt[:, None] - gammas * step[:, None]).clamp(lo, hi)  # (H, C_batch, T*m); a stopped hand: u_opt
        loss, acts, delta, uq = forward(Ug)
        b = torch.argmin(loss, dim=1)  # gamma = 0 wins ties: L_opt never rises
        best = torch.where(running, loss[idx, b], best)
        u_opt = torch.where(running[:, None], Ug[idx, b], u_opt)
        n_fwd += torch.where(running, Ug.shape[1], 0)
        if epoch + 1 < sc.c_epoch:
            g = gradient(b, acts, delta, uq)
            n_bwd += running.to(torch.int64)
    u_h, best_h, l0_h = u_opt.cpu().numpy(), best.cpu().numpy(), l_initial.cpu().numpy()
    ep_h, rows_h = epochs.cpu().numpy(), (n_fwd + n_bwd).cpu().numpy()
    fpr = obj.flops_per_row()
    for k, (_, job) in enumerate(pairs):
        job.u_opt, job.l_opt, job.l_initial = u_h[k].astype(obj.dtype), float(best_h[k]), float(l0_h[k])
        job.epochs, job.rows, job.batch = int(ep_h[k]), int(rows_h[k]), H
        job.flops = fpr * job.rows


TorchLOptObjective.search_many = staticmethod(torch_search)  # type: ignore[attr-defined]

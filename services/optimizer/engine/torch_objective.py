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

from grasp_stabilizer.services.optimizer.engine.checks import check_step_inputs, penalty_matrix
from grasp_stabilizer.shared.devices import torch_device
from grasp_stabilizer.shared.predictive_model import FoldedNetwork


@lru_cache(maxsize=None)
def resolve_device(device: str) -> str:
    """The optimizer's device (``stabilizer.device``): ``numpy`` (the fast CPU core) as is;
    ``auto``: ``cuda`` when torch sees a GPU, else ``numpy``; any other string must be a torch
    device that exists (:func:`grasp_stabilizer.shared.devices.torch_device`)."""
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
    """:class:`LOptObjective` on a torch device (see the module doc)."""

    def __init__(
        self,
        net: FoldedNetwork,
        c_loss: float,
        c_min: float,
        c_adj: float,
        max_batch: int,
        device: str,
        weight_per: str = "element",
    ):
        import torch

        self.torch = torch
        h = net.header
        self.net = net
        self.device = torch.device(device)
        self.device_name = str(self.device)
        self.T, self.m, self.n_s = h.horizon_T, h.n_muscles, h.contact_dim
        self.c_loss = float(c_loss)
        if weight_per not in ("element", "step"):
            raise ValueError(f"weight_per must be 'element' or 'step', got {weight_per!r}")
        self.per_step = weight_per == "step"
        self.dtype = net.A_u.dtype
        tdt = torch.float32 if self.dtype == np.float32 else torch.float64
        self.tdt = tdt
        on = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=tdt, device=self.device)  # noqa: E731
        self.A_si, self.A_u, self.c_first = on(net.A_si), on(net.A_u), on(net.c_first)
        self.hidden = [(on(a), on(c)) for a, c in zip(net.hidden_AT, net.hidden_c)]
        self.out_AT = on(net.out_AT / np.sqrt(self.T))
        self.Q = on(penalty_matrix(self.T, self.m, c_min, c_adj))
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
        keep = torch.as_tensor(np.tile(s_keep, self.T), dtype=self.tdt, device=self.device)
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

"""The holding term of ``L_opt`` (ours): the search prices how the predicted grip sits on the tool.

``L_grasp`` keeps each load cell near its ``s_keep`` value, so a squeeze that lifts every cell costs
little even when it pushes the tool out of the fist or tips it. The holding term adds, each
predicted step, ``holding_weight * ||R (s_pred - s_keep)||^2``, where ``R`` maps the load cells to the
linear holding quantities of :mod:`grasp_stabilizer.shared.contracts.holding` (the net force across
the handle and its moment), in load-cell model units (N/10; the moments per the cells' RMS lever).
``s_keep`` is the target the controller hands the search: the anticipatory stabilizer's is
``s_keep`` scaled by its margin or relaxation, so the term keeps the net force at that target's.

It is folded into the network, so every engine (the numpy core, the fused kernel, torch) runs it
unchanged: the output layer gains, per step, the rows ``a R`` and ``-a R`` after the contact state's,
and the step's ``s_keep`` is mapped the same way (``keep_map = [I; a R; -a R]``). ``C_loss``'s
asymmetric weight then sees each holding quantity once from either side, so the term is symmetric:
with ``a = sqrt(w / (C_loss + 1))`` it weighs exactly ``w`` with ``weight_per=element``. With
``weight_per=step`` a step weighs its rows as ``L_grasp`` weighs the step: ``2 w / (C_loss + 1)``
on a step above ``s_keep``, ``2 w C_loss / (C_loss + 1)`` on one below (0.18 w and 1.8 w at the
paper's C_loss of 10). A plus and a minus row sum to zero, so a step's summed deviation is the
contact state's alone.

The augmented network keeps the model's header (its input is the model's), so its ``output_dim``
is not its output layer's width: it is for the objectives, never for ``predict``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from numpy.typing import NDArray

from grasp_stabilizer.shared.contracts.holding import HoldingLayout
from grasp_stabilizer.shared.model.predictive_model import FoldedNetwork

_CACHE: dict[tuple[Any, ...], tuple[FoldedNetwork, FoldedNetwork, NDArray[np.float64]]] = {}


def holding_rows(layout: HoldingLayout, n_muscles: int) -> NDArray[np.float64]:
    """``R (4, n_s)`` over the contact state ``s = (F, C)`` in model units: zero on the tensions,
    the layout's linear quantities on the load cells, the moments divided by the cells' RMS lever
    along the handle (so every row is in N/10 of the cells)."""
    W = layout.W.copy()
    lever_m = float(np.sqrt(np.mean((layout.pos_mm[:, 1] * 1e-3) ** 2))) or 1.0
    W[2:] /= lever_m
    return np.concatenate([np.zeros((len(W), n_muscles)), W], axis=1)


def augment(
    net: FoldedNetwork, rows: NDArray[np.float64], weight: float, c_loss: float
) -> tuple[FoldedNetwork, NDArray[np.float64]]:
    """``net`` with the holding rows in its output layer, and the ``keep_map (n_o, n_s)`` that maps
    a step's ``s_keep`` to its extended output (module doc)."""
    h = net.header
    T, n_s = h.horizon_T, h.contact_dim
    if rows.shape[1] != n_s:
        raise ValueError(f"holding rows over {rows.shape[1]} contact elements, the model has {n_s}")
    a = float(np.sqrt(weight / (c_loss + 1.0)))
    K = np.concatenate([np.eye(n_s), a * rows, -a * rows])  # (n_o, n_s)
    n_o = len(K)
    dt = net.out_AT.dtype
    out_AT = net.out_AT.astype(np.float64).reshape(-1, T, n_s)  # (hidden, T, n_s)
    out_c = net.out_c.astype(np.float64).reshape(T, n_s)
    aug_AT = np.einsum("htj,oj->hto", out_AT, K).reshape(-1, T * n_o)
    aug_c = (out_c @ K.T).reshape(T * n_o)
    return (
        dataclasses.replace(net, out_AT=np.ascontiguousarray(aug_AT, dtype=dt), out_c=np.ascontiguousarray(aug_c, dtype=dt)),
        K,
    )


def for_objective(net: FoldedNetwork, cfg: Any) -> tuple[FoldedNetwork, NDArray[np.float64] | None]:
    """The network an objective under ``cfg`` searches over and its keep map: ``net`` itself and
    None without a holding term (``stabilizer.holding_weight`` 0), else the augmented copy, one per
    model and setting (hands on the same model share it, and so the fused kernel's calls)."""
    w = float(cfg.stabilizer.holding_weight)
    if w <= 0:
        return net, None
    layout = HoldingLayout.from_config(cfg.hand)
    if layout is None:
        raise ValueError("stabilizer.holding_weight > 0 needs the load cells' layout, hand.loadcell_pos_mm")
    rows = holding_rows(layout, cfg.hand.n_muscles)
    key = (id(net), w, float(cfg.stabilizer.c_loss), rows.tobytes())
    hit = _CACHE.get(key)
    if hit is None or hit[0] is not net:
        while len(_CACHE) >= 8:
            _CACHE.pop(next(iter(_CACHE)))
        aug, K = augment(net, rows, w, cfg.stabilizer.c_loss)
        hit = _CACHE[key] = (net, aug, K)
    return hit[1], hit[2]

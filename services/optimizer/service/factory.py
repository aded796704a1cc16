"""The one place controllers and objectives are made: every model-based controller gets its
objective from :func:`make_objective`, so ``stabilizer.device`` applies to all of them alike.

A controller is any class registered in :mod:`grasp_stabilizer.shared.contracts.controllers` with
``step(s_t, i_t, s_keep, u_sent) -> StepResult`` and ``reset()`` (the whole contract, the
capabilities a controller may declare included: :mod:`grasp_stabilizer.services.optimizer.api`); a model-based one is built as
``cls(net, cfg, rng=seed, objective_factory=...)``, a model-free one as ``cls(cfg)``.
"""

from __future__ import annotations

import importlib
from typing import Any

from grasp_stabilizer.services.optimizer.api import Controller
from grasp_stabilizer.services.optimizer.engine import holding
from grasp_stabilizer.services.optimizer.engine.objective import LOptObjective
from grasp_stabilizer.services.optimizer.engine.torch_objective import TorchLOptObjective, resolve_device
from grasp_stabilizer.shared.contracts import controllers
from grasp_stabilizer.shared.contracts.config import Config
from grasp_stabilizer.shared.model.predictive_model import FoldedNetwork


def make_objective(net: FoldedNetwork, cfg: Config, max_batch: int) -> Any:
    """``L_opt`` over ``net`` on the configured device (``stabilizer.device``: numpy, or a torch device)."""
    sc = cfg.stabilizer
    device = resolve_device(sc.device)
    if device == "numpy":
        return LOptObjective.for_config(net, cfg, max_batch)
    net_o, keep_map = holding.for_objective(net, cfg)
    return TorchLOptObjective(net_o, sc.c_loss, sc.c_min, sc.c_adj, max_batch, device, sc.weight_per, keep_map)


def controller_class(name: str) -> type:
    module, _, cls = controllers.get(name).impl.partition(":")
    return getattr(importlib.import_module(module), cls)


def make_controller(name: str, cfg: Config, net: FoldedNetwork | None, seed: int = 0) -> Controller | None:
    """A fresh controller ``name`` (None while a model-based one has no model yet)."""
    spec = controllers.get(name)
    cls = controller_class(name)
    if not spec.needs_model:
        return cls(cfg)  # type: ignore[no-any-return]
    if net is None:
        return None
    # a controller may run under its own settings (the adaptive one: its C_min): it applies them
    # (configure) and hands them to its objective
    return cls(net, cfg, rng=seed, objective_factory=lambda batch, c: make_objective(net, c, batch))  # type: ignore[no-any-return]

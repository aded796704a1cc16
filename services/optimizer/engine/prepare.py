"""The engine made ready before the first control step: the device chosen (it may import torch,
~1 s), the fused kernel compiled or loaded from numba's cache, and, for many hands stacked in one
call, the kernel's blocking measured. The optimizer node calls :func:`prepare_engine` once, at
start, before it says it is up."""

from __future__ import annotations

from grasp_stabilizer.services.optimizer.engine import fused
from grasp_stabilizer.services.optimizer.engine.torch_objective import resolve_device
from grasp_stabilizer.shared.contracts.config import Config


def prepare_engine(cfg: Config, n_hands: int) -> list[str]:
    """Make the engine ready for ``n_hands`` hands under ``cfg``; returns what it did, one line
    each, for the log. Raises ``RuntimeError`` where ``stabilizer.cpu_kernel=fused`` is asked
    for and the kernel cannot run here."""
    done = [f"optimizer device: {resolve_device(cfg.stabilizer.device)}"]
    ok, why = fused.available()
    if not ok or cfg.stabilizer.cpu_kernel == "numpy":
        if cfg.stabilizer.cpu_kernel == "fused":
            raise RuntimeError(f"stabilizer.cpu_kernel=fused cannot run: {why}")
        return done
    done.append(f"fused kernel ready in {fused.warm_up(len(cfg.model.hidden)):.1f} s")
    if n_hands > 1 and cfg.stabilizer.stack_hands and len(cfg.model.hidden) > 1:
        from threadpoolctl import threadpool_limits

        from grasp_stabilizer.shared.model.predictive_model import ModelHeader

        # measured for the model's own output width: a controller with the holding term
        # (engine/holding.py) searches a wider output layer, whose blocking is the default one
        with threadpool_limits(limits=1):  # the BLAS limit the control steps run under
            bl = fused.tune_for(
                ModelHeader.from_config(cfg), tuple(cfg.model.hidden), cfg.stabilizer, cfg.limits.u_min, cfg.limits.u_max, n_hands
            )
        done.append(f"stacked kernel's blocking, measured: {bl.measured}")
    return done

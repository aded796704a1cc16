"""The stabilizer step timed on one thread: ``hands`` stabilizers on one model ticked together as
the optimizer service does, and the stacked kernel's blocking tuned as the optimizer does at start."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from grasp_stabilizer.shared.contracts.config import Config


def bench_states(cfg: Config, rng: np.random.Generator, n: int = 64) -> tuple[Any, list[tuple[Any, Any]]]:
    s_keep = rng.uniform(0.2, 1.5, cfg.hand.contact_dim)
    return s_keep, [
        (s_keep + rng.normal(0, 0.1, cfg.hand.contact_dim), rng.normal(9.0, 0.3, cfg.hand.control_dim)) for _ in range(n)
    ]


def kernel_of(cfg: Config, net: Any) -> str:
    """How a stabilizer on ``net`` under ``cfg`` runs its step: ``fused`` or ``numpy`` (calls)."""
    from grasp_stabilizer.services.optimizer.engine.core import GraspStabilizer

    return "fused" if GraspStabilizer(net, cfg).fused is not None else "numpy"


class Ticker:
    """``hands`` stabilizers on one model, ticked together as the optimizer service does; each call
    runs more ticks of the same hands (so that timing can be interleaved with the sgemm probe)."""

    def __init__(self, cfg: Config, net: Any, hands: int, seed: int = 0, controller: str = "stabilizer"):
        from grasp_stabilizer.services.optimizer.service.factory import make_controller

        self.stabs = [make_controller(controller, cfg, net, seed=seed + h) for h in range(hands)]
        self.s_keep, self.states = bench_states(cfg, np.random.default_rng(seed + 1))
        self.k = 0

    def run(self, ticks: int) -> tuple[list[float], list[float], float]:
        """Tick times (ms, wall), each hand's own elapsed_ms, and the mean FLOPs of one hand's step."""
        from grasp_stabilizer.services.optimizer.engine.batch import step_batch

        times: list[float] = []
        elapsed: list[float] = []
        flops: list[int] = []
        for _ in range(ticks):
            k = self.k
            items = [(st, (*self.states[(k + 7 * h) % len(self.states)], self.s_keep, None)) for h, st in enumerate(self.stabs)]
            t0 = time.perf_counter()
            res = step_batch(items)
            times.append((time.perf_counter() - t0) * 1e3)
            for r in res:
                if isinstance(r, BaseException):
                    raise r
                elapsed.append(r.elapsed_ms)
            flops.append(res[0].flops)  # type: ignore[union-attr]
            self.k += 1
        return times, elapsed, float(np.mean(flops))


def time_ticks(cfg: Config, net: Any, hands: int, steps: int, warmup: int, seed: int = 0) -> tuple[list[float], float]:
    """``steps`` ticks of ``hands`` stabilizers on one model, each tick all hands stepped together
    (as the optimizer service does); the tick times in ms and the mean FLOPs of one hand's step.
    Call under a 1-thread BLAS limit."""
    t = Ticker(cfg, net, hands, seed)
    t.run(warmup)
    times, _, flops = t.run(steps)
    return times, flops


def tune_for(cfg: Config, net: Any, hands: int) -> str:
    """Measure the stacked kernel's blocking for ``hands`` hands, as the optimizer does at start."""
    from grasp_stabilizer.services.optimizer.engine import fused
    from grasp_stabilizer.services.optimizer.engine.core import GraspStabilizer

    st = GraspStabilizer(net, cfg)
    if st.fused is None or hands < 2 or not cfg.stabilizer.stack_hands:
        return "not stacked"
    return fused.tune(st.fused, st.fused_search, hands).measured

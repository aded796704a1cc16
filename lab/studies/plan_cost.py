"""What the arm's plan costs per step: the paper's stabilizer over the paper's model against the
anticipatory stabilizer over a motion-aware one, one BLAS thread, random models at the paper's
sizes (the cost does not depend on the weights).

    python -m grasp_stabilizer.lab.studies.plan_cost [--steps 2000]

Prints the median step time of each (after 500 steps of warm-up).
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    a = ap.parse_args()
    import torch
    from threadpoolctl import threadpool_limits

    from grasp_stabilizer.services.optimizer.service.factory import make_controller
    from grasp_stabilizer.services.sim_hand.sim import HandSim
    from grasp_stabilizer.shared.contracts.config import build_config, with_overrides
    from grasp_stabilizer.shared.model.predictive_model import ModelHeader
    from grasp_stabilizer.shared.model.torch_model import PredictiveModel, fold

    threadpool_limits(1)
    torch.manual_seed(0)
    runs = (
        ("the paper's stabilizer, the paper's model", {}, "stabilizer"),
        ("anticipatory, a motion-aware model", {"model.plan_features": list(HandSim.PLAN_FEATURES)}, "anticipatory"),
    )
    for name, over, alg in runs:
        cfg = with_overrides(build_config(), over)
        net = fold(PredictiveModel.from_config(cfg).eval(), ModelHeader.from_config(cfg), "float32")
        ctrl = make_controller(alg, cfg, net, 0)
        rng = np.random.default_rng(0)
        s_keep = rng.uniform(0.2, 1.5, cfg.hand.contact_dim)
        plan = np.tile([0.08, 0.05], (2 * cfg.model.horizon_T, 1))
        times = []
        for _ in range(500 + a.steps):
            if getattr(ctrl, "uses_plan", False):
                ctrl.set_plan(plan, HandSim.PLAN_FEATURES)
            s = s_keep + rng.normal(0, 0.05, cfg.hand.contact_dim)
            i = rng.normal(9, 0.3, cfg.hand.control_dim)
            t0 = time.perf_counter()
            ctrl.step(s, i, s_keep)
            times.append(time.perf_counter() - t0)
        print(f"{name}: median step {np.median(times[500:]) * 1e3:.3f} ms (fused kernel: {ctrl.fused is not None})")


if __name__ == "__main__":
    main()

"""The paper's grasping stabilizer (``stabilizer``): the gradient search over L_opt through the
predictive model, implemented by the optimizer's engine (``engine/core.py``, compiled in
``engine/fused.py``); this file is its registration."""

from __future__ import annotations

from grasp_stabilizer.shared.contracts.controllers import ControllerSpec

#: This file's controller, as the registry reads it from the source without importing the file
#: (literals only: shared/contracts/controllers.py).
CONTROLLER = ControllerSpec(
    name="stabilizer",
    impl="grasp_stabilizer.services.optimizer.engine.core:GraspStabilizer",
    summary="the paper's grasping stabilizer (gradient search over L_opt)",
    conditions={"stabilizer": "variable", "stabilizer-constant": "constant"},
    colours={"stabilizer": "#d62728", "stabilizer-constant": "#1f77b4"},
    order=10,
)

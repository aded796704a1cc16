"""What the optimizer keeps per served hand: its bus view, its latest-value slot and its state
(model, controller, counters), all guarded by the node's one lock."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from grasp_stabilizer.services.optimizer.api import Controller
from grasp_stabilizer.services.optimizer.service.prediction import PredictionTracker
from grasp_stabilizer.shared.contracts.msgs import ArmPlan, HandState
from grasp_stabilizer.shared.model.predictive_model import FoldedNetwork


@dataclass
class OptimizerState:
    """What the node knows, all under one lock: the model, the configured algorithm and seed, and
    the controller of the current trial (rebuilt at every new ``s_keep``, or when the algorithm,
    model or seed changes: ``gen`` counts configuration changes, ``ctrl_gen`` the one it was built at)."""

    net: FoldedNetwork | None = None
    version: str = ""
    want: str | None = None  # the model asked for (optimizer/control), if any
    error: str = ""  # the last model that failed to load, and why
    algorithm: str = "stabilizer"
    seed: int = 0
    settings: dict[str, float] | None = None  # config overrides the controller is built under
    grip_classifier: Any = None  # the grip forecast's classifier calibrated for this algorithm and model (None: the model's own)
    ctrl: Controller | None = None
    keep_id: int | None = None
    gen: int = 0
    ctrl_gen: int = -1
    steps: int = 0
    skipped: int = 0
    refused: int = 0
    tracker: PredictionTracker | None = None  # the model's prediction error over the current trial
    adapt_swaps: int = 0
    adapt_refused: int = 0
    adapting: bool = False  # a fine-tune is in flight (real time: beside the loop)
    step_errors: int = 0  # steps whose controller raised or refused the state: no command, the watchdog holds


@dataclass
class ServedHand:
    """One hand the optimizer serves: its view of the bus (keys under ``grasp/<hand_id>/``), its
    latest-value slot and its controller state. Guarded by the node's one lock."""

    hand_id: str
    bus: Any
    st: OptimizerState
    slot: HandState | None = None
    recv: float = 0.0
    own_trainer: bool = False  # a trainer is up under this hand's prefix: its models come from there
    plan: ArmPlan | None = None  # the newest arm/plan of this hand
    index: int = 0  # its place among the hands served (staggers their stats: optimizer.stats_every_steps)

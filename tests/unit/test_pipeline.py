"""The in-process pipeline on the synthetic plant: the stabilizer keeps the grip better; and the
whole pipeline on three sizes of hand (the project's, MyoHand's, a synthetic 6 x 12)."""

import numpy as np
import pytest

from grasp_stabilizer.apps.pipeline import run_pipeline, run_trial, synthetic_plant
from grasp_stabilizer.shared.contracts.config import build_config


def test_feedforward_hammering_degrades_and_firmer_grip_helps():
    cfg = build_config()
    make = synthetic_plant(cfg)
    ff = run_trial(cfg, make(1, True), 60.0, None)
    firm = run_trial(cfg, make(1, True), 60.0, lambda s, i, k, u: np.full(4, -0.2))
    assert ff.l_eval_ma_at(60, 5) > 10 * max(ff.l_eval_ma_at(0, 5), 0.01)
    assert firm.tool_slide_mm < 0.5 * ff.tool_slide_mm


@pytest.mark.parametrize("n_muscles, n_loadcells", [(4, 9), (6, 12)])
def test_stabilizer_keeps_the_grasp_better_than_feedforward(n_muscles, n_loadcells):
    """On the paper's sizes and on a synthetic hand of another shape: every size (the model's input
    and output, the candidates, the checks) comes from the config's hand."""
    cfg = build_config(overrides=["train.epochs=40", f"hand.n_muscles={n_muscles}", f"hand.n_loadcells={n_loadcells}"])
    out = run_pipeline(cfg, plant_factory=synthetic_plant(cfg), eval_seconds=60.0, seed=0, log=lambda *_: None)
    none, stab = out["conditions"]["none"], out["conditions"]["stabilizer"]
    assert stab["l_eval_ma_60s"] < 0.5 * none["l_eval_ma_60s"]
    assert stab["tool_slide_mm"] < none["tool_slide_mm"]
    assert stab["opt_median_ms"] is not None and none["opt_median_ms"] is None


@pytest.mark.parametrize("hand", ["flexible", "myohand"])
def test_pipeline_runs_on_the_mujoco_hand(hand):
    from grasp_stabilizer.apps.pipeline import mujoco_plant
    from grasp_stabilizer.services.sim_hand import hands

    cfg = build_config(overrides={"train.epochs": 20, **hands.preset(hand)})
    lines = []
    out = run_pipeline(cfg, plant_factory=mujoco_plant(cfg, "hammer"), search_steps=400, eval_seconds=30.0, log=lines.append)
    assert set(out["conditions"]) == {"none", "stabilizer"}
    for row in out["conditions"].values():
        assert {"l_eval_ma_0s", "l_eval_ma_30s", "tool_slide_mm", "tool_rot_deg", "released_at_s"} <= set(row)
    assert out["test_loss"][-1] < out["hold_test_loss"]  # the model learned the hand, not noise
    assert any(line.startswith("stabilizer") for line in lines)
    # the feedforward trial on the MuJoCo hand degrades by itself
    assert out["conditions"]["none"]["l_eval_ma_30s"] > 1.0

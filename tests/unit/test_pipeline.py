"""The in-process pipeline on the synthetic plant: the stabilizer keeps the grip better."""

import numpy as np

from services.pipeline import run_pipeline, run_trial, synthetic_plant
from shared.config import build_config


def test_feedforward_hammering_degrades_and_firmer_grip_helps():
    cfg = build_config()
    make = synthetic_plant(cfg)
    ff = run_trial(cfg, make(1, True), 60.0, None)
    firm = run_trial(cfg, make(1, True), 60.0, lambda s, i, k, u: np.full(4, -0.2))
    assert ff.l_eval_ma_at(60, 5) > 10 * max(ff.l_eval_ma_at(0, 5), 0.01)
    assert firm.tool_slide_mm < 0.5 * ff.tool_slide_mm


def test_stabilizer_keeps_the_grasp_better_than_feedforward():
    cfg = build_config(overrides=["train.epochs=40"])
    out = run_pipeline(cfg, eval_seconds=60.0, seed=0, log=lambda *_: None)
    none, stab = out["conditions"]["none"], out["conditions"]["stabilizer"]
    assert stab["l_eval_ma_60s"] < 0.5 * none["l_eval_ma_60s"]
    assert stab["tool_slide_mm"] < none["tool_slide_mm"]
    assert stab["opt_median_ms"] is not None and none["opt_median_ms"] is None

"""Real-time trials (``experiment --clock realtime``): the simulated hand on the machine's clock,
every service free-running as deployed. They cannot be bit-identical, so what must hold is that
they are reproducible in their statistics: two runs of the same seeds agree within their
intervals, and each row says how old the states and commands were and which steps were held."""

from __future__ import annotations

import dataclasses

import numpy as np

from grasp_stabilizer.lab.experiment import make_plan, run_experiment
from grasp_stabilizer.lab.yardstick import bootstrap_mean_ci
from grasp_stabilizer.shared.contracts.config import build_config

CONDITIONS = "none,reactive"  # no model behind either (a feedforward grasp, a PI loop on the load cells): no search, no training


def test_real_time_trials_agree_in_their_statistics_and_carry_their_timing(tmp_path):
    plan = dataclasses.replace(make_plan("hammer", conditions=CONDITIONS, seconds=4.0, trials=3, pre_roll_s=0.6), trials=3)
    cfg = build_config()
    runs = [
        run_experiment(plan, cfg, tmp_path / "cache", log=lambda *_: None, hands=3, clock="realtime")["experiments"]["hammer"]
        for _ in range(2)
    ]
    for cond in CONDITIONS.split(","):
        a, b = (r["conditions"][cond] for r in runs)
        assert all(x["error"] is None for x in a + b), [x["error"] for x in a + b]
        assert [x["seed"] for x in a] == [x["seed"] for x in b]
        for key in ("mean_tension_n", "slide_p95_mm", "turn_p95_deg"):
            va, vb = np.array([x[key] for x in a]), np.array([x[key] for x in b])
            lo_a, hi_a = bootstrap_mean_ci(va)
            lo_b, hi_b = bootstrap_mean_ci(vb)
            # each run's mean inside the other's interval (the seeds' spread, not the clock, makes it)
            assert lo_a - 1e-9 <= vb.mean() <= hi_a + 1e-9 and lo_b - 1e-9 <= va.mean() <= hi_b + 1e-9, (cond, key, va, vb)
        for x in a + b:
            t = x["timing"]
            assert t is not None and t["cmd_age_ms"]["median"] is not None
            # the states went out and the commands came back within a period (200 ms) on this machine
            assert 0 <= t["state_age_ms"]["median"] < 200 and t["cmd_age_ms"]["p95"] < 200
            assert t["held_share"] <= 0.2 and isinstance(t["held_steps"], list)

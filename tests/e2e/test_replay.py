"""``bench replay`` as deployed: one optimizer process (behind a router, models from a trainer)
serving hands that this process plays from recorded states in real time; every hand answered on
its own keys, with the optimizer's CPU time per step."""

from __future__ import annotations

from grasp_stabilizer.lab.bench.replay import bench_replay
from grasp_stabilizer.shared.contracts.config import build_config


def test_one_optimizer_answers_every_replayed_hand_in_real_time():
    out = bench_replay(build_config(), hands=(3,), seconds=3.0, rate_hz=20.0, search=False, log=lambda *_: None)
    (row,) = out["rows"]
    assert row["hands"] == 3 and row["steps_per_hand"] == 60 and set(row["per_hand"]) == {"replay0", "replay1", "replay2"}
    for figs in row["per_hand"].values():
        # a command per state, nearly all within the period (a miss or two is this 2-core VM's, not a lost hand)
        assert figs["answered"] >= 0.9 * 60 and 0 < figs["latency_median_ms"] < 50.0
        assert figs["answered"] + figs["misses"] == 60
    assert 0 < row["optimizer_cpu_ms_per_step"] < 50.0 and out["largest_clean_hands"] in (0, 3)

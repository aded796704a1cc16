"""Held-out tools by construction: the draws, their plan and their summary."""

from __future__ import annotations

import pytest

from grasp_stabilizer.lab import seeds
from grasp_stabilizer.lab.experiment import ExperimentError, make_plan
from grasp_stabilizer.lab.experiment.heldout import RANGES, draw_tool, heldout_summary
from grasp_stabilizer.services.sim_hand.scene import tool_params


def test_a_draw_is_the_same_for_its_seed_and_inside_the_ranges():
    base = tool_params("hammer")
    draws = [draw_tool("hammer", s) for s in seeds.heldout_seeds(40)]
    assert draw_tool("hammer", seeds.HELDOUT.start) == draws[0]
    assert draw_tool("broom", seeds.HELDOUT.start) != draws[0]  # each task its own stream
    for d in draws:
        tool_params("hammer", **d)  # every draw is a valid tool
        assert RANGES.mass_scale[0] <= d["mass_kg"] / base.mass_kg <= RANGES.mass_scale[1] + 1e-3
        assert RANGES.speed[0] <= d["speed"] <= RANGES.speed[1]
        assert 0.0 <= d["tempo_jitter"] <= 0.2 and 0.0 <= d["amplitude_jitter"] <= 0.2
        if "bout_work_s" in d:
            assert 6.0 <= d["bout_work_s"] <= 12.0 and 4.0 <= d["bout_rest_s"] <= 10.0
    in_bouts = sum("bout_work_s" in d for d in draws)
    assert 10 <= in_bouts <= 30  # about half


def test_the_heldout_plan_draws_per_task_on_heldout_seeds():
    plan = make_plan("heldout", draws=3, tasks="hammer,broom", trials=2, seed=1)
    assert [r.name for r in plan.runs] == [f"{t}-draw{k}" for t in ("hammer", "broom") for k in range(3)]
    assert plan.draw_seeds == (90_100, 90_101, 90_102) and all(s in seeds.HELDOUT for s in plan.draw_seeds)
    assert plan.refine_frontier and any(c.startswith("firm:") for c in plan.conditions)
    assert "anticipatory" in plan.conditions and "none" in plan.conditions
    with pytest.raises(ExperimentError, match="--draws"):
        make_plan("heldout", draws=0)
    with pytest.raises(ExperimentError, match="unknown task"):
        make_plan("heldout", tasks="hammer,spoon")
    with pytest.raises(ExperimentError, match="heldout"):
        make_plan("hammer", draws=2)


def _res(t_min, ratio, holds, slide, curve_best, shaped=None):
    return {
        "summary": {"a": {"holds": holds, "slide_p95_mm": {"mean": slide}}},
        "frontier": {
            "t_min_n": t_min,
            "tension_ratio": {"a": ratio},
            "tension_ratio_shaped": {"a": shaped},
            "points": [{"slide_p95_mm": curve_best}],
        },
    }


def test_the_heldout_summary_known_answers():
    runs = {
        "d0": _res(200.0, 0.8, True, 0.5, 0.2, shaped=0.9),
        "d1": _res(210.0, 0.9, True, 0.6, 0.3, shaped=1.1),
        "d2": _res(220.0, 1.0, False, 1.6, 0.4),
        "d3": _res(None, None, False, 3.0, 2.0),
        "d4": _res(None, None, True, 0.9, 1.5),
    }
    s = heldout_summary(runs, ("a", "missing"))["a"]
    assert s["draws"] == 5 and s["holds"] == 3 and s["holds_share"] == pytest.approx(0.6)
    assert s["draws_with_t_min"] == 3 and s["holds_with_t_min"] == 2
    assert s["tension_ratio_median"] == pytest.approx(0.9) and s["tension_ratio_iqr"] == pytest.approx([0.85, 0.95])
    assert s["draws_without_t_min"] == 2 and s["holds_without_t_min"] == 1
    # against T_min_shaped only where the fitted per-channel squeeze held (d0, d1)
    assert s["draws_with_t_min_shaped"] == 2 and s["tension_ratio_shaped_median"] == pytest.approx(1.0)
    assert s["tension_ratio_shaped_iqr"] == pytest.approx([0.95, 1.05])
    assert s["slide_p95_median_without_t_min"] == pytest.approx(1.95)
    assert s["curve_best_slide_p95_median_without_t_min"] == pytest.approx(1.75)


def test_the_heldout_goals_known_answers():
    from grasp_stabilizer.lab.experiment.claims import heldout_goals

    def s(ratio, shaped, holds=9, with_t=10):
        return {
            "draws_with_t_min": with_t,
            "holds_with_t_min": holds,
            "tension_ratio_median": ratio,
            "tension_ratio_shaped_median": shaped,
            "draws_with_t_min_shaped": 8,
        }

    summ = {"anticipatory": s(0.84, 0.96), "load-coupled": s(0.90, 1.0), "scheduled": s(0.83, 0.95)}
    got = {g: ok for g, ok, _ in heldout_goals(summ)}
    assert got == {
        "holds in >= 90% of the draws with a T_min": True,  # 9/10
        "median tension_ratio <= 0.85": True,
        "median ratio to T_min_shaped <= 0.95": False,
        "median tension_ratio below `load-coupled`'s": True,
        "median tension_ratio below `scheduled`'s": False,
    }
    summ["anticipatory"] = s(None, None, holds=0, with_t=0)  # no draw had a T_min: nothing measured
    assert {ok for _, ok, _ in heldout_goals(summ)} == {None}
    assert heldout_goals({}) == []


def _run(task, draws, trials=3, partial=False):
    from grasp_stabilizer.lab.seeds import heldout_seeds

    ex = {f"{task}-draw{k}": _res(200.0, 0.8 + 0.1 * k, k % 2 == 0, 0.5, 0.2) for k in range(draws)}
    out = {
        "plan": {
            "experiment": "heldout",
            "trials": trials,
            "seed": 0,
            "conditions": ["a", "firm:1"],
            "draw_seeds": heldout_seeds(draws, 0),
        },
        "command": f"grasp-stabilizer experiment heldout --tasks {task}",
        "machine": {"cpu": "x"},
        "wall_s": 60.0,
        "experiments": ex,
    }
    if partial:
        out["partial"] = True  # a checkpoint: no summary yet
    else:
        out["heldout"] = {"ranges": RANGES.describe(), "summary": heldout_summary(ex, ("a",))}
    return out


def test_heldout_runs_merge_into_one_summary_over_their_draws():
    from grasp_stabilizer.lab.experiment.heldout import HeldoutMergeError, merge_heldout

    m = merge_heldout([_run("hammer", 3), _run("broom", 2, partial=True)])
    assert set(m["experiments"]) == {"hammer-draw0", "hammer-draw1", "hammer-draw2", "broom-draw0", "broom-draw1"}
    s = m["heldout"]["summary"]["a"]
    assert s["draws"] == 5 and s["holds"] == 3  # draw0 and draw2 of the hammer, draw0 of the broom
    assert s["tension_ratio_median"] == pytest.approx(0.9)  # 0.8, 0.9, 1.0, 0.8, 0.9
    assert m["partial"] and [p["partial"] for p in m["parts"]] == [False, True] and m["wall_s"] == 120.0
    assert m["heldout"]["seeds"]["range"] == "heldout"
    with pytest.raises(HeldoutMergeError, match="two runs"):
        merge_heldout([_run("hammer", 2), _run("hammer", 1)])
    with pytest.raises(HeldoutMergeError, match="trials"):
        merge_heldout([_run("hammer", 2), _run("broom", 2, trials=5)])
    with pytest.raises(HeldoutMergeError, match="not the JSON"):
        merge_heldout([{"plan": {"experiment": "all"}}])

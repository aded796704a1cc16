"""The baselines' settings fitted per tool on tuning seeds, on a scripted plant with a known answer."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from grasp_stabilizer.lab import seeds
from grasp_stabilizer.lab.experiment import make_plan
from grasp_stabilizer.lab.experiment.fitting import fit_baselines, shaped_t_min
from grasp_stabilizer.shared.contracts.config import build_config


class ScriptedHarness:
    """Deals jobs to a plant whose p95 slide is 3.2 mm less 0.5 mm per mm of the fingers' squeeze
    (channels 0 and 1), plus 0.5 mm per mm of the last thumb channel past 2 mm (a thumb squeezed
    too hard levers the tool out); turn 5 deg; tension 150 N + 5 N per mm of squeeze. Uniformly,
    the lightest whole level that holds is 3 mm; the best shape from there is 3/3/2/2."""

    def __init__(self):
        self.cfg = build_config()
        self.seen: list[int] = []

    def log(self, *_):
        pass

    def deal(self, run, jobs, models, lanes=None):
        out = {}
        for job in jobs:
            self.seen.append(job.seed)
            if job.condition.startswith("firm:"):
                lv = [float(job.condition.split(":")[1])] * 4
            else:
                lv = job.settings["controllers.firm-shaped.levels_mm"]
            slide = 3.2 - 0.5 * (lv[0] + lv[1]) + 0.5 * max(0.0, lv[3] - 2.0)
            row = {"error": None, "released_at_s": None, "seed": job.seed, "slide_p95_mm": max(slide, 0.0)}
            row.update(turn_p95_deg=5.0, task_tension_n=150.0 + 5.0 * sum(lv))
            out[job.key] = (row, {})
        return out


def test_the_baselines_are_fitted_on_tuning_seeds_with_the_known_answer():
    h = ScriptedHarness()
    plan = make_plan("hammer", trials=5)
    run = SimpleNamespace(name="hammer", task="hammer", seconds=60.0, tool={})
    out = fit_baselines(h, plan, run, ("none", "scheduled", "load-coupled", "firm-shaped", "firm:3"), {}, [])
    f = out["fitted"]
    assert f["scheduled"] == {"controllers.scheduled.level_mm": 3.0}
    assert f["load-coupled"] == {"controllers.load-coupled.work_mm": 3.0}
    assert f["firm-shaped"] == {"controllers.firm-shaped.levels_mm": [3.0, 3.0, 2.0, 2.0]}
    assert h.seen and all(s in seeds.TUNING for s in h.seen)  # never an evaluation seed
    assert out["seeds"]["range"] == "tuning" and out["frontier"]["t_min_level_mm"] == 3.0
    tried = {tuple(t["levels_mm"]): t["holds"] for t in out["firm_shaped_search"]}
    assert tried[(3.0, 3.0, 3.0, 3.0)] and not tried[(2.0, 3.0, 3.0, 3.0)] and tried[(3.0, 3.0, 2.0, 2.0)]
    assert fit_baselines(h, plan, run, ("none", "anticipatory"), {}, []) == {}  # nothing to fit


def test_where_no_uniform_squeeze_holds_the_shape_starts_at_the_tightest():
    class Never(ScriptedHarness):
        def deal(self, run, jobs, models, lanes=None):
            out = super().deal(run, jobs, models, lanes)
            for row, _ in out.values():
                row["slide_p95_mm"] += 10.0  # nothing holds
            return out

    h = Never()
    out = fit_baselines(
        h, make_plan("hammer"), SimpleNamespace(name="h", task="hammer", seconds=60.0, tool={}), ("firm-shaped",), {}, []
    )
    first = out["firm_shaped_search"][0]
    assert first["levels_mm"] == [5.0] * 4 and not first["holds"]
    assert "scheduled" not in out["fitted"]  # no level to script


def test_t_min_shaped_only_where_the_fitted_shape_holds():
    summ = {
        "firm-shaped": {"verdict": "holds", "task_tension_n": {"mean": 200.0}},
        "anticipatory": {"verdict": "holds", "task_tension_n": {"mean": 180.0}},
    }
    got = shaped_t_min(summ, {})
    assert got["t_min_shaped_n"] == 200.0 and got["tension_ratio_shaped"]["anticipatory"] == pytest.approx(0.9)
    summ["firm-shaped"]["verdict"] = "slides"
    assert shaped_t_min(summ, {})["t_min_shaped_n"] is None


class ScheduledPlant(ScriptedHarness):
    """``scheduled`` on a tool in bouts: it slides 3 mm (over the rule) when its squeeze comes less
    than 1 s before a bout or when it rests looser than the grasp posture; its tension is 150 N
    plus 5 N per mm at work, 2 N per mm at rest, and 1 N per second of lead (time squeezed early).
    The known answer: lead 1.2 s, rest 0 mm."""

    def deal(self, run, jobs, models, lanes=None):
        if not jobs[0].condition == "scheduled":
            return super().deal(run, jobs, models, lanes)
        out = {}
        for job in jobs:
            self.seen.append(job.seed)
            st = job.settings
            lead, rest, level = (
                st["controllers.scheduled.lead_s"],
                st["controllers.scheduled.rest_mm"],
                st["controllers.scheduled.level_mm"],
            )
            slide = 3.0 if lead < 1.0 or rest < 0 else 0.2
            row = {"error": None, "released_at_s": None, "seed": job.seed, "slide_p95_mm": slide, "turn_p95_deg": 5.0}
            row["task_tension_n"] = 150.0 + 5.0 * level + 2.0 * rest + 1.0 * lead
            out[job.key] = (row, {})
        return out


def test_scheduled_rest_and_lead_are_fitted_on_a_tool_in_bouts_with_the_known_answer():
    h = ScheduledPlant()
    run = SimpleNamespace(name="hb", task="hammer", seconds=60.0, tool={"bout_work_s": 10.0, "bout_rest_s": 10.0})
    out = fit_baselines(h, make_plan("hammer", trials=5), run, ("scheduled",), {}, [])
    assert out["fitted"]["scheduled"] == {
        "controllers.scheduled.level_mm": 3.0,
        "controllers.scheduled.rest_mm": 0.0,
        "controllers.scheduled.lead_s": 1.2,
    }
    tried = {(t["lead_s"], t["rest_mm"]): t["holds"] for t in out["scheduled_search"]}
    assert len(tried) == 9 and tried[(1.2, 2.0)] and not tried[(0.6, 0.0)] and not tried[(1.2, -1.0)]
    assert all(s in seeds.TUNING for s in h.seen)
    # a tool that works throughout has no rest inside the task window: only the level is fitted
    cont = fit_baselines(
        h, make_plan("hammer", trials=5), SimpleNamespace(name="h", task="hammer", seconds=60.0, tool={}), ("scheduled",), {}, []
    )
    assert cont["fitted"]["scheduled"] == {"controllers.scheduled.level_mm": 3.0} and "scheduled_search" not in cont

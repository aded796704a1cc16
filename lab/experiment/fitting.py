"""The baselines' settings, fitted per tool on tuning seeds before the tool's reported trials: what
a user would script, given the same chance to tune that the project's controllers had
(docs/method.md, "The yardstick").

* ``scheduled`` and ``load-coupled`` squeeze at the tool's least holding level of the firm curve
  measured on tuning seeds (whole millimetres), ``load-coupled`` at its stated margin above it;
* ``scheduled``'s rest level and lead, on a tool that works in bouts: the best of a grid
  (:data:`SCHEDULED_LEADS_S` x :data:`SCHEDULED_RESTS`) at the fitted level, by the same "better"
  as the shapes below (the default, 0.6 s and 0 mm, wins ties). A tool that works throughout has
  no rest inside the task window (effort and holding are counted there), so there the defaults stay;
* ``firm-shaped``: a coordinate search over the channels' levels from that uniform level (the
  tightest, 5 mm, where none holds): each channel 1 mm looser in turn, kept where the shape is
  better; then, if no shape holds yet, each 1 mm tighter. Better is: holding (every trial kept,
  the mean p95 figures within the rule) at less tension; or, while none holds, the least excess
  over the rule. Its evaluation on the reported seeds gives T_min_shaped (:func:`shaped_t_min`).

Nothing here sees an evaluation seed: the seeds come from :func:`grasp_stabilizer.lab.seeds.tuning_seeds`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from grasp_stabilizer.lab.experiment.figures import effort_key, frontier_of, summarize
from grasp_stabilizer.lab.experiment.jobs import Job
from grasp_stabilizer.lab.experiment.plan import COARSE_FRONTIER, Plan, TaskRun, split_arm
from grasp_stabilizer.lab.experiment.study import FITTED_PER_TOOL, LOAD_COUPLED, SCRIPTED, SHAPED
from grasp_stabilizer.lab.seeds import PER_SEED, TUNING, describe, tuning_seeds
from grasp_stabilizer.services.sim_hand import tasks as sim_tasks
from grasp_stabilizer.shared.model.evaluation import HoldingRule

#: Tuning trials per candidate (a quick plan: 1).
TUNING_TRIALS = 2
#: The firm-shaped search's step, mm, and its bounds (u_min is -5 mm).
SHAPE_STEP_MM, SHAPE_MAX_MM = 1.0, 5.0
#: ``scheduled``'s grid on a tool in bouts: leads, s, and rest levels, mm (``"half"``: half the
#: fitted working level, rounded to whole mm; -1 mm is looser than the grasp posture, as
#: ``anticipatory`` relaxes at rest). The default (0.6 s, 0 mm) comes first: it wins a tie.
SCHEDULED_LEADS_S = (0.6, 0.3, 1.2)
SCHEDULED_RESTS: tuple[float | str, ...] = (0.0, -1.0, "half")


def _score(s: dict[str, Any], rule: HoldingRule) -> tuple[int, float]:
    """Lower is better: (0, tension) for a shape that holds on its means, else (1, its excess over the rule)."""
    mean = lambda k: None if s.get(k) is None else s[k]["mean"]  # noqa: E731
    sl, tu = mean("slide_p95_mm"), mean("turn_p95_deg")
    if rule.holds(s["held_full"], s["trials"], sl, tu):
        return 0, float(mean(effort_key(s)) or 0.0)
    excess = 10.0 * (s["trials"] - s["held_full"])
    if rule.slide_mm is not None and sl is not None:
        excess += max(0.0, sl / rule.slide_mm - 1.0)
    if rule.turn_deg is not None and tu is not None:
        excess += max(0.0, tu / rule.turn_deg - 1.0)
    return 1, excess


def fit_baselines(h: Any, plan: Plan, run: TaskRun, conds: tuple[str, ...], models: dict[str, Any], lanes: Any) -> dict[str, Any]:
    """The settings of the baselines in ``conds`` for ``run``'s tool, from trials on tuning seeds
    dealt to ``lanes`` by the harness ``h``: ``{"seeds", "frontier", "fitted": {condition:
    settings}, "firm_shaped_search": [...]}``; ``{}`` when ``conds`` has none of them."""
    # (a baseline with another arm after @ runs at the settings fitted for it)
    want = list(dict.fromkeys(b for b in (split_arm(c)[0] for c in conds) if b in (SCRIPTED, *FITTED_PER_TOOL)))
    if not want:
        return {}
    n = 1 if plan.quick else TUNING_TRIALS
    seeds = tuning_seeds(n, TUNING.start + PER_SEED * plan.seed)
    rule = sim_tasks.get(run.task).holding
    tuner = Tuner(h, run, seeds, models, lanes, rule)
    jobs = [Job(("curve", c, k), c, sd, k, n, None, "(tuning)") for k, sd in enumerate(seeds) for c in COARSE_FRONTIER]
    done = h.deal(run, jobs, models, lanes)
    rows = {c: [done[("curve", c, k)][0] for k in range(n)] for c in COARSE_FRONTIER}
    fr = frontier_of(summarize(rows, run.seconds, rule), rule)
    level = fr["t_min_level_mm"]
    fitted: dict[str, dict[str, Any]] = {}
    if level is not None:
        if SCRIPTED in want:
            fitted[SCRIPTED] = {"controllers.scheduled.level_mm": level}
        if LOAD_COUPLED in want:
            fitted[LOAD_COUPLED] = {f"controllers.{LOAD_COUPLED}.work_mm": level}
    out: dict[str, Any] = {
        "seeds": describe("tuning", seeds),
        "frontier": {k: fr[k] for k in ("points", "t_min_n", "t_min_sampled_n", "t_min_level_mm")},
        "fitted": fitted,
    }
    if SCRIPTED in fitted and _in_bouts(run):
        best, search = scheduled_search(tuner, float(level), quick=plan.quick)
        fitted[SCRIPTED] = best
        out["scheduled_search"] = search
    if SHAPED in want:
        start = level if level is not None else SHAPE_MAX_MM
        shape, search = shaped_search(tuner, start, max_tries=2 if plan.quick else None)
        fitted[SHAPED] = {"controllers.firm-shaped.levels_mm": shape}
        out["firm_shaped_search"] = search
    h.log(f"{run.name}: fitted on tuning seeds {seeds}: {fitted or 'nothing (no squeeze holds)'}")
    return out


def _in_bouts(run: TaskRun) -> bool:
    from grasp_stabilizer.services.sim_hand.scene import tool_params

    return bool(tool_params(run.task, **run.tool).in_bouts)


@dataclass(frozen=True)
class Tuner:
    """Trials of one tool on its tuning seeds, dealt to ``lanes`` by the harness ``h``."""

    h: Any
    run: TaskRun
    seeds: list[int]
    models: dict[str, Any]
    lanes: Any  # a list, or a callable that gives the lanes free now (asked at each deal)
    rule: HoldingRule

    def tried(self, cond: str, settings: dict[str, Any], tag: str) -> tuple[dict[str, Any], tuple[int, float]]:
        """``cond`` with ``settings`` over the tuning seeds: its summary and its score (:func:`_score`)."""
        n = len(self.seeds)
        jobs = [Job((cond, k), cond, sd, k, n, settings, tag) for k, sd in enumerate(self.seeds)]
        done = self.h.deal(self.run, jobs, self.models, self.lanes)
        s = summarize({cond: [done[(cond, k)][0] for k in range(n)]}, self.run.seconds, self.rule)[cond]
        return s, _score(s, self.rule)


def _figures(s: dict[str, Any], score: tuple[int, float]) -> dict[str, Any]:
    mean = lambda k: None if s.get(k) is None else s[k]["mean"]  # noqa: E731
    return {
        "holds": score[0] == 0,
        "tension_n": mean(effort_key(s)),
        "slide_p95_mm": mean("slide_p95_mm"),
        "turn_p95_deg": mean("turn_p95_deg"),
        "kept": s["held_full"],
        "trials": s["trials"],
    }


def scheduled_search(t: Tuner, level_mm: float, quick: bool = False) -> tuple[dict[str, float], list[dict[str, Any]]]:
    """``scheduled``'s best (lead, rest) at ``level_mm`` over the grid of the module's docstring
    (a quick plan: its first two points): (its settings, every point tried with its figures)."""
    grid = [
        (lead, float(round(level_mm / 2.0)) if rest == "half" else float(rest))
        for rest in SCHEDULED_RESTS
        for lead in SCHEDULED_LEADS_S
    ]
    grid = list(dict.fromkeys(grid))[: 2 if quick else None]
    best: dict[str, float] | None = None
    best_score: tuple[int, float] | None = None
    log: list[dict[str, Any]] = []
    for lead, rest in grid:
        st = {
            "controllers.scheduled.level_mm": level_mm,
            "controllers.scheduled.rest_mm": rest,
            "controllers.scheduled.lead_s": lead,
        }
        s, sc = t.tried(SCRIPTED, st, f"(tuning lead {lead:g} s, rest {rest:g} mm)")
        log.append({"lead_s": lead, "rest_mm": rest, **_figures(s, sc)})
        if best_score is None or sc < best_score:
            best, best_score = st, sc
    assert best is not None
    return best, log


def shaped_search(t: Tuner, start_mm: float, max_tries: int | None = None) -> tuple[list[float], list[dict[str, Any]]]:
    """The coordinate search of the module's docstring: (the best shape, every shape tried with
    its figures). ``max_tries``: at most this many shapes (a quick plan's check of the harness)."""
    m = t.h.cfg.hand.n_muscles
    tried: dict[tuple[float, ...], tuple[int, float]] = {}
    log: list[dict[str, Any]] = []

    def score(shape: tuple[float, ...]) -> tuple[int, float]:
        if shape not in tried:
            st = {"controllers.firm-shaped.levels_mm": list(shape)}
            s, tried[shape] = t.tried(SHAPED, st, "(tuning " + "/".join(f"{x:g}" for x in shape) + ")")
            log.append({"levels_mm": list(shape), **_figures(s, tried[shape])})
        return tried[shape]

    best = tuple([float(start_mm)] * m)
    best_score = score(best)
    for step in (-SHAPE_STEP_MM, SHAPE_STEP_MM):
        if step > 0 and best_score[0] == 0:
            break  # it holds: tightening only costs effort
        for c in range(m):
            cand = list(best)
            cand[c] = float(np.clip(cand[c] + step, 0.0, SHAPE_MAX_MM))
            cand_t = tuple(cand)
            if cand_t == best or (max_tries is not None and len(tried) >= max_tries):
                continue
            sc = score(cand_t)
            if sc < best_score:
                best, best_score = cand_t, sc
    return list(best), log


def shaped_t_min(summary: dict[str, dict[str, Any]], frontier: dict[str, Any]) -> dict[str, Any]:
    """T_min_shaped: the mean task tension of the fitted ``firm-shaped`` on the reported seeds
    where it holds (its verdict), else None; and every condition's ratio against it."""
    s = summary.get(SHAPED)
    tn = None
    if s is not None and s.get("verdict") == "holds" and s.get(effort_key(s)):
        tn = float(s[effort_key(s)]["mean"])
    ratios = {}
    for c, sc in summary.items():
        k = effort_key(sc)
        ratios[c] = None if tn is None or sc.get(k) is None else sc[k]["mean"] / tn
    return {"t_min_shaped_n": tn, "tension_ratio_shaped": ratios}

"""The paper's experiments, redone in simulation over the running services (lockstep clock).

``grasp-stabilizer experiment {hammer,vacuum,broom,training,all}``: for every tool, Variable and
Constant Search data are collected through hand-IO and a model is trained on each (made once per
tool and cached on disk by everything they depend on); then every trial grasps, captures
``s_keep`` and runs the task under each condition from the same seed:

* ``none`` - feedforward only (the grasp posture ``l_target_0``, u = 0);
* ``stabilizer`` - the paper's optimiser over the model trained on Variable Search data;
* ``stabilizer-constant`` - the same over the model trained on Constant Search data;
* ``reactive`` - PI on the summed load cells, one common tightening (no model);
* ``mppi`` - a sampling optimiser over the Variable model and the same loss, same budget;
* ``firm`` - the grasp posture squeezed by ``controllers.firm.squeeze_mm`` throughout (no model);
* ``adaptive`` - the project's stabilizer (:mod:`grasp_stabilizer.services.optimizer.controllers.adaptive`)
  over a model trained on the static Variable Search mixed with search during the task motion
  (``task`` models), fine-tuned online while it runs.

Every condition runs through the optimizer service (``optimizer/control`` picks the algorithm,
model and seed), so every figure is measured through the same bus, gate and clock.

The plan (:func:`make_plan`) is validated before any service starts; a trial that fails is
reported with its reason and the others still run.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from grasp_stabilizer.services.sim_hand import tasks as sim_tasks
from grasp_stabilizer.shared import controllers
from grasp_stabilizer.shared.config import Config, with_overrides
from grasp_stabilizer.shared.evaluation import (
    COUPLING_DETREND_S,
    EVAL_MARKS_S,
    HoldingRule,
    effort_figures_n,
    l_eval_marks,
    l_eval_phase,
    load_coupling,
    mark_key,
    t_min,
    tension_figures_n,
    trial_steps,
)
from grasp_stabilizer.shared.losses import moving_average


#: Every condition, from the controller registry (a controller may give several, e.g. the stabilizer
#: over a model from Variable or from Constant Search); plug-ins' conditions are added when loaded.
def conditions_all() -> tuple[str, ...]:
    return tuple(controllers.conditions())


CONDITIONS: tuple[str, ...] = conditions_all()


def experiments_all() -> tuple[str, ...]:
    """One experiment per registered task (plug-ins' too), ``training`` and ``all``."""
    return (*sim_tasks.names(), "frontier", "training", "all")


#: The firm curve's levels: a constant squeeze from 0 to 5 mm (u_min is -5 mm) in 0.5 mm steps.
FRONTIER_LEVELS_MM: tuple[float, ...] = tuple(round(0.5 * k, 1) for k in range(11))


def frontier_conditions(levels: tuple[float, ...] = FRONTIER_LEVELS_MM) -> tuple[str, ...]:
    """``firm:<level>`` for every level of the firm curve."""
    return tuple(f"firm:{lv:g}" for lv in levels)


def task_seconds(task: str) -> float:
    """The paper's trial length of a task (hammering and brooming 60 s, vacuuming 70 s): the task's own."""
    return sim_tasks.get(task).trial_s


EXPERIMENTS: tuple[str, ...] = experiments_all()
#: Tools the stabilizer was not tuned for, run by ``experiment all`` on the hammer task.
VARIANTS: dict[str, tuple[str, dict[str, float]]] = {  # name -> (task, tool overrides)
    "hammer-heavy": ("hammer", {"mass_kg": 0.5}),  # +43 % mass
    "hammer-slick": ("hammer", {"grip_friction": 0.5}),  # a smoother handle (0.7 by default)
    # tool use in bouts, and an irregular rhythm (no controller can win by learning one)
    "hammer-bouts": ("hammer", {"bout_work_s": 10.0, "bout_rest_s": 10.0}),
    "hammer-irregular": ("hammer", {"tempo_jitter": 0.2, "amplitude_jitter": 0.2}),
    "broom-bouts": ("broom", {"bout_work_s": 10.0, "bout_rest_s": 10.0}),
    "broom-irregular": ("broom", {"tempo_jitter": 0.2, "amplitude_jitter": 0.2}),
}
#: What the variants of `all` are there to show, beside the firm curve (the paper's tools run every condition):
#: the stabilizers and the baselines a user would try first; in bouts also the anticipatory stabilizer's ablations.
VARIANT_CONDITIONS = ("none", "reactive", "scheduled", "adaptive", "anticipatory")
BOUT_CONDITIONS = VARIANT_CONDITIONS + ("anticipatory-noplan", "anticipatory-noreflex", "anticipatory-noeffort")
#: The firm curve `all` measures at first (whole mm), refined below the lightest level that holds.
COARSE_FRONTIER = frontier_conditions(tuple(float(k) for k in range(6)))

#: The tool fields that describe the motion, not the tool: models are shared across them.
MOTION_FIELDS = ("bout_work_s", "bout_rest_s", "tempo_jitter", "amplitude_jitter")
LONG_RUN_S = 300.0  # the long hammer run of `experiment all`: does online adaptation keep improving the model?
CACHE_FORMAT = 2  # bump when what a cached dataset or model means changes
TASK_MODES = ("task", "plan", "plan-blind")  # the models whose data include a search during the task ...
TASK_SEARCH_FORMAT = 2  # ... and what that search records (2: filled to its rows over re-grasps); bump as CACHE_FORMAT


class ExperimentError(ValueError):
    """The experiment asked for cannot run; the message says what to change."""


@dataclass(frozen=True)
class TaskRun:
    """One tool on one task: its name in the results, the task, the tool overrides, the trial length."""

    name: str
    task: str
    tool: dict[str, float]
    seconds: float
    conditions: tuple[str, ...] | None = None  # None: the plan's; a variant of `all` runs the ones it is there for


@dataclass(frozen=True)
class Plan:
    """A validated experiment: what runs, how often, from which seed."""

    experiment: str
    runs: tuple[TaskRun, ...]
    training: bool
    trials: int
    seed: int
    conditions: tuple[str, ...]
    search_episodes: int = (
        5  # 5 x 180 steps = 900 samples = the paper's 3 minutes at 5 Hz; quick: 2 x 120 (the least that holds a test block)
    )
    episode_steps: int = 180
    epochs: int | None = None  # None: train.epochs of the config (the paper's 300)
    training_seeds: int = 3
    quick: bool = False
    pre_roll_s: float = 3.0  # control runs this long from the grasp before the task motion starts
    refine_frontier: bool = False  # the firm curve at whole mm, refined by the half level below T_min's (all)
    long_s: float = 0.0  # > 0: a long stabilized hammer run, adaptive with and without its online fine-tunes (all: 300 s)

    def describe(self) -> str:
        what = ", ".join(f"{r.name} ({r.seconds:g} s)" for r in self.runs) or "-"
        return (
            f"{self.experiment}: {what}; {self.trials} trial(s) x {len(self.conditions)} conditions"
            + (f"; training curves over {self.training_seeds} seed(s)" if self.training else "")
            + (f"; a {self.long_s:g} s hammer run with and without online adaptation" if self.long_s else "")
            + (" [quick]" if self.quick else "")
        )


def make_plan(
    experiment: str,
    trials: int = 5,
    seconds: float | None = None,
    seed: int = 0,
    conditions: str | list[str] | tuple[str, ...] | None = None,
    tool: dict[str, float | None] | None = None,
    quick: bool = False,
    training_seeds: int = 3,
    epochs: int | None = None,
    pre_roll_s: float = 3.0,
    long_s: float | None = None,
    task: str | None = None,
    refine_frontier: bool | None = None,
) -> Plan:
    """Check everything asked for and resolve it into a :class:`Plan`; :class:`ExperimentError`
    with a clear message otherwise (before any service starts or any simulation runs)."""
    if long_s is not None and not (0.0 <= long_s <= 3600.0):
        raise ExperimentError(f"--long must be between 0 and 3600 s, got {long_s:g}")
    if not (0.0 <= pre_roll_s <= 60.0):
        raise ExperimentError(f"--pre-roll must be between 0 and 60 s, got {pre_roll_s:g}")
    from grasp_stabilizer.services.sim_hand.scene import ToolError, tool_params

    if experiment not in experiments_all():
        raise ExperimentError(f"unknown experiment {experiment!r}; choose one of {', '.join(experiments_all())}")
    if experiment == "frontier":
        if task not in sim_tasks.names():
            raise ExperimentError(
                f"experiment frontier needs a task: `experiment frontier TASK`, one of {', '.join(sim_tasks.names())}"
                + (f" (got {task!r})" if task else "")
            )
        conditions = conditions or list(frontier_conditions())
    elif task is not None:
        raise ExperimentError(f"a second argument ({task!r}) is only for `experiment frontier TASK`")
    if isinstance(conditions, str):
        conditions = [c.strip() for c in conditions.split(",") if c.strip()]
    known = conditions_all()
    # `all` runs the firm curve on every tool beside the conditions, so each gets its tension_ratio
    # `all` runs the firm curve on every tool beside the conditions (firm:4 stands for the 4 mm `firm`),
    # so each gets its tension_ratio
    conds = (
        tuple(conditions)
        if conditions
        else (tuple(c for c in known if c != "firm") + COARSE_FRONTIER if experiment == "all" else known)
    )
    unknown = []
    for c in conds:
        try:
            controllers.condition(c)
        except KeyError:
            unknown.append(c)
        except ValueError as err:
            raise ExperimentError(str(err)) from None
    if unknown:
        raise ExperimentError(
            f"unknown condition(s) {', '.join(map(repr, unknown))}; choose from {', '.join(known)} "
            f"(a controller with a parameter also as NAME:VALUE, e.g. firm:2.5)"
        )
    if len(set(conds)) != len(conds):
        raise ExperimentError(f"a condition is named twice: {', '.join(conds)}")
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
        raise ExperimentError(f"--trials must be a whole number >= 1, got {trials!r}")
    if seconds is not None and not (0 < seconds <= 600):
        raise ExperimentError(f"--seconds must be in (0, 600], got {seconds!r}")
    if seed < 0:
        raise ExperimentError(f"--seed must be >= 0, got {seed}")
    if training_seeds < 1:
        raise ExperimentError(f"--training-seeds must be >= 1, got {training_seeds}")
    if epochs is not None and epochs < 1:
        raise ExperimentError(f"--epochs must be >= 1, got {epochs}")
    overrides = {k: v for k, v in (tool or {}).items() if v is not None}
    if overrides and experiment == "all":
        raise ExperimentError(
            "tool overrides go with one task (e.g. `experiment hammer --tool-mass 0.5`); `all` runs its own variants"
        )

    if quick:
        trials, seconds, training_seeds, epochs = 1, seconds or 3.0, 1, epochs or 3
    tasks = {"all": list(sim_tasks.names()), "training": [], "frontier": [task]}.get(experiment, [experiment])
    runs = []
    for task in tasks:
        runs.append(TaskRun(task, task, dict(overrides), float(seconds or task_seconds(task))))
    if experiment == "all":
        for name, (task, over) in VARIANTS.items():
            mine = BOUT_CONDITIONS if "bout_work_s" in over else VARIANT_CONDITIONS
            if name in ("hammer-heavy", "hammer-slick"):
                mine = mine + ("stabilizer",)
            mine = tuple(c for c in conds if c in mine or c.startswith("firm:"))
            runs.append(TaskRun(name, task, dict(over), float(seconds or task_seconds(task)), mine))
    for r in runs:
        try:
            tool_params(r.task, **r.tool)  # type: ignore[arg-type]
        except (ToolError, TypeError) as err:
            raise ExperimentError(f"{r.name}: {err}") from None
    return Plan(
        experiment=experiment,
        runs=tuple(runs),
        training=experiment in ("training", "all"),
        trials=trials,
        seed=seed,
        conditions=conds,
        search_episodes=2 if quick else 5,
        episode_steps=120 if quick else 180,
        epochs=epochs,
        training_seeds=training_seeds,
        quick=quick,
        pre_roll_s=float(pre_roll_s),
        refine_frontier=(experiment == "all" and not conditions) if refine_frontier is None else refine_frontier,
        long_s=float(long_s)
        if long_s is not None
        else (LONG_RUN_S if experiment == "all" and not quick and {"adaptive", "adaptive-frozen"} <= set(conds) else 0.0),
    )


# --- the cache of datasets and models -------------------------------------------------------------
def cache_key(
    cfg: Config,
    task: str,
    tool: dict[str, float],
    mode: str,
    search_seed: int,
    episodes: int,
    episode_steps: int,
    train_seed: int,
    epochs: int | None,
) -> str:
    """A digest of everything a trained model depends on: the resolved tool, the search, the data's
    size and seeds, the hand, limits, model and training configuration, and the simulated physics
    itself (:func:`physics_digest`: the hand model, the task code, MuJoCo's version)."""
    from grasp_stabilizer.services.sim_hand.scene import physics_digest, tool_params

    tp = tool_params(task, **tool).model_dump()  # type: ignore[arg-type]
    material = {
        "format": CACHE_FORMAT,
        "physics": physics_digest(),
        "task": task,
        "tool": tp,
        "mode": mode,
        "search_seed": search_seed,
        "episodes": episodes,
        "episode_steps": episode_steps,
        "train_seed": train_seed,
        "epochs": epochs or cfg.train.epochs,
        "cfg": {k: getattr(cfg, k).model_dump(mode="json") for k in ("hand", "limits", "model", "search", "train", "control")},
    }
    if mode in TASK_MODES:
        # a search during the task fills its rows over several recordings (TASK_SEARCH_MAX_RECORDINGS)
        material["task_search"] = TASK_SEARCH_FORMAT
    return hashlib.sha256(json.dumps(material, sort_keys=True).encode()).hexdigest()[:16]


class ModelCache:
    """``index.json`` beside the services' data: cache key -> datasets, model version, curves."""

    def __init__(self, root: str | Path):
        self.path = Path(root) / "experiment-cache.json"
        self.entries: dict[str, Any] = json.loads(self.path.read_text()) if self.path.exists() else {}

    def get(self, k: str) -> dict[str, Any] | None:
        return self.entries.get(k)

    def put(self, k: str, entry: dict[str, Any]) -> None:
        self.entries[k] = entry
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.entries, indent=1))
        os.replace(tmp, self.path)  # atomic: an interrupted run never leaves half an index


# --- figures of one trial ---------------------------------------------------------------------------
def trial_row(
    seed: int,
    l_eval: np.ndarray,
    u: np.ndarray,
    truth: dict[str, Any],
    opt_ms: list[float],
    seconds: float,
    rate_hz: float,
    phase_rad: list[float | None] | None = None,
    phase_mark_rad: float = 0.0,
    tension_n: np.ndarray | None = None,
    pred_error: list[tuple[int, float, float]] | None = None,
    effort_tension_n: np.ndarray | None = None,
    coupling: dict[str, float | None] | None = None,
) -> dict[str, Any]:
    """The per-trial object of the JSON. ``smoothness`` is mean |u[t+1] - u[t]| over steps and
    muscles in mm per step; ``l_eval_ma_<k>s`` is None where the trial was shorter than k s;
    ``l_eval_phase`` is L_eval at the task's phase mark averaged over the cycles of the last 30 s
    (None without a complete cycle); ``mean_tension_n`` / ``peak_tension_n`` the summed muscle
    tension over all the time the controller was in charge, the pre-roll included, and its peak;
    ``rms_tension_n`` its RMS; ``tool_slide_abs_mm`` |slide|; ``load_lag_s`` / ``load_corr`` how
    the tension follows the tool's load (:func:`~grasp_stabilizer.shared.evaluation.load_coupling`;
    None without load samples); ``pred_error`` / ``pred_error_T`` the model's mean error predicting
    the states that came, 1 and T steps ahead (None without a model, or for a controller without one)."""
    row: dict[str, Any] = {"seed": seed, **l_eval_marks(l_eval, seconds, rate_hz)}
    row["tool_slide_mm"] = float(truth["tool_slide_mm"])
    row["tool_rot_deg"] = float(truth["tool_rot_deg"])
    row["released_at_s"] = truth.get("released_at_s")
    # u is in model units (mm/10 from l_target_0): x10 for mm
    row["smoothness"] = float(np.mean(np.abs(np.diff(u, axis=0)))) * 10.0 if len(u) > 1 else 0.0
    row["opt_median_ms"] = float(np.median(opt_ms)) if opt_ms else None
    row["opt_p99_ms"] = float(np.percentile(opt_ms, 99)) if opt_ms else None
    row["l_eval_phase"] = l_eval_phase(l_eval, phase_rad, phase_mark_rad, rate_hz) if phase_rad else None
    row["tool_slide_abs_mm"] = abs(row["tool_slide_mm"])
    effort = effort_tension_n if effort_tension_n is not None and len(effort_tension_n) else tension_n
    row["mean_tension_n"], row["rms_tension_n"] = effort_figures_n(effort if effort is not None else [])
    row["peak_tension_n"] = tension_figures_n(effort if effort is not None else [])[1]
    row["load_lag_s"] = (coupling or {}).get("lag_s")
    row["load_corr"] = (coupling or {}).get("corr")
    row["load_detrend_s"] = COUPLING_DETREND_S  # the coupling's series taken about their moving mean over this (0: plain means)
    row["pred_error"] = float(np.mean([p[1] for p in pred_error])) if pred_error else None
    row["pred_error_T"] = float(np.mean([p[2] for p in pred_error])) if pred_error else None
    row["error"] = None
    return row


def failed_row(seed: int, error: str) -> dict[str, Any]:
    row: dict[str, Any] = {"seed": seed, **{mark_key(s): None for s in EVAL_MARKS_S}}
    row.update(
        tool_slide_mm=None,
        tool_rot_deg=None,
        released_at_s=None,
        smoothness=None,
        l_eval_phase=None,
        mean_tension_n=None,
        rms_tension_n=None,
        peak_tension_n=None,
        tool_slide_abs_mm=None,
        load_lag_s=None,
        load_corr=None,
        load_detrend_s=None,
        pred_error=None,
        pred_error_T=None,
        opt_median_ms=None,
        opt_p99_ms=None,
        error=error,
    )
    return row


#: figures averaged over the trials that kept the tool only: a released tool's pose means nothing
HELD_ONLY = ("tool_slide_mm", "tool_slide_abs_mm", "tool_rot_deg", "l_eval_phase")
SUMMARY_FIGURES = [mark_key(m) for m in EVAL_MARKS_S] + [
    "tool_slide_mm",
    "tool_slide_abs_mm",
    "tool_rot_deg",
    "smoothness",
    "l_eval_phase",
    "mean_tension_n",
    "rms_tension_n",
    "peak_tension_n",
    "load_lag_s",
    "load_corr",
    "pred_error",
    "pred_error_T",
    "opt_median_ms",
    "opt_p99_ms",
]


def summarize(
    conditions: dict[str, list[dict[str, Any]]], seconds: float, rule: HoldingRule | None = None
) -> dict[str, dict[str, Any]]:
    """Per condition: mean and standard deviation of each figure over the trials that ran (the
    tool's pose over the trials that kept it), how many kept the tool for the whole run, how many
    dropped it, and whether it holds under the task's ``rule``."""
    rule = rule or HoldingRule()
    out: dict[str, dict[str, Any]] = {}
    for name, rows in conditions.items():
        ok = [r for r in rows if r["error"] is None]
        kept = [r for r in ok if r["released_at_s"] is None]
        s: dict[str, Any] = {
            "trials": len(rows),
            "failed": len(rows) - len(ok),
            "held_full": len(kept),
            "dropped": len(ok) - len(kept),
        }
        for k in SUMMARY_FIGURES:
            vals = [r.get(k) for r in (kept if k in HELD_ONLY else ok) if r.get(k) is not None]
            s[k] = {"mean": float(np.mean(vals)), "std": float(np.std(vals)), "n": len(vals)} if vals else None
        s["released_at_s"] = [r["released_at_s"] for r in ok if r["released_at_s"] is not None]
        mean = lambda k: None if s[k] is None else s[k]["mean"]  # noqa: E731
        s["holds"] = rule.holds(len(kept), len(rows), mean("tool_slide_abs_mm"), mean("tool_rot_deg"))
        out[name] = s
    return out


def frontier_of(summary: dict[str, dict[str, Any]], rule: HoldingRule) -> dict[str, Any]:
    """The firm curve in ``summary`` (its ``firm:<mm>`` conditions): the points, T_min, and every
    condition's ``tension_ratio`` = mean tension / T_min (None where T_min is None)."""
    points = []
    for cond, s in summary.items():
        base, _, level = cond.partition(":")
        if base != "firm" or not level:
            continue
        mean = lambda k: None if s[k] is None else s[k]["mean"]  # noqa: E731
        points.append(
            {
                "level_mm": float(level),
                "mean_tension_n": mean("mean_tension_n"),
                "rms_tension_n": mean("rms_tension_n"),
                "tool_slide_mm": mean("tool_slide_abs_mm"),
                "tool_rot_deg": mean("tool_rot_deg"),
                "kept": s["held_full"],
                "trials": s["trials"],
                "holds": s["holds"],
                "condition": cond,
            }
        )
    points.sort(key=lambda p: p["level_mm"])
    tn, tl = t_min(points, rule)
    ratios = {
        c: (None if tn is None or s["mean_tension_n"] is None else s["mean_tension_n"]["mean"] / tn) for c, s in summary.items()
    }
    return {"points": points, "t_min_n": tn, "t_min_level_mm": tl, "rule": rule.describe(), "tension_ratio": ratios}


# --- running it over the bus ------------------------------------------------------------------------
@dataclass
class Harness:
    """What a running experiment needs: the processes, the client, the cache, where to log."""

    launch: Any
    client: Any
    cfg: Config
    cache: ModelCache
    log: Callable[[str], None] = print
    fresh: bool = False
    before_trial: Callable[["Harness", str, str, int], None] | None = None  # (self, run name, condition, trial): a test hook
    made: set[str] = field(default_factory=set)  # cache keys made by this run
    pre_roll_s: float = 0.0  # control from the grasp this long before the task motion
    scheduled_level_mm: float | None = None  # the running tool's T_min level, once its firm curve is measured

    def revive(self) -> None:
        """Restart whatever service died (a failed trial must not take the next ones with it)."""
        dead = self.launch.dead()
        if dead:
            self.log(f"restarting {', '.join(dead)} (exited)")
            try:
                self.client.wait_gone(tuple(dead), timeout_s=15.0)  # so that "up" below is the new process
            except TimeoutError:
                pass
            self.launch.revive()
            self.client.wait_up(timeout_s=60.0)

    def model(self, plan: Plan, run: TaskRun, mode: str, search_seed: int, train_seed: int = 0) -> dict[str, Any]:
        """Search data and a trained model for ``run``'s tool (from the cache when it has them).
        Models are per tool, not per motion schedule: a tool's motion fields (bouts, jitter) are
        left out of the search and the cache key, so the tool used in bouts or at an irregular
        tempo runs over the very models of the tool (a user trains once per tool)."""
        if any(k in MOTION_FIELDS for k in run.tool):
            run = TaskRun(
                run.task,
                run.task if not {k for k in run.tool if k not in MOTION_FIELDS} else run.name,
                {k: v for k, v in run.tool.items() if k not in MOTION_FIELDS},
                run.seconds,
            )
        from grasp_stabilizer.shared.msgs import ModelQuery

        if mode == "plan-blind":  # the motion-aware model's very data, trained without the plan: the ablation
            base = self.model(plan, run, "plan", search_seed, train_seed)
            k = cache_key(
                self.cfg, run.task, run.tool, mode, search_seed, plan.search_episodes, plan.episode_steps, train_seed, plan.epochs
            )
            hit = self.cache.get(k) if (not self.fresh or k in self.made) else None
            if hit is None:
                t0 = time.perf_counter()
                version = self.client.train(base["datasets"], epochs=plan.epochs, seed=train_seed, plan_features=[])
                hit = {**base, "model_version": version, "mode": mode, "train_s": time.perf_counter() - t0, "search_s": 0.0}
                self.cache.put(k, hit)
                self.made.add(k)
                self.log(f"{run.name}: {mode} model {version} on the plan model's data, without the plan")
            return hit
        k = cache_key(
            self.cfg, run.task, run.tool, mode, search_seed, plan.search_episodes, plan.episode_steps, train_seed, plan.epochs
        )
        # --fresh ignores what earlier runs made, not what this run made a moment ago
        hit = self.cache.get(k) if (not self.fresh or k in self.made) else None
        if hit is not None:
            try:
                rep = self.client.bus.query("model/get", ModelQuery(version=hit["model_version"]), timeout_s=30.0)
                if rep.ok:
                    self.log(f"{run.name}: {mode} model {hit['model_version']} from the cache ({k})")
                    return hit
            except Exception:  # noqa: BLE001 - a stale cache entry: make it again
                pass
        t0 = time.perf_counter()
        self.revive()
        ids = []
        # "task": the static Variable Search mixed with search during the task motion (the adaptive model)
        static_mode = "variable" if mode in ("task", "plan") else mode
        for e in range(plan.search_episodes):
            sim_seed = search_seed * 1000 + e
            self.client.control(op="set_mode", mode="hold")
            self.client.reset(seed=sim_seed, task=run.task, tool=run.tool)
            ids.append(self.client.collect(plan.episode_steps, mode=static_mode, seed=sim_seed, tool=run.name))
        if mode in ("task", "plan"):
            n_task = 2 if plan.quick else self.cfg.search.task_episodes
            tool = dict(run.tool)
            if mode == "plan" and not tool.get("bout_work_s"):  # the plan model's search runs in bouts
                tool.update(bout_work_s=self.cfg.search.plan_bouts_s[0], bout_rest_s=self.cfg.search.plan_bouts_s[1])
            ids += self.client.collect_during_task(n_task, plan.episode_steps, search_seed, run.task, tool, run.name)
        t_search = time.perf_counter() - t0
        from grasp_stabilizer.services.sim_hand.sim import HandSim

        version = self.client.train(
            ids, epochs=plan.epochs, seed=train_seed, plan_features=list(HandSim.PLAN_FEATURES) if mode == "plan" else []
        )
        # the curves from the artifact itself (progress messages may be coalesced on the way)
        from grasp_stabilizer.shared.predictive_model import read_artifact

        rep = self.client.bus.query("model/get", ModelQuery(version=version), timeout_s=30.0)
        header, _ = read_artifact(rep.artifact)
        curves = {"train_loss": header.train_curve, "test_loss": header.test_curve, "hold_test_loss": header.hold_test_loss}
        t_train = time.perf_counter() - t0 - t_search
        entry = {
            "model_version": version,
            "datasets": ids,
            "mode": mode,
            "task": run.task,
            "tool": run.tool,
            "search_seed": search_seed,
            "train_seed": train_seed,
            **curves,
            "search_s": t_search,
            "train_s": t_train,
        }
        self.cache.put(k, entry)
        self.made.add(k)
        searched = (
            f"variable search {plan.search_episodes} x {plan.episode_steps} steps + {len(ids) - plan.search_episodes} "
            f"episodes during the task motion" + (" (in bouts, the arm's plan recorded)" if mode == "plan" else "")
            if mode in ("task", "plan")
            else f"{mode} search {plan.search_episodes} x {plan.episode_steps} steps"
        )
        self.log(
            f"{run.name}: {searched} in {t_search:.1f} s, "
            f"model {version} in {t_train:.1f} s (test L_origin {curves['test_loss'][-1] if curves['test_loss'] else float('nan'):.4f})"
        )
        return entry

    def trial(
        self, run: TaskRun, condition: str, trial_seed: int, models: dict[str, Any]
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """One trial of ``condition``: (the JSON row, the time series for the plots)."""
        from grasp_stabilizer.apps.system import TrialFailed

        algorithm, which, settings = controllers.condition(condition)
        if condition == "scheduled" and self.scheduled_level_mm is not None:
            settings = {"controllers.scheduled.level_mm": self.scheduled_level_mm}  # the tool's T_min level, measured just before
        rate = self.cfg.control.rate_hz
        try:
            self.revive()
            # every condition runs through the optimizer service, its registered controller over
            # the model its condition names (if any)
            version = None
            if which is not None:
                entry = models.get(which)
                if isinstance(entry, Exception) or entry is None:
                    raise TrialFailed(f"no {which} model: {entry}")
                version = entry["model_version"]
            self.client.configure_optimizer(
                algorithm=algorithm, model_version=version, seed=trial_seed % 2**31, settings=settings
            )
            steps = trial_steps(run.seconds, rate)
            tr = self.client.trial(
                steps, "optimizer", seed=trial_seed, task=run.task, tool=run.tool, pre_roll_steps=round(self.pre_roll_s * rate)
            )
        except Exception as err:  # noqa: BLE001 - reported in the JSON, the next trial runs
            return failed_row(trial_seed, f"{type(err).__name__}: {err}"), {}
        row = trial_row(
            trial_seed,
            tr.l_eval,
            tr.u,
            tr.truth,
            tr.opt_ms if controllers.get(algorithm).timed else [],
            run.seconds,
            rate,
            phase_rad=tr.phase_rad,
            phase_mark_rad=sim_tasks.get(run.task).phase_mark,
            tension_n=tr.tension_n,
            pred_error=tr.pred_error if which is not None else None,
            effort_tension_n=tr.effort_tension_n,
            coupling=load_coupling(tr.load_tension_n, tr.load_n, tr.load_dt_s),
        )
        ma = moving_average(tr.l_eval, max(1, round(2.0 * rate)))
        series = {"l_eval_ma": [round(float(x), 5) for x in ma], "tool_slide_mm": [round(float(x), 3) for x in tr.tool_slide_mm]}
        return row, series

    def run_task(self, plan: Plan, run: TaskRun) -> dict[str, Any]:
        """Every trial of every condition on one tool."""
        from grasp_stabilizer.services.sim_hand.scene import tool_params

        t0 = time.perf_counter()
        tp = tool_params(run.task, **run.tool)  # type: ignore[arg-type]
        models: dict[str, Any] = {}
        for mode in sorted({controllers.condition(c)[1] for c in (run.conditions or plan.conditions)} - {None}):  # type: ignore[type-var]
            try:
                models[mode] = self.model(plan, run, mode, search_seed=plan.seed)
            except Exception as err:  # noqa: BLE001 - the trials that need it report it
                self.log(f"[red]{run.name}: {mode} model failed: {err}[/red]")
                models[mode] = err
        conditions: dict[str, list[dict[str, Any]]] = {}
        series: dict[str, list[dict[str, Any]]] = {}
        conds = run.conditions or plan.conditions
        rule = sim_tasks.get(run.task).holding
        # the firm curve first: T_min's level is then the level of the `scheduled` script on this tool
        self.run_trials(plan, run, tuple(c for c in conds if c.startswith("firm:")), models, conditions, series)
        if plan.refine_frontier:
            # the firm curve at 1 mm, then the half level below the lightest that holds: T_min to
            # 0.5 mm for 7 levels' trials instead of 11 (the curve falls with the level)
            tl = frontier_of(summarize(conditions, run.seconds, rule), rule)["t_min_level_mm"]
            extra = f"firm:{tl - 0.5:g}" if tl is not None and tl >= 0.5 and f"firm:{tl - 0.5:g}" not in conditions else None
            if extra:
                self.log(f"{run.name}: the lightest whole-mm squeeze that holds is {tl:g} mm; measuring {extra}")
                self.run_trials(plan, run, (extra,), models, conditions, series)
        tl = frontier_of(summarize(conditions, run.seconds, rule), rule)["t_min_level_mm"] if conditions else None
        self.scheduled_level_mm = tl  # None: no squeeze holds (or no curve measured): controllers.scheduled.level_mm
        if tl is not None and "scheduled" in conds:
            self.log(f"{run.name}: T_min's level is {tl:g} mm: scheduled squeezes that much")
        self.run_trials(plan, run, tuple(c for c in conds if not c.startswith("firm:")), models, conditions, series)
        conditions = {c: conditions[c] for c in [*conds, *[c for c in conditions if c not in conds]] if c in conditions}
        series = {c: series[c] for c in conditions}
        models_out = {
            m: (
                {"error": str(e)}
                if isinstance(e, Exception)
                else {k: e[k] for k in ("model_version", "datasets", "search_s", "train_s")}
                | {"final_test_loss": e["test_loss"][-1] if e["test_loss"] else None}
            )
            for m, e in models.items()
        }
        summary = summarize(conditions, run.seconds, rule)
        return {
            "task": {"name": run.task, "seconds": run.seconds, "rate_hz": self.cfg.control.rate_hz},
            "tool": tp.resolved(),
            "tool_overrides": run.tool,
            "conditions": conditions,
            "summary": summary,
            "frontier": frontier_of(summary, rule),
            "holding_rule": rule.describe(),
            "models": models_out,
            "series": series,
            "scheduled_level_mm": self.scheduled_level_mm if "scheduled" in conditions else None,
            "wall_s": time.perf_counter() - t0,
        }

    def run_trials(
        self,
        plan: Plan,
        run: TaskRun,
        conds: tuple[str, ...],
        models: dict[str, Any],
        conditions: dict[str, list[dict[str, Any]]],
        series: dict[str, list[dict[str, Any]]],
    ) -> None:
        """Every trial of ``conds`` on one tool, trial-major (each trial seed runs every condition)."""
        for c in conds:
            conditions.setdefault(c, [])
            series.setdefault(c, [])
        for j in range(plan.trials):
            trial_seed = 10_000 + plan.seed * 100 + j
            for cond in conds:
                if self.before_trial:
                    self.before_trial(self, run.name, cond, j)
                t1 = time.perf_counter()
                row, ser = self.trial(run, cond, trial_seed, models)
                conditions[cond].append(row)
                series[cond].append(ser)
                if row["error"]:
                    self.log(f"{run.name} trial {j + 1}/{plan.trials} {cond:<19} [red]failed: {row['error']}[/red]")
                else:
                    last = max((m for m in EVAL_MARKS_S if m <= run.seconds), default=0.0)
                    rel = "" if row["released_at_s"] is None else f"  released at {row['released_at_s']:.1f} s"
                    self.log(
                        f"{run.name} trial {j + 1}/{plan.trials} {cond:<19} L_eval@{int(last)}s "
                        f"{row[mark_key(last)]:6.3f}  slide {row['tool_slide_mm']:7.2f} mm  turn {row['tool_rot_deg']:5.1f} deg  "
                        f"tension {row['mean_tension_n']:5.0f} N{rel}  ({time.perf_counter() - t1:.1f} s)"
                    )

    def run_long(self, plan: Plan) -> dict[str, Any]:
        """A ``plan.long_s`` stabilized hammer run, ``adaptive`` and ``adaptive-frozen`` from the same
        seed over the same task model: the prediction error and L_eval over time, with and without
        the online fine-tunes."""
        from grasp_stabilizer.apps.system import TrialFailed

        t0 = time.perf_counter()
        run = TaskRun("hammer", "hammer", {}, plan.long_s)
        rate = self.cfg.control.rate_hz
        out: dict[str, Any] = {"task": "hammer", "seconds": plan.long_s, "rate_hz": rate, "conditions": {}}
        try:
            entry = self.model(plan, run, "task", search_seed=plan.seed)
        except Exception as err:  # noqa: BLE001
            out["error"] = f"no task model: {err}"
            return out
        seed = 10_000 + plan.seed * 100
        for cond in ("adaptive", "adaptive-frozen"):
            algorithm, _ = controllers.conditions()[cond]
            try:
                self.revive()
                self.client.configure_optimizer(algorithm=algorithm, model_version=entry["model_version"], seed=seed % 2**31)
                tr = self.client.trial(
                    trial_steps(plan.long_s, rate),
                    "optimizer",
                    seed=seed,
                    task="hammer",
                    pre_roll_steps=round(self.pre_roll_s * rate),
                )
            except (TrialFailed, Exception) as err:  # noqa: BLE001 - reported, the page says so
                out["conditions"][cond] = {"error": f"{type(err).__name__}: {err}"}
                continue
            named = [v for v in tr.version_per_step if v]  # a state answered after the trial ended has no command
            swaps = sum(1 for a, b in zip(named, named[1:]) if a != b)
            ma = moving_average(tr.l_eval, max(1, round(2.0 * rate)))
            first = tr.steps[0]
            out["conditions"][cond] = {
                "error": None,
                "swaps": swaps,
                "tool_slide_mm": float(tr.truth["tool_slide_mm"]),
                "tool_rot_deg": float(tr.truth["tool_rot_deg"]),
                "released_at_s": tr.truth.get("released_at_s"),
                "l_eval_ma": [round(float(x), 5) for x in ma],
                # (seconds since the motion started, error T steps ahead), from the optimizer's live figures
                "pred_error_T": [[round((k - first) / rate, 2), round(float(eT), 6)] for k, _, eT in tr.pred_error],
            }
            self.log(
                f"long run {cond}: {plan.long_s:g} s, {swaps} model swaps, slide {tr.truth['tool_slide_mm']:.2f} mm, "
                f"L_eval (2 s avg) at the end {ma[-1]:.3f}"
            )
        out["wall_s"] = time.perf_counter() - t0
        return out

    def run_training(self, plan: Plan) -> dict[str, Any]:
        """Test L_origin per epoch, Variable vs Constant Search data, over seeds (hammer)."""
        from grasp_stabilizer.services.sim_hand.scene import tool_params

        t0 = time.perf_counter()
        run = TaskRun("hammer", "hammer", {}, task_seconds("hammer"))
        curves: dict[str, list[dict[str, Any]]] = {"variable": [], "constant": []}
        for k in range(plan.training_seeds):
            for mode in curves:
                try:
                    e = self.model(plan, run, mode, search_seed=plan.seed + k, train_seed=k)
                    curves[mode].append(
                        {"seed": plan.seed + k, "train_loss": e["train_loss"], "test_loss": e["test_loss"], "error": None}
                    )
                except Exception as err:  # noqa: BLE001
                    curves[mode].append(
                        {"seed": plan.seed + k, "train_loss": [], "test_loss": [], "error": f"{type(err).__name__}: {err}"}
                    )
        final = {}
        for mode, rs in curves.items():
            vals = [r["test_loss"][-1] for r in rs if r["test_loss"]]
            final[mode] = {"mean": float(np.mean(vals)), "std": float(np.std(vals)), "n": len(vals)} if vals else None
        return {
            "task": "hammer",
            "tool": tool_params("hammer").resolved(),
            "epochs": plan.epochs or self.cfg.train.epochs,
            "curves": curves,
            "final_test_loss": final,
            "wall_s": time.perf_counter() - t0,
        }


def machine() -> dict[str, Any]:
    """What the figures were measured on."""
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        mem_gib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError, AttributeError):
        mem_gib = None
    versions = {}
    for mod in ("torch", "mujoco", "zenoh", "numpy"):
        try:
            from importlib.metadata import version as _v

            versions[mod] = _v({"zenoh": "eclipse-zenoh"}.get(mod, mod))
        except Exception:  # noqa: BLE001
            versions[mod] = None
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "memory_gib": round(mem_gib, 1) if mem_gib else None,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "versions": versions,
        "date": time.strftime("%Y-%m-%d %H:%M %Z"),
    }


def run_experiment(
    plan: Plan,
    cfg: Config,
    cache_dir: str | Path,
    log: Callable[[str], None] = print,
    topology: str = "peer",
    fresh: bool = False,
    record: str | Path | None = None,
    before_trial: Callable[[Harness, str, str, int], None] | None = None,
    command: str = "",
    checkpoint: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Start the services (lockstep), run ``plan``, stop them; the results object."""
    from grasp_stabilizer.apps.system import SystemClient, client_config, launch
    from grasp_stabilizer.shared.monitor import merge_parts, new_recording_id

    t0 = time.perf_counter()
    over: dict[str, Any] = {"data_dir": str(cache_dir), "sim_hand.clock": "lockstep"}
    if record:
        over.update({"monitor.sink": "file", "monitor.path": str(record), "monitor.recording_id": new_recording_id()})
    cfg = with_overrides(cfg, over)
    log(plan.describe())
    results: dict[str, Any] = {
        "experiment": plan.experiment,
        "plan": {**asdict(plan), "runs": [asdict(r) for r in plan.runs]},
        "command": command,
        "machine": machine(),
        "experiments": {},
        "training": None,
    }
    with launch(cfg, topology=topology, log_dir=Path(cache_dir) / "logs") as sysp:
        client = SystemClient(client_config(sysp))
        try:
            client.wait_up()
            h = Harness(
                sysp,
                client,
                cfg,
                ModelCache(cache_dir),
                log=log,
                fresh=fresh,
                before_trial=before_trial,
                pre_roll_s=plan.pre_roll_s,
            )
            log(f"services up in {time.perf_counter() - t0:.1f} s")
            for run in plan.runs:
                results["experiments"][run.name] = h.run_task(plan, run)
                if checkpoint:  # what is done so far, in case the run is cut short
                    checkpoint({**results, "wall_s": time.perf_counter() - t0, "partial": True})
            if plan.training:
                results["training"] = h.run_training(plan)
            if plan.long_s:
                results["long_run"] = h.run_long(plan)
            results["restarts"] = dict(sysp.restarts)
        finally:
            client.close()
    results["wall_s"] = time.perf_counter() - t0
    if record:
        merge_parts(record)
    if plan.experiment != "all" and len(plan.runs) == 1:
        # one task: its figures at the top level too (the shape `sim run` users expect)
        results.update({k: results["experiments"][plan.runs[0].name][k] for k in ("task", "tool", "conditions", "summary")})
    return results

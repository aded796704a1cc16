"""What an experiment runs, validated: its conditions (from the controller registry), its tools
(the study's, :mod:`.study`) and the plan. It names no condition or tool itself."""

from __future__ import annotations

from dataclasses import dataclass

from grasp_stabilizer.lab.experiment.study import (
    BOUT_CONDITIONS,
    HELDOUT_CONDITIONS,
    HELDOUT_DRAWS,
    HELDOUT_TASKS,
    LONG_RUN_CONDITIONS,
    VARIANT_CONDITIONS,
    VARIANT_EXTRA,
    VARIANTS,
)
from grasp_stabilizer.services.sim_hand import tasks as sim_tasks
from grasp_stabilizer.shared.contracts import controllers


#: Every condition, from the controller registry (a controller may give several, e.g. the stabilizer
#: over a model from Variable or from Constant Search); plug-ins' conditions are added when loaded.
def conditions_all() -> tuple[str, ...]:
    return tuple(controllers.conditions())


CONDITIONS: tuple[str, ...] = conditions_all()


def experiments_all() -> tuple[str, ...]:
    """One experiment per registered task (plug-ins' too), ``training`` and ``all``."""
    return (*sim_tasks.names(), "frontier", "heldout", "training", "all")


#: The firm curve's levels: a constant squeeze from 0 to 5 mm (u_min is -5 mm) in 0.5 mm steps.
FRONTIER_LEVELS_MM: tuple[float, ...] = tuple(round(0.5 * k, 1) for k in range(11))


def frontier_conditions(levels: tuple[float, ...] = FRONTIER_LEVELS_MM) -> tuple[str, ...]:
    """``firm:<level>`` for every level of the firm curve."""
    return tuple(f"{controllers.frontier()}:{lv:g}" for lv in levels)


def task_seconds(task: str) -> float:
    """The paper's trial length of a task (hammering and brooming 60 s, vacuuming 70 s): the task's own."""
    return sim_tasks.get(task).trial_s


EXPERIMENTS: tuple[str, ...] = experiments_all()
#: The firm curve `all` measures at first (whole mm), refined below the lightest level that holds.
COARSE_FRONTIER = frontier_conditions(tuple(float(k) for k in range(6)))

#: The tool fields that describe the motion, not the tool: models are shared across them.
MOTION_FIELDS = (
    "bout_work_s",
    "bout_rest_s",
    "tempo_jitter",
    "amplitude_jitter",
    "arm_scale",
    "arm_listens",
    "plan_late_ms",
    "plan_amp_error",
    "plan_time_error_ms",
    "plan_unannounced",
    "plan_none",
)

#: A condition may name how the simulated arm moves, after an ``@``: ``anticipatory@listen`` (the
#: arm listens to the grip forecast: services/sim_hand/arm.py), ``anticipatory@arm:0.8`` (every
#: stroke at 0.8 of its amplitude: the uniformly slowed arm). The controller and its model are the
#: condition's before the ``@``.
ARM_LISTENS = "listen"
ARM_SCALED = "arm"
#: ... or how its plan differs from what it does (services/sim_hand/plan_errors.py): ``@plan:late``
#: (each plan up to 200 ms late), ``@plan:off`` (each stroke +-20 % and +-100 ms off its
#: announcement), ``@plan:unannounced`` (bouts start and stop unannounced), ``@plan:missing`` (no plan)
ARM_PLAN = "plan"
PLAN_ERRORS: dict[str, dict[str, float]] = {
    "late": {"plan_late_ms": 200.0},
    "off": {"plan_amp_error": 0.2, "plan_time_error_ms": 100.0},
    "unannounced": {"plan_unannounced": 1.0},
    "missing": {"plan_none": 1.0},
}


def split_arm(condition: str) -> tuple[str, dict[str, float]]:
    """(the controller's condition, the tool overrides of its arm) of ``condition``; ValueError
    for an arm it does not know."""
    base, sep, arm = condition.partition("@")
    if not sep:
        return condition, {}
    if arm == ARM_LISTENS:
        return base, {"arm_listens": 1.0}  # (a tool override is a number: 1 is on)
    name, sep, value = arm.partition(":")
    if name == ARM_PLAN and sep:
        if value not in PLAN_ERRORS:
            raise ValueError(f"condition {condition!r}: unknown plan {value!r} (after @plan: {', '.join(PLAN_ERRORS)})")
        return base, dict(PLAN_ERRORS[value])
    if name == ARM_SCALED and sep:
        try:
            scale = float(value)
        except ValueError:
            raise ValueError(f"condition {condition!r}: {value!r} is not a number") from None
        if not 0 < scale <= 1:
            raise ValueError(f"condition {condition!r}: the arm's scale must be in (0, 1], got {scale:g}")
        return base, {"arm_scale": scale}
    raise ValueError(
        f"condition {condition!r}: unknown arm {arm!r} (after @: {ARM_LISTENS}, {ARM_SCALED}:SCALE for a uniformly slowed "
        f"arm, or {ARM_PLAN}:{'|'.join(PLAN_ERRORS)} for a plan that differs from the motion)"
    )


LONG_RUN_S = 300.0  # the long hammer run of `experiment all`: does online adaptation keep improving the model?
CACHE_FORMAT = 3  # bump when what a cached dataset or model means changes (3: ground truth recorded, the grip classifier)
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
    draw_seeds: tuple[int, ...] = ()  # heldout: the seed of each tool draw (the held-out range), per task
    seed_range: str = "evaluation"  # the trials' seeds: evaluation (what pages report) or tuning (choosing a setting)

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
    draws: int | None = None,
    tasks: str | list[str] | tuple[str, ...] | None = None,
    tuning: bool = False,
    only: str | list[str] | tuple[str, ...] | None = None,
) -> Plan:
    """Check everything asked for and resolve it into a :class:`Plan`; :class:`ExperimentError`
    with a clear message otherwise (before any service starts or any simulation runs).
    ``only``: `all`'s tools by name (its tasks and variants, e.g. ``hammer,hammer-bouts``), each
    with every condition asked for; no training curves and no long run."""
    asked_conditions = bool(conditions)
    _check_durations(long_s, pre_roll_s)
    _check_experiment(experiment, task, draws, tasks)
    draw_tasks: tuple[str, ...] = ()
    draw_seeds: list[int] = []
    if experiment == "frontier":
        conditions = conditions or list(frontier_conditions())
    elif experiment == "heldout":
        draw_tasks, draw_seeds = _heldout_draws(tasks, draws, seed)
        conditions = conditions or _heldout_conditions()
    conds = _choose_conditions(experiment, conditions)
    seed_range = _check_counts(experiment, trials, seconds, seed, training_seeds, epochs, tuning)
    overrides = _tool_overrides(experiment, tool)
    if quick:
        trials, seconds, training_seeds, epochs = 1, seconds or 3.0, 1, epochs or 3
    runs = _build_runs(experiment, task, overrides, seconds, conds, draw_tasks, draw_seeds)
    picked = _pick_tools(experiment, runs, only, conds)
    if picked is not None:
        runs, long_s = picked, 0.0
    return Plan(
        experiment=experiment,
        runs=runs,
        training=experiment in ("training", "all") and picked is None,
        trials=trials,
        seed=seed,
        conditions=conds,
        search_episodes=2 if quick else 5,
        episode_steps=120 if quick else 180,
        epochs=epochs,
        training_seeds=training_seeds,
        quick=quick,
        pre_roll_s=float(pre_roll_s),
        refine_frontier=(experiment in ("all", "heldout") and not asked_conditions)
        if refine_frontier is None
        else refine_frontier,
        draw_seeds=tuple(draw_seeds),
        seed_range=seed_range,
        long_s=_long_seconds(experiment, long_s, quick, conds),
    )


def _check_durations(long_s: float | None, pre_roll_s: float) -> None:
    """The long run's and the pre-roll's lengths within their bounds."""
    if long_s is not None and not (0.0 <= long_s <= 3600.0):
        raise ExperimentError(f"--long must be between 0 and 3600 s, got {long_s:g}")
    if not (0.0 <= pre_roll_s <= 60.0):
        raise ExperimentError(f"--pre-roll must be between 0 and 60 s, got {pre_roll_s:g}")


def _check_experiment(
    experiment: str, task: str | None, draws: int | None, tasks: str | list[str] | tuple[str, ...] | None
) -> None:
    """A known experiment, with the arguments that go with it only: a task for ``frontier``, the
    draws and their tasks for ``heldout``."""
    if experiment not in experiments_all():
        raise ExperimentError(f"unknown experiment {experiment!r}; choose one of {', '.join(experiments_all())}")
    if experiment == "frontier":
        if task not in sim_tasks.names():
            raise ExperimentError(
                f"experiment frontier needs a task: `experiment frontier TASK`, one of {', '.join(sim_tasks.names())}"
                + (f" (got {task!r})" if task else "")
            )
    elif task is not None:
        raise ExperimentError(f"a second argument ({task!r}) is only for `experiment frontier TASK`")
    if experiment != "heldout" and (draws is not None or tasks):
        raise ExperimentError("--draws and --tasks are for `experiment heldout`")


def _heldout_draws(
    tasks: str | list[str] | tuple[str, ...] | None, draws: int | None, seed: int
) -> tuple[tuple[str, ...], list[int]]:
    """``heldout``: the tasks to draw tools for and the seed of each draw (the held-out range)."""
    from grasp_stabilizer.lab.seeds import SeedRangeError, heldout_seeds

    if isinstance(tasks, str):
        tasks = [t.strip() for t in tasks.split(",") if t.strip()]
    draw_tasks = tuple(tasks or HELDOUT_TASKS)
    bad = [t for t in draw_tasks if t not in sim_tasks.names()]
    if bad:
        raise ExperimentError(f"--tasks: unknown task(s) {', '.join(bad)}; choose from {', '.join(sim_tasks.names())}")
    n_draws = HELDOUT_DRAWS if draws is None else draws
    if n_draws < 1:
        raise ExperimentError(f"--draws must be >= 1, got {n_draws}")
    try:
        return draw_tasks, heldout_seeds(n_draws, seed)
    except SeedRangeError as err:
        raise ExperimentError(f"--draws {n_draws} --seed {seed}: {err}") from None


def _heldout_conditions() -> list[str]:
    """``heldout``'s conditions by default: its controllers that are registered, and the coarse firm curve."""
    known_now = set(conditions_all())
    return [c for c in HELDOUT_CONDITIONS if c in known_now] + list(COARSE_FRONTIER)


def _choose_conditions(experiment: str, conditions: str | list[str] | tuple[str, ...] | None) -> tuple[str, ...]:
    """The conditions asked for (a comma-separated string or a list), or by default every
    registered one; each known and named once."""
    if isinstance(conditions, str):
        conditions = [c.strip() for c in conditions.split(",") if c.strip()]
    known = conditions_all()
    # `all` runs the firm curve on every tool beside the conditions (firm:4 stands for the 4 mm `firm`),
    # so each gets its tension_ratio
    conds = (
        tuple(conditions)
        if conditions
        else (tuple(c for c in known if c != controllers.frontier()) + COARSE_FRONTIER if experiment == "all" else known)
    )
    unknown = []
    for c in conds:
        try:
            controllers.condition(split_arm(c)[0])
        except KeyError:
            unknown.append(c)
        except ValueError as err:
            raise ExperimentError(str(err)) from None
    if unknown:
        raise ExperimentError(
            f"unknown condition(s) {', '.join(map(repr, unknown))}; choose from {', '.join(known)} "
            f"(a controller with a parameter also as NAME:VALUE, e.g. firm:2.5; an arm after @, e.g. anticipatory@listen)"
        )
    if len(set(conds)) != len(conds):
        raise ExperimentError(f"a condition is named twice: {', '.join(conds)}")
    return conds


def _check_counts(
    experiment: str,
    trials: int,
    seconds: float | None,
    seed: int,
    training_seeds: int,
    epochs: int | None,
    tuning: bool,
) -> str:
    """The trials, trial length, seed, training seeds and epochs within their bounds, the trials'
    seeds inside their range; that range: ``tuning`` (choosing a setting) or ``evaluation``."""
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
        raise ExperimentError(f"--trials must be a whole number >= 1, got {trials!r}")
    if seconds is not None and not (0 < seconds <= 600):
        raise ExperimentError(f"--seconds must be in (0, 600], got {seconds!r}")
    if seed < 0:
        raise ExperimentError(f"--seed must be >= 0, got {seed}")
    from grasp_stabilizer.lab.seeds import MAX_SEARCH_SEED, SeedRangeError, trial_seeds

    if seed > MAX_SEARCH_SEED:
        raise ExperimentError(
            f"--seed must be at most {MAX_SEARCH_SEED}, got {seed}: its search recordings (1000 x seed + episode) "
            "would land on tuning or evaluation seeds"
        )
    if tuning and experiment in ("all", "heldout"):
        raise ExperimentError(f"--tuning is for choosing a setting; `experiment {experiment}` makes a page, on evaluation seeds")
    seed_range = "tuning" if tuning else "evaluation"
    try:
        trial_seeds(seed_range, trials, seed)  # a page's trials are evaluation seeds; --tuning: tuning seeds
    except SeedRangeError as err:
        raise ExperimentError(f"--seed {seed} with --trials {trials}: {err}") from None
    if training_seeds < 1:
        raise ExperimentError(f"--training-seeds must be >= 1, got {training_seeds}")
    if epochs is not None and epochs < 1:
        raise ExperimentError(f"--epochs must be >= 1, got {epochs}")
    return seed_range


def _tool_overrides(experiment: str, tool: dict[str, float | None] | None) -> dict[str, float]:
    """The tool fields asked for (None: the default); one task's only (`all` runs its own variants)."""
    overrides = {k: v for k, v in (tool or {}).items() if v is not None}
    if overrides and experiment == "all":
        raise ExperimentError(
            "tool overrides go with one task (e.g. `experiment hammer --tool-mass 0.5`); `all` runs its own variants"
        )
    return overrides


def _build_runs(
    experiment: str,
    task: str | None,
    overrides: dict[str, float],
    seconds: float | None,
    conds: tuple[str, ...],
    draw_tasks: tuple[str, ...],
    draw_seeds: list[int],
) -> tuple[TaskRun, ...]:
    """The tools the experiment runs: each held-out draw, or each task it names (`all`: every
    task, then its variants with the conditions each is there for); each a valid tool."""
    from grasp_stabilizer.services.sim_hand.scene import ToolError, tool_params

    runs = []
    if experiment == "heldout":
        from grasp_stabilizer.lab.experiment.heldout import draw_tool

        for t in draw_tasks:
            for k, ds in enumerate(draw_seeds):
                runs.append(TaskRun(f"{t}-draw{k}", t, draw_tool(t, ds), float(seconds or task_seconds(t))))
    else:
        names = {"all": list(sim_tasks.names()), "training": [], "frontier": [task]}.get(experiment, [experiment])
        for t in names:
            runs.append(TaskRun(t, t, dict(overrides), float(seconds or task_seconds(t))))
    if experiment == "all":
        runs += _variant_runs(seconds, conds)
    for r in runs:
        try:
            tool_params(r.task, **r.tool)  # type: ignore[arg-type]
        except (ToolError, TypeError) as err:
            raise ExperimentError(f"{r.name}: {err}") from None
    return tuple(runs)


def _pick_tools(
    experiment: str, runs: tuple[TaskRun, ...], only: str | list[str] | tuple[str, ...] | None, conds: tuple[str, ...]
) -> tuple[TaskRun, ...] | None:
    """`all`'s runs named by ``only``, each with every condition of ``conds``; None without ``only``."""
    if not only:
        return None
    names = [n.strip() for n in (only.split(",") if isinstance(only, str) else only) if n.strip()]
    if experiment != "all":
        raise ExperimentError("--tools picks tools of `all` (e.g. `experiment all --tools hammer,hammer-bouts`)")
    by_name = {r.name: r for r in runs}
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise ExperimentError(f"--tools: unknown {', '.join(unknown)} (all's tools: {', '.join(by_name)})")
    return tuple(TaskRun(r.name, r.task, r.tool, r.seconds) for r in (by_name[n] for n in names))


def _variant_runs(seconds: float | None, conds: tuple[str, ...]) -> list[TaskRun]:
    """`all`'s variants, each with the conditions it is there for (in bouts also the
    anticipatory stabilizer's ablations; a changed tool also the stabilizer) and the firm curve."""
    runs = []
    for name, (task, over) in VARIANTS.items():
        mine = (BOUT_CONDITIONS if "bout_work_s" in over else VARIANT_CONDITIONS) + VARIANT_EXTRA.get(name, ())
        mine = tuple(c for c in conds if c in mine or c.startswith(controllers.frontier() + ":"))
        runs.append(TaskRun(name, task, dict(over), float(seconds or task_seconds(task)), mine))
    return runs


def _long_seconds(experiment: str, long_s: float | None, quick: bool, conds: tuple[str, ...]) -> float:
    """The long run's length: as asked, or by default ``LONG_RUN_S`` for a full `all` that runs
    its conditions (none otherwise)."""
    if long_s is not None:
        return float(long_s)
    return LONG_RUN_S if experiment == "all" and not quick and set(LONG_RUN_CONDITIONS) <= set(conds) else 0.0

"""The paper's experiments, redone in simulation over the running services (lockstep clock).

``grasp-stabilizer experiment {TASK,frontier,heldout,training,all}``: for every tool, the search
data and the models its conditions need are collected through hand-IO and trained (once per tool,
cached on disk by everything they depend on); the baselines a user would script are fitted on
tuning seeds (:mod:`.fitting`); then every trial grasps, captures ``s_keep`` and runs the task
under each condition from the same evaluation seed. The conditions are the controller registry's
(``grasp-stabilizer experiment --help`` lists them; docs/experiments.md says what each is), the
tools and which conditions run on each are the study's (:mod:`.study`).

Every condition runs through the optimizer service (``optimizer/control`` picks the algorithm,
model and seed), so every figure is measured through the same bus, gate and clock.

The plan (:func:`make_plan`) is validated before any service starts; a trial that fails is
reported with its reason and the others still run.

The package: :mod:`.plan` (conditions, tools, the plan), :mod:`.cache` (datasets and models),
:mod:`.figures` (a trial's figures, summaries, the firm curve), :mod:`.run` (over the bus) with
:mod:`.side_runs` (the long run and the training curves), :mod:`.report` (the results page, from
the saved JSON alone) with :mod:`.tables` (its Markdown tables) and :mod:`.plots` (its plots), and
:mod:`.claims` (this study's claims and goals) with :mod:`.study` (its tools and conditions): the
only modules that name conditions and tools.
"""

from grasp_stabilizer.lab.experiment.cache import ModelCache, cache_key
from grasp_stabilizer.lab.experiment.figures import HELD_ONLY, SUMMARY_FIGURES, failed_row, frontier_of, summarize, trial_row
from grasp_stabilizer.lab.experiment.plan import (
    CACHE_FORMAT,
    COARSE_FRONTIER,
    CONDITIONS,
    EXPERIMENTS,
    FRONTIER_LEVELS_MM,
    LONG_RUN_S,
    MOTION_FIELDS,
    TASK_MODES,
    TASK_SEARCH_FORMAT,
    ExperimentError,
    Plan,
    TaskRun,
    conditions_all,
    experiments_all,
    frontier_conditions,
    make_plan,
    task_seconds,
)
from grasp_stabilizer.lab.experiment.run import Harness, machine, run_experiment
from grasp_stabilizer.lab.experiment.study import BOUT_CONDITIONS, VARIANT_CONDITIONS, VARIANTS

__all__ = [
    "BOUT_CONDITIONS",
    "CACHE_FORMAT",
    "COARSE_FRONTIER",
    "CONDITIONS",
    "EXPERIMENTS",
    "FRONTIER_LEVELS_MM",
    "HELD_ONLY",
    "LONG_RUN_S",
    "MOTION_FIELDS",
    "SUMMARY_FIGURES",
    "TASK_MODES",
    "TASK_SEARCH_FORMAT",
    "VARIANTS",
    "VARIANT_CONDITIONS",
    "ExperimentError",
    "Harness",
    "ModelCache",
    "Plan",
    "TaskRun",
    "cache_key",
    "conditions_all",
    "experiments_all",
    "failed_row",
    "frontier_conditions",
    "frontier_of",
    "machine",
    "make_plan",
    "run_experiment",
    "summarize",
    "task_seconds",
    "trial_row",
]

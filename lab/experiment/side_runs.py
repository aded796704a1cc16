"""The runs of an experiment beside its tools' trials: the long hammer run (online adaptation
against the same model frozen) and the training curves (Variable against Constant Search data),
each over the harness of a running experiment (:class:`.run.Harness`)."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np

from grasp_stabilizer.lab.experiment.plan import Plan, TaskRun, task_seconds
from grasp_stabilizer.lab.experiment.study import LONG_RUN_CONDITIONS, LONG_RUN_TASK, TRAINING_TASK
from grasp_stabilizer.lab.seeds import trial_seeds
from grasp_stabilizer.shared.contracts import controllers
from grasp_stabilizer.shared.model.evaluation import trial_steps
from grasp_stabilizer.shared.model.losses import moving_average

if TYPE_CHECKING:
    from grasp_stabilizer.lab.experiment.run import Harness


def run_long(h: Harness, plan: Plan) -> dict[str, Any]:
    """A ``plan.long_s`` stabilized run of ``LONG_RUN_TASK`` (the hammer), ``adaptive`` and
    ``adaptive-frozen`` from the same seed over the same task model: the prediction error and
    L_eval over time, with and without the online fine-tunes."""
    from grasp_stabilizer.apps.system import TrialFailed

    t0 = time.perf_counter()
    run = TaskRun(LONG_RUN_TASK, LONG_RUN_TASK, {}, plan.long_s)
    rate = h.cfg.control.rate_hz
    out: dict[str, Any] = {"task": LONG_RUN_TASK, "seconds": plan.long_s, "rate_hz": rate, "conditions": {}}
    try:
        entry = h.model(plan, run, "task", search_seed=plan.seed)
    except Exception as err:  # noqa: BLE001
        out["error"] = f"no task model: {err}"
        return out
    seed = trial_seeds(plan.seed_range, 1, plan.seed)[0]
    for cond in LONG_RUN_CONDITIONS:
        algorithm, _ = controllers.conditions()[cond]
        try:
            h.revive()
            h.client.configure_optimizer(algorithm=algorithm, model_version=entry["model_version"], seed=seed % 2**31)
            tr = h.client.trial(
                trial_steps(plan.long_s, rate),
                "optimizer",
                seed=seed,
                task=LONG_RUN_TASK,
                pre_roll_steps=round(h.pre_roll_s * rate),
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
        h.log(
            f"long run {cond}: {plan.long_s:g} s, {swaps} model swaps, slide {tr.truth['tool_slide_mm']:.2f} mm, "
            f"L_eval (2 s avg) at the end {ma[-1]:.3f}"
        )
    out["wall_s"] = time.perf_counter() - t0
    return out


def run_training(h: Harness, plan: Plan) -> dict[str, Any]:
    """Test L_origin per epoch, Variable vs Constant Search data, over seeds (on ``TRAINING_TASK``)."""
    from grasp_stabilizer.services.sim_hand.scene import tool_params

    t0 = time.perf_counter()
    run = TaskRun(TRAINING_TASK, TRAINING_TASK, {}, task_seconds(TRAINING_TASK))
    curves: dict[str, list[dict[str, Any]]] = {"variable": [], "constant": []}
    for k in range(plan.training_seeds):
        for mode in curves:
            try:
                e = h.model(plan, run, mode, search_seed=plan.seed + k, train_seed=k)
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
        "task": TRAINING_TASK,
        "tool": tool_params(TRAINING_TASK).resolved(),
        "epochs": plan.epochs or h.cfg.train.epochs,
        "curves": curves,
        "final_test_loss": final,
        "wall_s": time.perf_counter() - t0,
    }

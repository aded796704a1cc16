"""`grasp-stabilizer demo`: the whole story on the simulated hand, from search to stabilizing, over the services."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from grasp_stabilizer.apps.system.client import SystemClient, client_config
from grasp_stabilizer.apps.system.launch import launch
from grasp_stabilizer.shared.contracts.config import Config, with_overrides
from grasp_stabilizer.shared.contracts.keys import SERVICES
from grasp_stabilizer.shared.contracts.msgs import (
    Progress,
)
from grasp_stabilizer.shared.model.evaluation import mark_key, marks_within, tension_figures_n, trial_steps


def run_demo(
    cfg: Config,
    seed: int = 0,
    episodes: int = 5,
    episode_steps: int = 180,
    trial_seconds: float = 60.0,
    epochs: int | None = None,
    log: Callable[[str], None] = print,
    on_progress: Callable[[str, Progress], None] | None = None,
    log_dir: str | Path | None = None,
    topology: str = "peer",
    record: str | Path | None = None,
    viewer: str | None = None,
    pre_roll_s: float = 3.0,
) -> dict[str, Any]:
    """The whole story over the bus, each service its own process (lockstep clock): search, train,
    search during the task and train again, then the task with feedforward only (``none``), the
    paper's stabilizer and the adaptive one (online fine-tunes), control running ``pre_roll_s``
    before the motion.

    ``record``: write the run's Rerun recording there (every service's part, merged at the end);
    ``viewer``: also stream it live to a Rerun viewer at that URL.
    """
    from grasp_stabilizer.apps.pipeline import log_conditions
    from grasp_stabilizer.shared.monitor import merge_parts, new_recording_id

    if record or viewer:
        cfg = with_overrides(
            cfg,
            {
                "monitor.sink": "file" if record else "grpc",
                "monitor.path": str(record or ""),
                "monitor.url": viewer or "",
                "monitor.recording_id": new_recording_id(),
            },
        )
    t0 = time.perf_counter()
    with launch(cfg, topology=topology, log_dir=log_dir) as sysp:
        client = SystemClient(client_config(sysp))
        try:
            client.wait_up()
            log(f"services up in {time.perf_counter() - t0:.1f} s: {', '.join(SERVICES)}")
            ids = []
            for k in range(episodes):
                client.reset(seed=seed * 1000 + k)
                ids.append(
                    client.collect(
                        episode_steps,
                        mode=cfg.search.mode,
                        seed=seed * 1000 + k,
                        tool=cfg.sim_hand.task,
                        on_progress=(lambda p: on_progress("search", p)) if on_progress else None,
                    )
                )
            log(f"search: {episodes} x {episode_steps} steps recorded ({time.perf_counter() - t0:.1f} s)")
            prog = lambda what: (lambda p: on_progress(what, p)) if on_progress else None  # noqa: E731
            # The trainer and the hand work side by side: while one model trains, the hand records
            # the next model's data (and the feedforward and paper's trials, which need no new model).
            # Every job is seeded and the clock lockstep, so the figures are those of one after the
            # other. The adaptive trial waits for an idle trainer: its fine-tunes run there, and
            # beside a training run they would share its process's torch seed and threads. On the
            # machine's clock a trial beside training would lose steps to it: one after the other.
            from grasp_stabilizer.services.sim_hand.sim import HandSim

            side_by_side = cfg.sim_hand.clock == "lockstep"

            def start_train(dataset_ids: list[str], what: str, **kw: Any) -> str:
                run = client.start_train(dataset_ids, epochs=epochs, **kw)
                return run if side_by_side else client.wait_train(run, on_progress=prog(what))

            def wait_train(run: str, what: str) -> str:
                return client.wait_train(run, on_progress=prog(what)) if side_by_side else run

            run = start_train(ids, "train")
            # the adaptive stabilizer's model has also seen the task: search while the tool is in use
            task_ids = client.collect_during_task(cfg.search.task_episodes, episode_steps, seed, cfg.sim_hand.task)
            version = wait_train(run, "train")
            client.wait_model(version)
            log(f"train: model {version} in use by the optimizer ({time.perf_counter() - t0:.1f} s)")
            run = start_train(ids + task_ids, "train (with the task)")
            # the anticipatory stabilizer's model takes the arm's plan: search during the task in bouts
            # (onsets and pauses, the plan recorded with every step), trained with the plan as input
            work, rest = cfg.search.plan_bouts_s
            plan_ids = client.collect_during_task(
                cfg.search.task_episodes, episode_steps, seed + 1, cfg.sim_hand.task, {"bout_work_s": work, "bout_rest_s": rest}
            )
            task_version = wait_train(run, "train (with the task)")
            log(
                f"search during the task: {len(task_ids)} episodes; model {task_version} trained on both ({time.perf_counter() - t0:.1f} s)"
            )
            run = start_train(ids + plan_ids, "train (with the plan)", plan_features=list(HandSim.PLAN_FEATURES))
            steps = trial_steps(trial_seconds, cfg.control.rate_hz)
            pre = round(pre_roll_s * cfg.control.rate_hz)
            trials = {"none": client.trial(steps, "feedforward", seed=10_000 + seed, pre_roll_steps=pre)}
            # the model is named, so the plan model's announcement, if it comes mid-trial, changes nothing
            client.configure_optimizer(algorithm="stabilizer", model_version=version, seed=seed)
            trials["stabilizer"] = client.trial(steps, "optimizer", seed=10_000 + seed, pre_roll_steps=pre)
            plan_version = wait_train(run, "train (with the plan)")
            log(
                f"search during the task in bouts: {len(plan_ids)} episodes; motion-aware model {plan_version} ({time.perf_counter() - t0:.1f} s)"
            )
            client.configure_optimizer(algorithm="adaptive", model_version=task_version, seed=seed)
            trials["adaptive"] = client.trial(steps, "optimizer", seed=10_000 + seed, pre_roll_steps=pre)
            swaps = client.optimizer_status().adapt_swaps
            client.configure_optimizer(algorithm="anticipatory", model_version=plan_version, seed=seed)
            trials["anticipatory"] = client.trial(steps, "optimizer", seed=10_000 + seed, pre_roll_steps=pre)
        finally:
            client.close()
    rate = cfg.control.rate_hz
    marks = list(marks_within(trial_seconds))
    table = {
        name: {
            **{mark_key(s): tr.l_eval_ma_at(s, rate) for s in marks},
            "tool_slide_mm": tr.truth["tool_slide_mm"],
            "tool_rot_deg": tr.truth["tool_rot_deg"],
            "released_at_s": tr.truth["released_at_s"],
            "mean_tension_n": tension_figures_n(tr.effort_tension_n)[
                0
            ],  # over all the time it was in charge, the pre-roll included
            "pred_error_T": float(np.mean([p[2] for p in tr.pred_error])) if tr.pred_error else None,
            "commands_named_their_step": tr.command_steps_ok,
        }
        for name, tr in trials.items()
    }
    log_conditions(table, marks, log)
    wall = time.perf_counter() - t0
    log(f"demo over the bus: {wall:.1f} s wall")
    if record:
        log(f"recording: {merge_parts(record)} (open it with: rerun {record})")
    return {
        "model_version": version,
        "task_model_version": task_version,
        "plan_model_version": plan_version,
        "datasets": ids,
        "task_datasets": task_ids,
        "plan_datasets": plan_ids,
        "conditions": table,
        "wall_s": wall,
        "adapt_swaps": swaps,
        "model_versions_used": sorted(trials["stabilizer"].model_versions),
        "adaptive_model_versions": sorted(trials["adaptive"].model_versions),
    }

"""``grasp-stabilizer sim run``: a task with the feedforward grasp only, and its figures."""

from __future__ import annotations

from typing import Any

import numpy as np

from grasp_stabilizer.apps.pipeline import run_trial
from grasp_stabilizer.services.sim_hand.driver import SimHandDriver
from grasp_stabilizer.services.sim_hand.scene import TaskName, tool_params
from grasp_stabilizer.shared.contracts.config import Config
from grasp_stabilizer.shared.model.evaluation import TrialSummary, l_eval_marks


def run_feedforward(
    cfg: Config, task: TaskName, seconds: float, seed: int, u_model: np.ndarray | None = None, **tool_overrides: float | None
) -> dict[str, Any]:
    """Grasp, then run ``task`` for ``seconds`` holding ``l_target_0 + u`` (u = 0 by default)."""
    tool = tool_params(task, **tool_overrides)
    hand = SimHandDriver.from_config(cfg, task, tool, seed, in_process=True)
    tr = run_trial(cfg, hand, seconds, None, u_hold=None if u_model is None else np.asarray(u_model))  # the one trial loop
    n = len(tr.l_eval)
    return {
        "task": task,
        "seed": seed,
        "tool": tool.resolved(),
        "seconds": seconds,
        "rtf": (n / cfg.control.rate_hz) / tr.loop_s,
        # simulated seconds per second of this thread's CPU time, and the share of the wall time
        # it got a core: on a shared machine rtf falls when the process waits for a core
        # (cpu_share < 1) and when the core it has runs slower (both fall together); rtf_cpu
        # separates the first from the code's own cost
        "rtf_cpu": (n / cfg.control.rate_hz) / tr.loop_cpu_s,  # a trial has >= 1 step: both times > 0
        "cpu_share": tr.loop_cpu_s / tr.loop_s,
        **TrialSummary(
            l_eval_marks(tr.l_eval, 60.0, cfg.control.rate_hz),
            tool_slide_mm=tr.tool_slide_mm,
            tool_rot_deg=tr.tool_rot_deg,
            released_at_s=tr.released_at_s,
        ).row(),
    }

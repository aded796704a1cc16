"""``grasp-stabilizer sim run``: a task with the feedforward grasp only, and its figures."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from grasp_stabilizer.shared.config import Config
from grasp_stabilizer.shared.losses import l_eval, l_eval_ma_at
from grasp_stabilizer.shared.sensing import contact_state, target_length_m
from grasp_stabilizer.apps.pipeline import capture_s_keep
from grasp_stabilizer.services.sim_hand.driver import SimHandDriver
from grasp_stabilizer.services.sim_hand.scene import TaskName, tool_params
from grasp_stabilizer.services.sim_hand.sim import SimParams


def run_feedforward(
    cfg: Config, task: TaskName, seconds: float, seed: int, u_model: np.ndarray | None = None, **tool_overrides: float | None
) -> dict[str, Any]:
    """Grasp, then run ``task`` for ``seconds`` holding ``l_target_0 + u`` (u = 0 by default)."""
    tool = tool_params(task, **tool_overrides)
    hand = SimHandDriver(task, tool, seed=seed, clock="lockstep", params=SimParams(rate_hz=cfg.control.rate_hz))
    hand.connect()
    target = target_length_m(np.zeros(cfg.hand.n_muscles) if u_model is None else np.asarray(u_model), hand.grasp_posture_m())
    s_keep = capture_s_keep(hand, cfg)
    hand.start_task()
    n = round(seconds * cfg.control.rate_hz) + 1
    le = np.empty(n)
    t0 = time.perf_counter()
    for k in range(n):
        le[k] = l_eval(contact_state(hand.read()), s_keep, cfg.stabilizer.c_loss)
        hand.write(target)
    wall = time.perf_counter() - t0
    hand.close()
    at = lambda s: l_eval_ma_at(le, s, cfg.control.rate_hz)  # noqa: E731
    return {
        "task": task,
        "seed": seed,
        "tool": tool.resolved(),
        "seconds": seconds,
        "rtf": (n / cfg.control.rate_hz) / wall,
        "tool_slide_mm": hand.tool_slide_mm,
        "tool_rot_deg": hand.tool_rot_deg,
        "released_at_s": hand.released_at_s,
        "l_eval_ma_0s": at(0.0),
        "l_eval_ma_30s": at(30.0),
        "l_eval_ma_60s": at(60.0),
    }

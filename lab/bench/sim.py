"""``bench sim``: the simulated hand alone, its real-time factor over wall and CPU time beside the
machine's steal time."""

from __future__ import annotations

import json
import os
import platform
from typing import Any

import numpy as np

from grasp_stabilizer.lab.bench.common import steal_ticks
from grasp_stabilizer.shared.contracts.config import Config


def bench_sim(
    cfg: Config, seconds: float = 60.0, tasks: tuple[str, ...] = ("hammer",), runs: int = 5, seed: int = 0, log: Any = print
) -> dict[str, Any]:
    """The simulated hand alone (``sim run``, feedforward grasp, lockstep, one thread), ``runs``
    times per task: the median real-time factor over wall time (``rtf``) and over this thread's CPU
    time (``rtf_cpu``), the share of the wall time the thread had a core, and the machine's steal
    time over each run - what tells a slow machine from slow code on a shared VM."""
    from grasp_stabilizer.apps.sim_run import run_feedforward

    out: dict[str, Any] = {}
    for task in tasks:
        each = []
        for k in range(runs):
            before = steal_ticks()
            r = run_feedforward(cfg, task, seconds, seed)  # type: ignore[arg-type]
            after = steal_ticks()
            steal = (after[0] - before[0]) / max(1, after[1] - before[1]) if before and after else None
            row = {
                "run": k + 1,
                "rtf": round(r["rtf"], 2),
                "rtf_cpu": round(r["rtf_cpu"], 2),
                "cpu_share": round(r["cpu_share"], 3),
                "steal_share": None if steal is None else round(steal, 3),
            }
            log(json.dumps({"task": task, **row}))
            each.append(row)
        med = lambda key: float(np.median([e[key] for e in each]))  # noqa: E731
        out[task] = {
            "rtf_median": med("rtf"),
            "rtf_cpu_median": med("rtf_cpu"),
            "rtf_min": min(e["rtf"] for e in each),
            "rtf_max": max(e["rtf"] for e in each),
            "runs": each,
        }
    return {
        "seconds": seconds,
        "seed": seed,
        "tasks": out,
        "machine": {"python": platform.python_version(), "cores": os.cpu_count()},
    }

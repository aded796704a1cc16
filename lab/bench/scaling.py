"""``bench scaling``: the stabilizer step on one thread against the number of hands, the horizon T
and the hidden width, each beside its FLOP limit, and the plot of it."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path
from typing import Any

import numpy as np

from grasp_stabilizer.lab.bench.common import cpu_model, random_trained_like_model, sgemm_gflops
from grasp_stabilizer.lab.bench.ticks import kernel_of, time_ticks, tune_for
from grasp_stabilizer.shared.contracts.config import Config

#: The sweeps of ``bench scaling``: one factor at a time from the paper's settings (hands 1, T 10, width 100).
SCALING_HANDS = (1, 4, 16, 64)
SCALING_T = (5, 10, 20, 40)
SCALING_WIDTH = (100, 200, 400)


def bench_scaling(
    cfg: Config,
    seed: int = 0,
    target_s: float = 1.5,
    log: Any = print,
    hands: tuple[int, ...] = SCALING_HANDS,
    horizons: tuple[int, ...] = SCALING_T,
    widths: tuple[int, ...] = SCALING_WIDTH,
) -> dict[str, Any]:
    """The stabilizer step on one thread against the number of hands, the horizon T and the hidden
    width (one at a time from the paper's settings), each beside its FLOP limit (the step's FLOPs at
    the single-thread sgemm rate measured in the same run). ~``target_s`` of timing per point."""
    import torch
    from threadpoolctl import threadpool_limits

    from grasp_stabilizer.shared.contracts.config import with_overrides
    from grasp_stabilizer.shared.model.predictive_model import ModelHeader
    from grasp_stabilizer.shared.model.torch_model import fold

    torch.set_num_threads(1)
    rows: list[dict[str, Any]] = []
    nets: dict[tuple[int, int], Any] = {}

    def point(sweep: str, H: int, T: int, width: int, gflops: float) -> None:
        c = with_overrides(
            cfg,
            {
                "model.horizon_T": T,
                "model.hidden": [width] * len(cfg.model.hidden),
                "train.split_block_steps": max(cfg.train.split_block_steps, 2 * T),
            },
        )
        if (T, width) not in nets:
            nets[(T, width)] = fold(random_trained_like_model(c, seed), ModelHeader.from_config(c), c.stabilizer.dtype)
        tune_for(c, nets[(T, width)], H)  # as the optimizer does at start when it serves several hands
        probe, flops = time_ticks(c, nets[(T, width)], H, 5, 3, seed)
        steps = int(np.clip(target_s * 1e3 / max(np.median(probe), 1e-3), 20, 2000))
        # the sgemm probe right beside each point: this VM's speed drifts within a run
        g_before = sgemm_gflops(seconds=0.15)
        times, flops = time_ticks(c, nets[(T, width)], H, steps, 5, seed)
        gflops = max(g_before, sgemm_gflops(seconds=0.15))
        per_hand = float(np.median(times)) / H
        limit = flops / (gflops * 1e9) * 1e3
        row = {
            "sweep": sweep,
            "hands": H,
            "T": T,
            "width": width,
            "per_hand_ms": per_hand,
            "tick_ms": float(np.median(times)),
            "flop_limit_ms": limit,
            "ratio_to_limit": per_hand / limit,
            "step_mflop": flops / 1e6,
            "ticks": steps,
            "sgemm_gflops": gflops,
        }
        rows.append(row)
        log(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}))

    T0, W0 = cfg.model.horizon_T, cfg.model.hidden[0]
    with threadpool_limits(limits=1):
        gflops = sgemm_gflops()
        for H in hands:
            point("hands", H, T0, W0, gflops)
        for T in horizons:
            point("T", 1, T, W0, gflops)
        for w in widths:
            point("width", 1, T0, w, gflops)
    kernel = kernel_of(cfg, nets[(T0, W0)])
    return {
        "sgemm_gflops_1thread": gflops,
        "threads": 1,
        "device": f"CPU, {kernel}",
        "rows": rows,
        "machine": {
            "python": platform.python_version(),
            "processor": cpu_model(),
            "cores": os.cpu_count(),
        },
    }


def plot_scaling(result: dict[str, Any], path: str | Path) -> Path:
    """Three panels (hands, T, width): the measured per-hand step beside its FLOP limit, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FormatStrFormatter

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), constrained_layout=True)
    for ax, (sweep, key, label) in zip(
        axes,
        (
            ("hands", "hands", "hands served by one optimizer"),
            ("T", "T", "horizon T (control steps)"),
            ("width", "width", "hidden width"),
        ),
    ):
        rows = [r for r in result["rows"] if r["sweep"] == sweep]
        x = [r[key] for r in rows]
        ax.plot(x, [r["per_hand_ms"] for r in rows], "o-", color="tab:blue", label="measured, per hand")
        ax.plot(x, [r["flop_limit_ms"] for r in rows], "s--", color="tab:grey", label="FLOP limit (1-thread sgemm rate)")
        for r in rows:
            ax.annotate(
                f"{r['ratio_to_limit']:.1f}x", (r[key], r["per_hand_ms"]), textcoords="offset points", xytext=(4, 6), fontsize=8
            )
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xticks(x, [str(v) for v in x])
        ax.yaxis.set_major_formatter(FormatStrFormatter("%.2g"))
        ax.yaxis.set_minor_formatter(FormatStrFormatter("%.2g"))
        ax.set_xlabel(label)
        ax.set_ylabel("ms per hand per step")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(
        f"Stabilizer step on one CPU thread, {result.get('device', 'numpy')} (sgemm {result['sgemm_gflops_1thread']:.0f} GFLOP/s); "
        "one factor at a time, the others at the paper's (1 hand, T = 10, width 100)",
        fontsize=10,
    )
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p

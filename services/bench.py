"""Benchmarks that print figures (never timed tests): the optimiser step and training.

``bench optimizer`` runs the stabilizer step at the paper's settings on one CPU thread and compares
it with its floating-point floor: the step's matmul FLOPs divided by the single-thread sgemm rate
measured in the same run.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from shared.config import Config


def _random_trained_like_model(cfg: Config, seed: int = 0) -> Any:
    """A model at the paper's sizes with non-trivial BatchNorm statistics (timing needs no training)."""
    import torch

    from shared.torch_model import PredictiveModel

    torch.manual_seed(seed)
    model = PredictiveModel.from_config(cfg)
    x = torch.randn(256, cfg.model_input_dim)
    model.set_normalisation(x, torch.randn(256, cfg.model_output_dim))
    model.train()
    with torch.no_grad():
        for _ in range(20):
            model(torch.randn(64, cfg.model_input_dim))  # BatchNorm running stats move off 0/1
    return model.eval()


def sgemm_gflops(n: int = 256, seconds: float = 0.5) -> float:
    """Single-precision matmul rate of this thread (call under a 1-thread BLAS limit)."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    out = np.empty_like(a)
    np.matmul(a, b, out=out)
    reps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        np.matmul(a, b, out=out)
        reps += 1
    return 2.0 * n**3 * reps / (time.perf_counter() - t0) / 1e9


def bench_optimizer(cfg: Config, steps: int = 2000, warmup: int = 100, seed: int = 0) -> dict[str, Any]:
    """Time ``steps`` stabilizer steps on one thread; returns the figures written as JSON."""
    from threadpoolctl import threadpool_limits

    import torch

    from services.optimizer.core import GraspStabilizer
    from shared.predictive_model import ModelHeader
    from shared.torch_model import fold

    torch.set_num_threads(1)
    model = _random_trained_like_model(cfg, seed)
    header = ModelHeader.from_config(cfg)
    net = fold(model, header, cfg.stabilizer.dtype)
    stab = GraspStabilizer(net, cfg, rng=seed)
    rng = np.random.default_rng(seed + 1)
    s_keep = rng.uniform(0.2, 1.5, cfg.hand.contact_dim)
    states = [
        (s_keep + rng.normal(0, 0.1, cfg.hand.contact_dim), rng.normal(9.0, 0.3, cfg.hand.control_dim))
        for _ in range(64)
    ]
    times: list[float] = []
    flops: list[int] = []
    with threadpool_limits(limits=1):
        gflops = sgemm_gflops()
        for k in range(warmup + steps):
            s_t, i_t = states[k % len(states)]
            t0 = time.perf_counter()
            res = stab.step(s_t, i_t, s_keep)
            dt = (time.perf_counter() - t0) * 1e3
            if k >= warmup:
                times.append(dt)
                flops.append(res.flops)
    arr = np.array(times)
    mean_flops = float(np.mean(flops))
    sc = cfg.stabilizer
    return {
        "median_ms": float(np.median(arr)),
        "p99_ms": float(np.percentile(arr, 99)),
        "mean_ms": float(arr.mean()),
        "flop_limit_ms": mean_flops / (gflops * 1e9) * 1e3,
        "step_mflop": mean_flops / 1e6,
        "sgemm_gflops_1thread": gflops,
        "steps": steps,
        "threads": 1,
        "params": {
            "T": cfg.model.horizon_T,
            "hidden": list(cfg.model.hidden),
            "c_opt": sc.c_opt,
            "c_const": sc.c_const,
            "c_batch": sc.c_batch,
            "c_epoch": sc.c_epoch,
            "gamma_max": sc.gamma_max,
            "c_min": sc.c_min,
            "c_adj": sc.c_adj,
            "c_loss": sc.c_loss,
            "dtype": sc.dtype,
        },
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
    }


def bench_train(cfg: Config, seed: int = 0) -> dict[str, Any]:
    """Train at the paper's settings on synthetic-plant search data; returns the time and losses."""
    from services.pipeline import collect_search, synthetic_plant
    from services.trainer.core import train_model

    episodes = collect_search(cfg, synthetic_plant(cfg), cfg.search.steps, 180, seed)
    res = train_model(episodes, cfg)
    return {
        "seconds": res.seconds,
        "device": res.device,
        "samples": cfg.search.steps,
        "train_windows": res.n_train,
        "test_windows": res.n_test,
        "epochs": cfg.train.epochs,
        "batch_size": cfg.train.batch_size,
        "final_train_loss": res.train_loss[-1],
        "final_test_loss": res.test_loss[-1],
        "hold_test_loss": res.hold_test_loss,
    }


def write_json(path: str | Path | None, data: dict[str, Any]) -> None:
    if path is None:
        return
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(data, indent=2) + "\n")

"""What every benchmark shares: a model at the paper's sizes like a trained one, the machine's
single-thread sgemm rate and CPU model, and writing the figures as JSON."""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from grasp_stabilizer.shared.contracts.config import Config


def random_trained_like_model(cfg: Config, seed: int = 0) -> Any:
    """A model at the paper's sizes with non-trivial BatchNorm statistics (timing needs no training)."""
    import torch

    from grasp_stabilizer.shared.model.torch_model import PredictiveModel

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
    """Single-precision matmul rate of this thread (call under a 1-thread BLAS limit): the best of
    five windows (a rate limit is a peak; the best window is the one the VM least disturbed)."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    out = np.empty_like(a)
    np.matmul(a, b, out=out)
    best = 0.0
    for _ in range(5):
        reps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds / 5:
            np.matmul(a, b, out=out)
            reps += 1
        best = max(best, 2.0 * n**3 * reps / (time.perf_counter() - t0) / 1e9)
    return best


def cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else what platform says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def write_json(path: str | Path | None, data: dict[str, Any]) -> None:
    if path is None:
        return
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(data, indent=2) + "\n")


def steal_ticks() -> tuple[int, int] | None:
    """(steal, total) jiffies of all CPUs from ``/proc/stat`` (Linux); None elsewhere. Steal is
    time the hypervisor ran something else while this VM's CPU wanted to run."""
    try:
        f = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    except (OSError, ValueError, IndexError):
        return None
    return (f[7] if len(f) > 7 else 0), sum(f[:8])

"""``bench optimizer``: the stabilizer step at the paper's settings on one CPU thread, compared with
its floating-point floor: the step's matmul FLOPs divided by the single-thread sgemm rate measured
in the same run; beside it the same step in eager PyTorch and as numpy calls. On a torch device:
the hands searched together, beside the CPU's fused kernel."""

from __future__ import annotations

import os
import platform
import time
from typing import Any

import numpy as np

from grasp_stabilizer.lab.bench.common import cpu_model, random_trained_like_model, sgemm_gflops
from grasp_stabilizer.lab.bench.ticks import Ticker, bench_states, kernel_of, time_ticks, tune_for
from grasp_stabilizer.shared.contracts.config import Config


def eager_torch_step(model: Any, cfg: Config, s_t: Any, i_t: Any, s_keep: Any, u_prev: Any, rng: np.random.Generator) -> Any:
    """The same algorithm written the straightforward way in eager PyTorch (batched candidates,
    autograd for the gradient, the unfolded model): the baseline the fast core is measured against."""
    import torch

    sc, T, m = cfg.stabilizer, cfg.model.horizon_T, cfg.hand.n_muscles
    lo, hi = cfg.limits.u_min, cfg.limits.u_max
    si = torch.as_tensor(np.concatenate([s_t, i_t]), dtype=torch.float32)
    keep = torch.as_tensor(s_keep, dtype=torch.float32)

    def loss(U: Any) -> Any:
        x = torch.cat([si.expand(U.shape[0], -1), U.reshape(U.shape[0], -1)], 1)
        d = model(x).reshape(-1, T, keep.shape[0]) - keep
        w = torch.where(d >= 0, 1.0, sc.c_loss)
        return (w * d * d).sum((1, 2)) / T + sc.c_min * (U * U).sum((1, 2)) + sc.c_adj * ((U[:, :-1] - U[:, 1:]) ** 2).sum((1, 2))

    u_sent = torch.as_tensor(u_prev[1], dtype=torch.float32)
    const = torch.linspace(lo, hi, sc.c_const)[:, None, None].expand(-1, T, m).clone()
    shifted = torch.as_tensor(np.concatenate([u_prev[1:], u_prev[-1:]]), dtype=torch.float32)
    noisy = shifted + torch.as_tensor(rng.uniform(-sc.init_noise, sc.init_noise, (sc.c_opt, T, m)), dtype=torch.float32)
    U = torch.cat([const, noisy]).clamp(lo, hi)
    U[:, 0] = u_sent
    with torch.no_grad():
        u_opt = U[int(torch.argmin(loss(U)))]
    gammas = torch.linspace(0, sc.gamma_max, sc.c_batch)[:, None, None]
    for _ in range(sc.c_epoch):
        u = u_opt.clone().requires_grad_(True)
        (g,) = torch.autograd.grad(loss(u[None]).sum(), u)
        g[0] = 0.0
        with torch.no_grad():
            cand = (u_opt - gammas * g / g.norm().clamp_min(1e-12)).clamp(lo, hi)
            u_opt = cand[int(torch.argmin(loss(cand)))]
    return u_opt.numpy()


def bench_optimizer(
    cfg: Config,
    steps: int = 2000,
    warmup: int = 100,
    seed: int = 0,
    eager_steps: int = 200,
    hands: int = 1,
    numpy_steps: int = 300,
    rounds: int = 10,
    controllers: tuple[str, ...] = ("stabilizer", "adaptive"),
    controller_steps: int = 400,
) -> dict[str, Any]:
    """Time ``steps`` stabilizer ticks of ``hands`` hands on one thread, beside the same step in
    eager PyTorch and as numpy calls (``stabilizer.cpu_kernel=numpy``), in the same run; returns the
    figures written as JSON.

    The FLOP limit is the step's FLOPs at the single-thread sgemm rate (256 x 256). This VM's speed
    drifts by tens of percent within seconds, so the timing runs in ``rounds`` blocks, each right
    after its own sgemm probe: ``per_hand_vs_flop_limit`` is the median of the blocks' ratios.
    ``controllers``: each one's whole step (elapsed_ms: its hooks included), one hand, interleaved."""
    import torch
    from threadpoolctl import threadpool_limits

    from grasp_stabilizer.shared.contracts.config import with_overrides
    from grasp_stabilizer.shared.model.predictive_model import ModelHeader
    from grasp_stabilizer.shared.model.torch_model import fold

    torch.set_num_threads(1)
    model = random_trained_like_model(cfg, seed)
    header = ModelHeader.from_config(cfg)
    net = fold(model, header, cfg.stabilizer.dtype)
    sc = cfg.stabilizer
    kernel = kernel_of(cfg, net)
    rng = np.random.default_rng(seed + 1)
    s_keep, states = bench_states(cfg, rng)
    with threadpool_limits(limits=1):
        blocking = tune_for(cfg, net, hands)
        ticker = Ticker(cfg, net, hands, seed)
        ticker.run(warmup)
        times: list[float] = []
        rates: list[float] = []
        ratios: list[float] = []
        mean_flops = 0.0
        per_round = max(1, steps // rounds)
        for _ in range(rounds):
            g = sgemm_gflops(seconds=0.1)
            ts, _, mean_flops = ticker.run(per_round)
            rates.append(g)
            times += ts
            ratios.append(float(np.median(ts)) / hands / (mean_flops / (g * 1e9) * 1e3))
        numpy_times: list[float] = []
        if kernel == "fused" and numpy_steps > 0:  # the same step as one numpy call per array operation
            numpy_times, _ = time_ticks(with_overrides(cfg, {"stabilizer.cpu_kernel": "numpy"}), net, 1, numpy_steps, 20, seed)
        eager: list[float] = []
        u_prev = np.zeros((cfg.model.horizon_T, cfg.hand.n_muscles))
        for k in range(eager_steps + 10):
            s_t, i_t = states[k % len(states)]
            t0 = time.perf_counter()
            u_prev = eager_torch_step(model, cfg, s_t, i_t, s_keep, u_prev, rng)
            if k >= 10:
                eager.append((time.perf_counter() - t0) * 1e3)
        ctrl_figs: dict[str, Any] = {}
        if controllers:
            tickers = {c: Ticker(cfg, net, 1, seed, controller=c) for c in controllers}
            walls: dict[str, list[float]] = {c: [] for c in controllers}
            own: dict[str, list[float]] = {c: [] for c in controllers}
            for t in tickers.values():
                t.run(30)  # past the window an adaptive target needs (T + 10 steps)
            for _ in range(max(1, controller_steps // 20)):
                for c, t in tickers.items():
                    w, e, _ = t.run(20)
                    walls[c] += w
                    own[c] += e
            ctrl_figs = {
                c: {
                    "median_ms": float(np.median(own[c])),
                    "p99_ms": float(np.percentile(own[c], 99)),
                    "wall_median_ms": float(np.median(walls[c])),
                }
                for c in controllers
            }
        # one hand's products (its initial batch and a line search) through every layer: BLAS, as the
        # kernel calls it, against a compiled small-GEMM on this CPU
        products = None
        if kernel == "fused":
            from grasp_stabilizer.lab.bench.gemm import small_products

            layers = [tuple(np.shape(net.A_u)), *[tuple(np.shape(a)) for a in net.hidden_AT], tuple(np.shape(net.out_AT))]
            products = small_products((sc.c_const + sc.c_opt, sc.c_batch), layers)  # type: ignore[arg-type]
    arr = np.array(times)
    per_hand = float(np.median(arr)) / hands
    gflops = float(np.median(rates))
    limit_ms = mean_flops / (gflops * 1e9) * 1e3
    return {
        "median_ms": float(np.median(arr)),
        "p99_ms": float(np.percentile(arr, 99)),
        "mean_ms": float(arr.mean()),
        "hands": hands,
        "per_hand_ms": per_hand,
        "per_hand_vs_flop_limit": float(np.median(ratios)),
        "per_hand_vs_flop_limit_range": [float(min(ratios)), float(max(ratios))],
        "kernel": kernel,
        "stacked": kernel == "fused" and hands > 1 and sc.stack_hands,
        "blocking": blocking,
        "numpy_calls_median_ms": float(np.median(numpy_times)) if numpy_times else None,
        "eager_torch_median_ms": float(np.median(eager)) if eager else None,
        "speedup_vs_eager_torch": float(np.median(eager) / per_hand) if eager else None,
        "flop_limit_ms": limit_ms,
        "step_mflop": mean_flops / 1e6,
        "sgemm_gflops_1thread": gflops,
        "sgemm_gflops_range": [float(min(rates)), float(max(rates))],
        "controllers_whole_step": ctrl_figs,
        "small_products": products,
        "steps": len(times),
        "threads": 1,
        "cpu": cpu_model(),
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
        "machine": {"python": platform.python_version(), "processor": cpu_model(), "cores": os.cpu_count()},
    }


def bench_optimizer_device(
    cfg: Config, device: str, hands: tuple[int, ...] = (1, 16, 256), seconds: float = 2.0, seed: int = 0
) -> dict[str, Any]:
    """Per-hand step time on a torch device (``cuda``, ``cpu``) for each number of hands, the hands
    searched together (torch_search), beside the CPU's fused kernel in the same run."""
    import torch
    from threadpoolctl import threadpool_limits

    from grasp_stabilizer.shared.contracts.config import with_overrides
    from grasp_stabilizer.shared.model.predictive_model import ModelHeader
    from grasp_stabilizer.shared.model.torch_model import fold

    torch.set_num_threads(1)
    net = fold(random_trained_like_model(cfg, seed), ModelHeader.from_config(cfg), cfg.stabilizer.dtype)
    on_dev = with_overrides(cfg, {"stabilizer.device": device})
    rows = []
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    with threadpool_limits(limits=1):
        for H in hands:
            row: dict[str, Any] = {"hands": H}
            for label, c in ((f"torch-{device}", on_dev), ("cpu-fused", cfg)):
                if label == "cpu-fused":
                    tune_for(c, net, H)
                t = Ticker(c, net, H, seed)
                t.run(3)
                sync()
                probe, _, _ = t.run(3)
                n = int(np.clip(seconds * 1e3 / max(np.median(probe), 1e-3), 5, 2000))
                ts, _, _ = t.run(n)
                sync()
                row[f"{label}_per_hand_ms"] = float(np.median(ts)) / H
                row[f"{label}_tick_ms"] = float(np.median(ts))
            rows.append(row)
    name = torch.cuda.get_device_name() if device.startswith("cuda") else cpu_model()
    return {"device": device, "device_name": name, "cpu": cpu_model(), "rows": rows}

"""Benchmarks that print figures (never timed tests): the optimiser step and training.

``bench optimizer`` runs the stabilizer step at the paper's settings on one CPU thread and compares
it with its floating-point floor: the step's matmul FLOPs divided by the single-thread sgemm rate
measured in the same run.
"""

from __future__ import annotations

import json
import os
import platform
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from grasp_stabilizer.shared.contracts.config import Config


def _random_trained_like_model(cfg: Config, seed: int = 0) -> Any:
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


def _bench_states(cfg: Config, rng: np.random.Generator, n: int = 64) -> tuple[Any, list[tuple[Any, Any]]]:
    s_keep = rng.uniform(0.2, 1.5, cfg.hand.contact_dim)
    return s_keep, [
        (s_keep + rng.normal(0, 0.1, cfg.hand.contact_dim), rng.normal(9.0, 0.3, cfg.hand.control_dim)) for _ in range(n)
    ]


def _kernel_of(cfg: Config, net: Any) -> str:
    """How a stabilizer on ``net`` under ``cfg`` runs its step: ``fused`` or ``numpy`` (calls)."""
    from grasp_stabilizer.services.optimizer.engine.core import GraspStabilizer

    return "fused" if GraspStabilizer(net, cfg).fused is not None else "numpy"


class _Ticker:
    """``hands`` stabilizers on one model, ticked together as the optimizer service does; each call
    runs more ticks of the same hands (so that timing can be interleaved with the sgemm probe)."""

    def __init__(self, cfg: Config, net: Any, hands: int, seed: int = 0, controller: str = "stabilizer"):
        from grasp_stabilizer.services.optimizer.service.factory import make_controller

        self.stabs = [make_controller(controller, cfg, net, seed=seed + h) for h in range(hands)]
        self.s_keep, self.states = _bench_states(cfg, np.random.default_rng(seed + 1))
        self.k = 0

    def run(self, ticks: int) -> tuple[list[float], list[float], float]:
        """Tick times (ms, wall), each hand's own elapsed_ms, and the mean FLOPs of one hand's step."""
        from grasp_stabilizer.services.optimizer.engine.core import step_batch

        times: list[float] = []
        elapsed: list[float] = []
        flops: list[int] = []
        for _ in range(ticks):
            k = self.k
            items = [(st, (*self.states[(k + 7 * h) % len(self.states)], self.s_keep, None)) for h, st in enumerate(self.stabs)]
            t0 = time.perf_counter()
            res = step_batch(items)
            times.append((time.perf_counter() - t0) * 1e3)
            for r in res:
                if isinstance(r, BaseException):
                    raise r
                elapsed.append(r.elapsed_ms)
            flops.append(res[0].flops)  # type: ignore[union-attr]
            self.k += 1
        return times, elapsed, float(np.mean(flops))


def time_ticks(cfg: Config, net: Any, hands: int, steps: int, warmup: int, seed: int = 0) -> tuple[list[float], float]:
    """``steps`` ticks of ``hands`` stabilizers on one model, each tick all hands stepped together
    (as the optimizer service does); the tick times in ms and the mean FLOPs of one hand's step.
    Call under a 1-thread BLAS limit."""
    t = _Ticker(cfg, net, hands, seed)
    t.run(warmup)
    times, _, flops = t.run(steps)
    return times, flops


def _tune_for(cfg: Config, net: Any, hands: int) -> str:
    """Measure the stacked kernel's blocking for ``hands`` hands, as the optimizer does at start."""
    from grasp_stabilizer.services.optimizer.engine import fused
    from grasp_stabilizer.services.optimizer.engine.core import GraspStabilizer

    st = GraspStabilizer(net, cfg)
    if st.fused is None or hands < 2 or not cfg.stabilizer.stack_hands:
        return "not stacked"
    return fused.tune(st.fused, st.fused_search, hands).measured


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
    model = _random_trained_like_model(cfg, seed)
    header = ModelHeader.from_config(cfg)
    net = fold(model, header, cfg.stabilizer.dtype)
    sc = cfg.stabilizer
    kernel = _kernel_of(cfg, net)
    rng = np.random.default_rng(seed + 1)
    s_keep, states = _bench_states(cfg, rng)
    with threadpool_limits(limits=1):
        blocking = _tune_for(cfg, net, hands)
        ticker = _Ticker(cfg, net, hands, seed)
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
            tickers = {c: _Ticker(cfg, net, 1, seed, controller=c) for c in controllers}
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
    net = fold(_random_trained_like_model(cfg, seed), ModelHeader.from_config(cfg), cfg.stabilizer.dtype)
    on_dev = with_overrides(cfg, {"stabilizer.device": device})
    rows = []
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    with threadpool_limits(limits=1):
        for H in hands:
            row: dict[str, Any] = {"hands": H}
            for label, c in ((f"torch-{device}", on_dev), ("cpu-fused", cfg)):
                if label == "cpu-fused":
                    _tune_for(c, net, H)
                t = _Ticker(c, net, H, seed)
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
            nets[(T, width)] = fold(_random_trained_like_model(c, seed), ModelHeader.from_config(c), c.stabilizer.dtype)
        _tune_for(c, nets[(T, width)], H)  # as the optimizer does at start when it serves several hands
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
    kernel = _kernel_of(cfg, nets[(T0, W0)])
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


def bench_train(cfg: Config, seed: int = 0, progress: Any = None) -> dict[str, Any]:
    """Train at the paper's settings on synthetic-plant search data; returns the time and losses."""
    from grasp_stabilizer.apps.pipeline import collect_search, synthetic_plant
    from grasp_stabilizer.services.trainer.core import train_model

    episodes = collect_search(cfg, synthetic_plant(cfg), cfg.search.steps, 180, seed)
    res = train_model(episodes, cfg, progress=progress)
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


def _pinning(names: tuple[str, ...], hands: tuple[str, ...], pin: bool) -> dict[str, list[str]]:
    """``pin``: the simulated hands on the machine's last core, every other process on the rest
    (``taskset``). The simulators stand in for hardware that runs on its own; on one box their
    physics bursts (~5 ms a step each) would otherwise land on the cores of the system under test.
    Empty when not asked, on one core, or without ``taskset``."""
    import shutil

    from grasp_stabilizer.apps.system import _processes

    n = os.cpu_count() or 1
    if not pin or n < 2 or shutil.which("taskset") is None:
        return {}
    sims, rest = str(n - 1), f"0-{n - 2}"
    return {p: ["taskset", "-c", sims if svc == "sim_hand" else rest] for p, svc, _ in _processes(names, hands)} | {
        "router": ["taskset", "-c", rest]
    }


@contextmanager
def _bench_system(
    cfg: Config,
    data_dir: str | Path,
    base: dict[str, Any],
    log_dir: Path,
    seed: int = 0,
    hands: tuple[str, ...] = (),
    topology: str = "peer",
    pin: bool = False,
) -> Iterator[Any]:
    """sim_hand, hand_io, optimizer and trainer as processes on loopback (``hands``: a sim_hand and
    a hand_io per hand, one optimizer for all), with a model like a trained one in ``data_dir``;
    yields the launch and a client per hand once every optimizer hand uses that model."""
    from grasp_stabilizer.apps.system import hand_clients, launch
    from grasp_stabilizer.shared.contracts.config import with_overrides
    from grasp_stabilizer.shared.model.predictive_model import ModelHeader
    from grasp_stabilizer.shared.model.torch_model import save_model

    models = Path(data_dir) / "models"
    if not (models / "bench.safetensors").exists():
        models.mkdir(parents=True, exist_ok=True)
        save_model(
            models / "bench.safetensors", _random_trained_like_model(cfg, seed), ModelHeader.from_config(cfg, version="bench")
        )
    run_cfg = with_overrides(cfg, {"data_dir": str(data_dir), **base})
    names = ("sim_hand", "hand_io", "optimizer", "trainer")
    ids = hands or (run_cfg.bus.hand_id,)
    with launch(
        run_cfg, services=names, topology=topology, log_dir=log_dir, hands=hands, prefix_of=_pinning(names, hands, pin)
    ) as sysp:
        clients = hand_clients(sysp, ids, names)
        try:
            for c in clients.values():
                c.wait_model("bench")
            yield sysp, clients
        finally:
            for c in clients.values():
                c.close()


@contextmanager
def _realtime_system(cfg: Config, data_dir: str | Path, base: dict[str, Any], log_dir: Path, seed: int = 0) -> Iterator[Any]:
    """:func:`_bench_system` of one hand on the real-time clock; yields the launch and its client."""
    with _bench_system(cfg, data_dir, {"sim_hand.clock": "realtime", **base}, log_dir, seed) as (sysp, clients):
        yield sysp, next(iter(clients.values()))


def _realtime_processes(procs: dict[str, Any]) -> list[str]:
    """Which of a launch's processes run at ``SCHED_FIFO`` (their main thread, which every other
    thread inherits from); empty where the platform has no such policy."""
    from grasp_stabilizer.shared.runtime.realtime import supported

    if not supported():
        return []
    out = []
    for name, p in procs.items():
        try:
            if os.sched_getscheduler(p.pid) == os.SCHED_FIFO:
                out.append(name)
        except OSError:  # gone
            pass
    return sorted(out)


def bench_loop(
    cfg: Config,
    rates: tuple[float, ...] = (5, 20, 50, 100),
    seconds: float = 30.0,
    seed: int = 0,
    log: Any = print,
    monitor: bool = False,
    hands: int = 1,
    pin: bool = False,
) -> dict[str, Any]:
    """The closed loop over Zenoh in real time: sim_hand (real-time clock) -> hand_io -> optimizer
    -> hand_io, each its own process, at rising control rates. Latency is state published ->
    command received by hand_io; a deadline miss is a step with no command in time. ``hands``: that
    many simulated hands (a sim_hand and a hand_io each) through one optimizer, all at once; the
    figures per hand."""
    import tempfile
    import threading

    from grasp_stabilizer.apps.system import hand_ids

    results = []
    with tempfile.TemporaryDirectory(prefix="gs-bench-") as tmp_dir:
        tmp = os.environ.get("GS_BENCH_DIR", tmp_dir)  # keep the service logs when asked
        for rate in rates:
            first = f"bench{int(rate)}"
            ids = hand_ids(f"{first}h0", hands) if hands > 1 else (first,)
            base: dict[str, Any] = {"control.rate_hz": rate, "bus.hand_id": ids[0], "sim_hand.clock": "realtime"}
            if monitor:  # every service records to a .rrd, as in a monitored run
                from grasp_stabilizer.shared.monitor import new_recording_id

                base.update(
                    {
                        "monitor.sink": "file",
                        "monitor.path": str(Path(tmp) / f"bench{int(rate)}.rrd"),
                        "monitor.recording_id": new_recording_id(),
                    }
                )
            # many hands: through a router (one link per process; a full mesh of 19 peers measured
            # worse tails here), one hand: peers
            with _bench_system(
                cfg,
                tmp,
                base,
                Path(tmp) / f"logs{int(rate)}",
                seed,
                ids if hands > 1 else (),
                topology="router" if hands > 1 else "peer",
                pin=pin,
            ) as (sysp, clients):
                fifo = _realtime_processes(sysp.procs)
                rows: dict[str, Any] = {}
                errors: list[str] = []

                def one(h: str) -> None:
                    try:
                        rows[h] = measure_stabilized(clients[h], int(rate * seconds), timeout_s=seconds * 3 + 30, start_task=True)
                    except Exception as err:  # reported with the hand's name
                        errors.append(f"hand {h}: {err}")

                threads = [threading.Thread(target=one, args=(h,)) for h in ids]
                for t in threads:
                    t.start()
                for t in threads:
                    t.join()
                if errors:
                    raise RuntimeError("; ".join(errors))
            if hands == 1:
                row = {"rate_hz": rate, **rows[ids[0]]}
            else:
                per = [rows[h] for h in ids]
                row = {
                    "rate_hz": rate,
                    "hands": hands,
                    "deadline_misses": sum(r["deadline_misses"] for r in per),
                    "steps": sum(r["steps"] for r in per),
                    "latency_median_ms_worst_hand": max(r["latency_median_ms"] or 0.0 for r in per),
                    "latency_p99_ms_worst_hand": max(r["latency_p99_ms"] or 0.0 for r in per),
                    "per_hand": {h: rows[h] for h in ids},
                }
            row["realtime_processes"] = fifo  # the processes that did run at SCHED_FIFO (asked is not got)
            log(json.dumps(row))
            results.append(row)
    return {
        "seconds_per_rate": seconds,
        "hands": hands,
        "monitoring": monitor,
        "pinned": bool(_pinning(("sim_hand",), (), pin)),
        "realtime_priority": cfg.control.realtime_priority,
        "rates": results,
        "machine": {"python": platform.python_version(), "cores": os.cpu_count()},
    }


def bench_trial(
    cfg: Config, seconds: float = 60.0, task: str = "hammer", seed: int = 0, runs: int = 1, log: Any = print
) -> dict[str, Any]:
    """``runs`` lockstep trials of ``task`` over the services (sim_hand, hand_io, optimizer with the
    stabilizer, as processes on loopback), each ``seconds`` of simulated time: the wall time of each
    trial (re-grasp, s_keep capture and the task, the system already up) and its real-time factor;
    beside them the simulator alone on the same task (``sim run``'s rtf) in the same run."""
    import tempfile

    from grasp_stabilizer.apps.sim_run import run_feedforward

    steps = round(seconds * cfg.control.rate_hz)
    alone = run_feedforward(cfg, task, seconds, seed)  # type: ignore[arg-type]
    walls: list[float] = []
    opt_ms: list[float] = []
    with tempfile.TemporaryDirectory(prefix="gs-trial-") as tmp:
        t0 = time.perf_counter()
        with _bench_system(cfg, tmp, {"bus.hand_id": "trial", "sim_hand.clock": "lockstep"}, Path(tmp) / "logs", seed) as (
            _,
            clients,
        ):
            startup_s = time.perf_counter() - t0
            client = next(iter(clients.values()))
            for k in range(runs):
                t1 = time.perf_counter()
                tr = client.trial(steps, "optimizer", seed=seed + k, task=task)
                walls.append(time.perf_counter() - t1)
                opt_ms += tr.opt_ms
                log(
                    json.dumps(
                        {
                            "run": k + 1,
                            "wall_s": round(walls[-1], 3),
                            "rtf": round(seconds / walls[-1], 1),
                            "l_eval_ma_60s": round(tr.l_eval_ma_at(min(60.0, seconds), cfg.control.rate_hz), 4),
                        }
                    )
                )
    wall = float(np.median(walls))
    return {
        "task": task,
        "seconds": seconds,
        "steps": steps,
        "runs": runs,
        "wall_s": wall,
        "rtf": seconds / wall,
        "wall_s_each": walls,
        "startup_s": startup_s,
        "sim_alone_rtf": alone["rtf"],
        "sim_alone_rtf_cpu": alone["rtf_cpu"],
        "opt_ms_median": float(np.median(opt_ms)) if opt_ms else None,
        "machine": {"python": platform.python_version(), "cores": os.cpu_count()},
    }


def _steal_ticks() -> tuple[int, int] | None:
    """(steal, total) jiffies of all CPUs from ``/proc/stat`` (Linux); None elsewhere. Steal is
    time the hypervisor ran something else while this VM's CPU wanted to run."""
    try:
        f = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    except (OSError, ValueError, IndexError):
        return None
    return (f[7] if len(f) > 7 else 0), sum(f[:8])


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
            before = _steal_ticks()
            r = run_feedforward(cfg, task, seconds, seed)  # type: ignore[arg-type]
            after = _steal_ticks()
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


def measure_stabilized(client: Any, steps: int, timeout_s: float, start_task: bool = False) -> dict[str, Any]:
    """On a running system (real-time clock): ``steps`` stabilized steps from a fresh ``set_mode``
    (after an ``s_keep`` capture, and the task's start when ``start_task``); hand_io's own figures -
    latency state published -> accepted command, deadline misses, late commands refused."""
    import threading

    count = [0]
    done = threading.Event()

    def on_state(st: Any) -> None:
        if st.mode == "stabilize":
            count[0] += 1
            if count[0] >= steps:
                done.set()

    sub = client.bus.subscribe("hand/state", on_state)
    try:
        client.control(op="set_mode", mode="hold")
        client.control(op="capture_keep", keep_s=1.0)
        if start_task:
            client.sim("start_task")
        c0 = client.control(op="status").counters  # hand_io's counters run from its start
        client.control(op="set_mode", mode="stabilize", controller="optimizer")
        if not done.wait(timeout=timeout_s):
            raise TimeoutError(f"only {count[0]} of {steps} stabilized steps within {timeout_s:.0f} s")
        rep = client.control(op="status")
        client.control(op="set_mode", mode="hold")
    finally:
        sub.undeclare()
    return {
        "steps": count[0],
        "latency_median_ms": rep.latency_median_ms,
        "latency_p99_ms": rep.latency_p99_ms,
        "deadline_misses": int(rep.counters.get("missed", 0) - c0.get("missed", 0)),
        "commands_accepted": int(rep.counters.get("accepted", 0) - c0.get("accepted", 0)),
        "late_commands_refused": int(rep.counters.get("refused:old_step", 0) - c0.get("refused:old_step", 0)),
    }


def _rss_mib(pid: int) -> float | None:
    """Resident memory of a process, MiB (Linux /proc)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def bench_soak(
    cfg: Config, minutes: float = 10.0, rate_hz: float = 50.0, sample_s: float = 30.0, seed: int = 0, log: Any = print
) -> dict[str, Any]:
    """The closed loop over Zenoh in real time for ``minutes``: deadline misses per sample, the
    resident memory of every service at the start and the end, and the optimizer's skipped states
    (its only buffer is a one-state latest-value slot; hand_io keeps none)."""
    import tempfile
    import threading

    names = ("sim_hand", "hand_io", "optimizer", "trainer")
    with tempfile.TemporaryDirectory(prefix="gs-soak-") as tmp:
        with _realtime_system(cfg, tmp, {"control.rate_hz": rate_hz, "bus.hand_id": "soak"}, Path(tmp) / "logs", seed) as (
            sysp,
            client,
        ):
            client.control(op="capture_keep", keep_s=1.0)
            client.sim("start_task")
            c0 = client.control(op="status").counters
            client.control(op="set_mode", mode="stabilize", controller="optimizer")
            stop = threading.Event()
            samples = []
            t0 = time.perf_counter()
            rss0 = {n: _rss_mib(sysp.procs[n].pid) for n in names}
            while not stop.wait(sample_s):
                st = client.control(op="status")
                opt = client.optimizer_status()
                row = {
                    "t_s": round(time.perf_counter() - t0, 1),
                    "step": st.step,
                    "missed": st.counters.get("missed", 0) - c0.get("missed", 0),
                    "accepted": st.counters.get("accepted", 0) - c0.get("accepted", 0),
                    "latency_median_ms": st.latency_median_ms,
                    "latency_p99_ms": st.latency_p99_ms,
                    "optimizer_skipped": opt.skipped,
                    "rss_mib": {n: _rss_mib(sysp.procs[n].pid) for n in names},
                }
                samples.append(row)
                log(json.dumps(row))
                if row["t_s"] >= minutes * 60:
                    stop.set()
            client.control(op="set_mode", mode="hold")
    rss1 = samples[-1]["rss_mib"] if samples else {}
    growth = {n: (rss1[n] - rss0[n]) / rss0[n] * 100 for n in names if rss0.get(n) and rss1.get(n)}
    # the first sample is after start-up allocations settled; growth from there is the leak figure
    first = samples[0]["rss_mib"] if samples else {}
    growth_after_first = {n: (rss1[n] - first[n]) / first[n] * 100 for n in names if first.get(n) and rss1.get(n)}
    return {
        "minutes": minutes,
        "rate_hz": rate_hz,
        "steps": samples[-1]["accepted"] if samples else 0,
        "deadline_misses": samples[-1]["missed"] if samples else None,
        "rss_mib_start": rss0,
        "rss_mib_end": rss1,
        "rss_growth_pct": growth,
        "rss_growth_after_first_sample_pct": growth_after_first,
        "samples": samples,
        "machine": {"python": platform.python_version(), "cores": os.cpu_count()},
    }


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system) a process has used so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bench_replay(
    cfg: Config,
    hands: tuple[int, ...] = (4, 8, 16, 32, 64),
    seconds: float = 60.0,
    rate_hz: float = 20.0,
    seed: int = 0,
    log: Any = print,
    search: bool = True,
) -> dict[str, Any]:
    """One optimizer (its own process, behind a router) serving N hands in real time, with no
    physics: this process plays N hand-IOs, publishing recorded hand states (a Variable Search on
    the synthetic hand, model units) for every hand at ``rate_hz`` on the hand's own keys, and
    takes each command back. Latency: state published -> command received; a deadline miss: no
    command before the hand's next state. ``search``: after the listed N, if the largest still had
    no miss, double N until one misses, then bisect between the last clean N and it."""
    import tempfile
    import threading

    from grasp_stabilizer.apps.pipeline import collect_search, synthetic_plant
    from grasp_stabilizer.apps.system import hand_clients, hand_ids, launch
    from grasp_stabilizer.shared.contracts.msgs import Command, HandState
    from grasp_stabilizer.shared.model.predictive_model import ModelHeader
    from grasp_stabilizer.shared.model.torch_model import save_model

    eps = collect_search(cfg, synthetic_plant(cfg), steps=int(rate_hz * 30), episode_steps=int(rate_hz * 30), seed=seed)
    rec_s = np.concatenate([e.s for e in eps])
    rec_i = np.concatenate([e.i for e in eps])
    rec_u = np.concatenate([e.u for e in eps])
    s_keep = rec_s[: int(rate_hz)].mean(axis=0)
    period = 1.0 / rate_hz
    rows: list[dict[str, Any]] = []

    def run(n: int, tmp: str) -> dict[str, Any]:
        ids = hand_ids("replay0", n)
        version = "replay"
        save_model(
            Path(tmp) / "models" / f"{version}.safetensors",
            _random_trained_like_model(cfg, seed),
            ModelHeader.from_config(cfg, version=version),
        )
        base = {"data_dir": tmp, "bus.hand_id": ids[0], "control.rate_hz": rate_hz}
        with launch(
            base, services=("optimizer", "trainer"), topology="router", log_dir=Path(tmp) / f"logs{n}", hands=ids
        ) as sysp:
            clients = hand_clients(sysp, ids, ("optimizer", "trainer"))
            try:
                for k, c in enumerate(clients.values()):
                    c.configure_optimizer(algorithm="stabilizer", model_version=version, seed=k)
                lat: dict[str, list[float]] = {h: [] for h in ids}
                sent: dict[str, dict[int, float]] = {h: {} for h in ids}
                lock = threading.Lock()

                def on_cmd(h: str, cmd: Command) -> None:
                    t = time.perf_counter()
                    with lock:
                        t0 = sent[h].get(cmd.step)
                        if t0 is not None and t - t0 < period:
                            lat[h].append((t - t0) * 1e3)

                subs = [c.bus.subscribe("hand/command", lambda m, h=h: on_cmd(h, m)) for h, c in clients.items()]
                opt_cpu0 = _cpu_s(sysp.procs["optimizer"].pid)
                steps = int(seconds * rate_hz)
                t_start = time.perf_counter() + 0.5
                for k in range(steps + 1):
                    for j, (h, c) in enumerate(clients.items()):
                        # the hands tick at staggered phases, as simulated hands on one machine do
                        t_due = t_start + k * period + j * period / n
                        delay = t_due - time.perf_counter()
                        if delay > 0:
                            time.sleep(delay)
                        if k == steps:
                            continue
                        r = (k + 37 * j) % len(rec_s)
                        msg = HandState(
                            step=k,
                            hand_time_s=k * period,
                            s=rec_s[r].tolist(),
                            i=rec_i[r].tolist(),
                            u_applied=rec_u[r].tolist(),
                            mode="stabilize",
                            controller="optimizer",
                            s_keep=s_keep.tolist(),
                            keep_id=1,
                        )
                        with lock:
                            sent[h][k] = time.perf_counter()
                        c.bus.publish("hand/state", msg)
                time.sleep(period)  # the last commands' deadline
                opt_cpu = _cpu_s(sysp.procs["optimizer"].pid) - opt_cpu0
                del subs
            finally:
                for c in clients.values():
                    c.close()
        per_hand = {
            h: {
                "answered": len(v),
                "misses": steps - len(v),
                "latency_median_ms": float(np.median(v)) if v else None,
                "latency_p99_ms": float(np.percentile(v, 99)) if v else None,
            }
            for h, v in lat.items()
        }
        allv = [x for v in lat.values() for x in v]
        row = {
            "hands": n,
            "steps_per_hand": steps,
            "deadline_misses": int(sum(p["misses"] for p in per_hand.values())),
            "latency_median_ms": float(np.median(allv)) if allv else None,
            "latency_p99_ms": float(np.percentile(allv, 99)) if allv else None,
            "worst_hand_p99_ms": max((p["latency_p99_ms"] or 0.0) for p in per_hand.values()),
            # the optimizer process's CPU time per answered step (its worker, Zenoh, messages, stats)
            "optimizer_cpu_ms_per_step": opt_cpu * 1e3 / max(1, len(allv)),
            "optimizer_cpu_share": opt_cpu / seconds,
            "per_hand": per_hand,
        }
        log(json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items() if k != "per_hand"}))
        return row

    with tempfile.TemporaryDirectory(prefix="gs-replay-") as tmp:
        for n in hands:
            rows.append(run(n, tmp))
        if search:
            clean = [r["hands"] for r in rows if r["deadline_misses"] == 0]
            dirty = [r["hands"] for r in rows if r["deadline_misses"] > 0]
            lo = max(clean) if clean else 0
            hi = min([d for d in dirty if d > lo], default=None)
            while hi is None and lo:  # double until a miss
                r = run(lo * 2, tmp)
                rows.append(r)
                lo, hi = (lo * 2, None) if r["deadline_misses"] == 0 else (lo, lo * 2)
                if lo >= 1024:
                    break
            while hi is not None and hi - lo > max(1, lo // 8):
                mid = (lo + hi) // 2
                r = run(mid, tmp)
                rows.append(r)
                lo, hi = (mid, hi) if r["deadline_misses"] == 0 else (lo, mid)
    best = max((r["hands"] for r in rows if r["deadline_misses"] == 0), default=0)
    return {
        "rate_hz": rate_hz,
        "seconds": seconds,
        "largest_clean_hands": best,
        "rows": sorted(rows, key=lambda r: r["hands"]),
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "stack_hands": cfg.stabilizer.stack_hands,
    }

"""The lab's benchmarks, ``grasp-stabilizer bench ...`` (added to the product's command line by
:func:`grasp_stabilizer.lab.cli.register`): each prints its figures, and writes them to ``--json``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from grasp_stabilizer.apps.cli.base import _Typer, console
from grasp_stabilizer.apps.cli.common import (
    TASKS_HELP,
    ConfigOpt,
    HandOpt,
    SetOpt,
    _check_task,
    _config,
    _emit,
    _needs,
    _progress,
    _tasks,
    _train_progress,
)

bench_app = _Typer(help="Benchmarks that print figures.", no_args_is_help=True)


@bench_app.command("optimizer")
def bench_optimizer_cmd(
    config: Optional[Path] = ConfigOpt,
    set_: list[str] = SetOpt,
    steps: int = typer.Option(2000, help="Timed steps."),
    hands: int = typer.Option(
        1, min=1, help="Hands stepped together each tick (as one optimizer serving them); per_hand_ms is the tick over this."
    ),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Write the figures here."),
    device: Optional[str] = typer.Option(
        None,
        help="A torch device ('cuda', 'cuda:1', 'cpu'): the hands searched together on it (N = 1, 16, 256, "
        "or --hands), per hand, beside the CPU's fused kernel in the same run.",
    ),
    controllers: str = typer.Option(
        "stabilizer,adaptive", help="Controllers whose whole step (hooks included) is timed in the same run; empty: none."
    ),
) -> None:
    """The stabilizer step at the paper's settings on one CPU thread, many times, beside its FLOP
    limit and eager PyTorch (the CPU model is in the output)."""
    _needs("ml")
    from grasp_stabilizer.lab.bench.optimizer import bench_optimizer, bench_optimizer_device

    cfg = _config(config, set_)
    if device:
        import torch

        if device.startswith("cuda") and not torch.cuda.is_available():
            console.print(f"[red]--device {device}: torch sees no CUDA device here[/red]")
            raise typer.Exit(2)
        counts = (hands,) if hands > 1 else (1, 16, 256)
        _emit(bench_optimizer_device(cfg, device, hands=counts), json_path)
        return
    names = tuple(c for c in controllers.split(",") if c)
    out = bench_optimizer(cfg, steps=steps, hands=hands, controllers=names)
    _emit(out, json_path)


@bench_app.command("scaling")
def bench_scaling_cmd(
    config: Optional[Path] = ConfigOpt,
    set_: list[str] = SetOpt,
    json_path: Optional[Path] = typer.Option(None, "--json", help="Write the figures here."),
    plot: Optional[Path] = typer.Option(Path("docs/img/bench-scaling.png"), help="Write the plot here (empty: none)."),
    seconds: float = typer.Option(1.5, help="Timing per point, s."),
) -> None:
    """The step against hands (1, 4, 16, 64), horizon T (5, 10, 20, 40) and hidden width (100, 200,
    400), one at a time, on one thread, each beside its FLOP limit."""
    _needs("ml", "viz")
    from grasp_stabilizer.lab.bench.common import write_json
    from grasp_stabilizer.lab.bench.scaling import bench_scaling, plot_scaling

    out = bench_scaling(_config(config, set_), target_s=seconds, log=lambda m: console.print(m))
    write_json(json_path, out)
    if plot is not None and str(plot):
        console.print(f"plot: {plot_scaling(out, plot)}")


@bench_app.command("replay")
def bench_replay_cmd(
    config: Optional[Path] = ConfigOpt,
    set_: list[str] = SetOpt,
    hands: str = typer.Option("4,8,16,32,64", help="Numbers of hands to try (then searched up from the largest clean one)."),
    seconds: float = typer.Option(60.0, help="Real-time seconds per number of hands."),
    rate: float = typer.Option(20.0, help="Control rate, Hz."),
    search: bool = typer.Option(True, help="Search for the largest number of hands with no deadline miss."),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Write the figures here."),
) -> None:
    """One optimizer serving N hands in real time with no physics: recorded hand states replayed
    for every hand at the control rate; the largest N with no deadline miss, per-hand latencies.
    The optimizer runs at the defaults with the --set settings (e.g. optimizer.stats_every_steps=20)."""
    _needs("ml")
    from grasp_stabilizer.lab.bench.replay import bench_replay

    out = bench_replay(
        _config(config, set_),
        hands=tuple(int(x) for x in hands.split(",") if x),
        seconds=seconds,
        rate_hz=rate,
        search=search,
        log=lambda m: console.print(m),
        overrides=tuple(set_),
    )
    _emit(out, json_path)


@bench_app.command("loop")
def bench_loop_cmd(
    config: Optional[Path] = ConfigOpt,
    set_: list[str] = SetOpt,
    rates: str = typer.Option("5,20,50,100", help="Control rates to try, Hz."),
    seconds: float = typer.Option(30.0, help="Seconds at each rate."),
    monitor: bool = typer.Option(False, "--monitor", help="With every service recording to Rerun (.rrd files)."),
    hands: int = typer.Option(
        1, min=1, help="Simulated hands at once (a sim_hand and a hand_io each) through one optimizer; figures per hand."
    ),
    pin: bool = typer.Option(
        False,
        "--pin",
        help="The simulated hands on the last CPU core, the system under test on the others (taskset): the simulators stand in for hardware that runs on its own.",
    ),
    realtime: int = typer.Option(
        0,
        "--realtime",
        min=0,
        max=98,
        metavar="PRIO",
        help="The control path (hand-IO, optimizer, router) at SCHED_FIFO priority PRIO (control.realtime_priority; needs CAP_SYS_NICE); 0: normal scheduling.",
    ),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Write the figures here."),
) -> None:
    """The closed loop over Zenoh in real time at rising control rates: latency and deadline misses."""
    _needs("ml", "sim")
    from grasp_stabilizer.lab.bench.loop import bench_loop

    if realtime:
        set_ = [*set_, f"control.realtime_priority={realtime}"]
    out = bench_loop(
        _config(config, set_),
        tuple(float(r) for r in rates.split(",")),
        seconds,
        log=lambda m: console.print(m),
        monitor=monitor,
        hands=hands,
        pin=pin,
    )
    _emit(out, json_path)


@bench_app.command("trial")
def bench_trial_cmd(
    config: Optional[Path] = ConfigOpt,
    hand: Optional[str] = HandOpt,
    set_: list[str] = SetOpt,
    seconds: float = typer.Option(60.0, help="Simulated seconds of the task."),
    task: str = typer.Option(_tasks.default(), help="The task: " + TASKS_HELP + "."),
    runs: int = typer.Option(1, min=1, help="Trials on the same running system (the wall time reported is their median)."),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Write the figures here."),
) -> None:
    """One lockstep trial over the services (sim_hand, hand_io, optimizer): its wall time and real-time factor."""
    _needs("ml", "sim")
    from grasp_stabilizer.lab.bench.loop import bench_trial

    _check_task(task)
    out = bench_trial(_config(config, set_, hand), seconds, task, runs=runs, log=lambda m: console.print(m))
    _emit(out, json_path)


@bench_app.command("sim")
def bench_sim_cmd(
    config: Optional[Path] = ConfigOpt,
    hand: Optional[str] = HandOpt,
    set_: list[str] = SetOpt,
    seconds: float = typer.Option(60.0, help="Simulated seconds of each run."),
    task: list[str] = typer.Option([_tasks.default()], help="The task: " + TASKS_HELP + " (repeatable)."),
    runs: int = typer.Option(5, min=1, help="Runs per task (the figures are their medians)."),
    seed: int = typer.Option(0, help="The simulation's seed (the same in every run)."),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Write the figures here."),
) -> None:
    """The simulated hand alone on one core: real-time factor over wall and CPU time, and the VM's steal time."""
    _needs("sim")
    from grasp_stabilizer.lab.bench.sim import bench_sim

    for t in task:
        _check_task(t)
    out = bench_sim(_config(config, set_, hand), seconds, tuple(task), runs, seed, log=lambda m: console.print(m))
    _emit(out, json_path)


@bench_app.command("joined")
def bench_joined_cmd(
    config: Optional[Path] = ConfigOpt,
    set_: list[str] = SetOpt,
    seconds: float = typer.Option(10.0, help="Seconds of stabilized control."),
) -> None:
    """Join a running system (the bus settings in --config/--set) and measure its loop: latency
    and deadline misses as hand_io sees them, one JSON line."""
    _needs("ml", "sim")
    from grasp_stabilizer.apps.system import SystemClient
    from grasp_stabilizer.lab.bench.system import measure_stabilized

    cfg = _config(config, set_)
    client = SystemClient(cfg)
    try:
        client.wait_up(("sim_hand", "hand_io", "optimizer"), timeout_s=60.0)
        client.wait_model_any(timeout_s=60.0)
        row = measure_stabilized(client, round(seconds * cfg.control.rate_hz), timeout_s=seconds * 3 + 30)
    finally:
        client.close()
    typer.echo(json.dumps({"rate_hz": cfg.control.rate_hz, **row}))


@bench_app.command("soak")
def bench_soak_cmd(
    config: Optional[Path] = ConfigOpt,
    set_: list[str] = SetOpt,
    minutes: float = typer.Option(10.0, help="How long to run."),
    rate: float = typer.Option(50.0, help="Control rate, Hz."),
    sample: float = typer.Option(30.0, help="Seconds between samples."),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Write the figures here."),
) -> None:
    """The closed loop in real time for minutes: deadline misses, memory of every service, queues."""
    _needs("ml", "sim")
    from grasp_stabilizer.lab.bench.common import write_json
    from grasp_stabilizer.lab.bench.soak import bench_soak

    out = bench_soak(_config(config, set_), minutes, rate, sample, log=lambda m: console.print(m))
    write_json(json_path, out)
    typer.echo(json.dumps({k: v for k, v in out.items() if k != "samples"}, indent=2))


@bench_app.command("train")
def bench_train_cmd(
    config: Optional[Path] = ConfigOpt,
    set_: list[str] = SetOpt,
    json_path: Optional[Path] = typer.Option(None, "--json", help="Write the figures here."),
) -> None:
    """Training at the paper's settings (900 samples, batch 10, 300 epochs) on synthetic search data."""
    _needs("ml")
    from grasp_stabilizer.lab.bench.train import bench_train

    cfg = _config(config, set_)
    with _progress() as progress:
        task = progress.add_task("train", total=cfg.train.epochs)
        out = bench_train(cfg, progress=_train_progress(progress, task))
    _emit(out, json_path)

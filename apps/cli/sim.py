"""The simulated hand on its own: ``sim run`` and ``sim sweep`` (the feedforward grasp, lockstep
clock) and ``plot-recording`` (a still picture of a recording)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import typer

from grasp_stabilizer.apps.cli.base import app, sim_app
from grasp_stabilizer.apps.cli.common import (
    TASKS_HELP,
    AmplitudeJitterOpt,
    BoutsOpt,
    ConfigOpt,
    FrictionOpt,
    HandleLengthOpt,
    HandleRadiusOpt,
    HandOpt,
    SetOpt,
    SpeedOpt,
    TempoJitterOpt,
    ToolMassOpt,
    ToolOpt,
    _check_task,
    _config,
    _emit,
    _motion,
    _needs,
    _tasks,
    _tool_pairs,
    _write_json,
)


@sim_app.command("run")
def sim_run(
    task: str = typer.Option(_tasks.default(), help="The task: " + TASKS_HELP + "."),
    seconds: float = typer.Option(60.0, help="Length of the task, simulated seconds."),
    seed: int = typer.Option(0, help="Seed of noise and motion jitter."),
    tool_mass: Optional[float] = ToolMassOpt,
    handle_radius: Optional[float] = HandleRadiusOpt,
    handle_length: Optional[float] = HandleLengthOpt,
    friction: Optional[float] = FrictionOpt,
    speed: Optional[float] = SpeedOpt,
    bouts: Optional[str] = BoutsOpt,
    tempo_jitter: Optional[float] = TempoJitterOpt,
    amplitude_jitter: Optional[float] = AmplitudeJitterOpt,
    tool: list[str] = ToolOpt,
    u_mm: Optional[float] = typer.Option(
        None, "--u-mm", help="Hold l_target_0 + this (mm) on every muscle instead of the feedforward grasp."
    ),
    config: Optional[Path] = ConfigOpt,
    hand: Optional[str] = HandOpt,
    set_: list[str] = SetOpt,
    json_path: Optional[Path] = typer.Option(None, "--json", help="Write the figures here."),
) -> None:
    """Run a task with the feedforward grasp only (lockstep clock) and print its figures."""
    _needs("sim")
    from grasp_stabilizer.apps.sim_run import run_feedforward

    cfg = _config(config, set_, hand)
    _check_task(task)
    u = None if u_mm is None else np.full(cfg.hand.n_muscles, u_mm / 10.0)
    out = run_feedforward(
        cfg,
        task,
        seconds,
        seed,
        u,
        mass_kg=tool_mass,
        handle_radius_m=handle_radius,
        handle_length_m=handle_length,
        friction=friction,
        speed=speed,
        **_motion(bouts, tempo_jitter, amplitude_jitter),
        **_tool_pairs(tool),
    )  # type: ignore[arg-type]  (a bad tool: 2, a diverged simulation: 3, by expected_failures)
    _emit(out, json_path)


@sim_app.command("sweep")
def sim_sweep(
    task: str = typer.Option(_tasks.default(), help="The task: " + TASKS_HELP + "."),
    seeds: int = typer.Option(5, help="Seeds 0..N-1."),
    seconds: float = typer.Option(60.0, help="Length of each run, simulated seconds."),
    config: Optional[Path] = ConfigOpt,
    hand: Optional[str] = HandOpt,
    set_: list[str] = SetOpt,
    json_path: Optional[Path] = typer.Option(None, "--json", help="Write every run's figures here."),
) -> None:
    """The feedforward grasp over several seeds: a table of slide, turn, release and L_eval."""
    _needs("sim")
    from grasp_stabilizer.apps.sim_run import run_feedforward

    cfg = _config(config, set_, hand)
    _check_task(task)
    runs = []
    typer.echo("seed  slide_mm  rot_deg  released_at_s  L_eval@0s  @30s   @60s   rtf")
    for seed in range(seeds):
        r = run_feedforward(cfg, task, seconds, seed)  # type: ignore[arg-type]
        runs.append(r)
        rel = "-" if r["released_at_s"] is None else f"{r['released_at_s']:.1f}"
        typer.echo(
            f"{seed:4d}  {r['tool_slide_mm']:8.1f}  {r['tool_rot_deg']:7.1f}  {rel:>13}  {r['l_eval_ma_0s']:9.3f}  "
            f"{r['l_eval_ma_30s']:5.2f}  {r['l_eval_ma_60s']:5.2f}  {r['rtf']:5.1f}"
        )
    _write_json(json_path, {"task": task, "runs": runs})


@app.command("plot-recording")
def plot_recording_cmd(
    recording: Path = typer.Argument(..., help="A .rrd recording (e.g. runs/demo-<time>/demo.rrd)."),
    png: Path = typer.Option(Path("runs/recording.png"), "--png", help="Where to write the picture."),
    last_steps: int = typer.Option(301, help="How many of the last control steps to show."),
) -> None:
    """A still picture of a recording (3D scene and time series) for where the viewer cannot run."""
    _needs("viz")
    from grasp_stabilizer.apps.plots import plot_recording

    typer.echo(plot_recording(recording, png, last_steps))

"""Hand work: ``collect`` (a random search), ``train`` (a model), ``stabilize`` (the hand, for
seconds) on a running system, and ``pipeline`` (the story in one process)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from grasp_stabilizer.apps.cli.base import CliError, app, console
from grasp_stabilizer.apps.cli.common import (
    TASKS_HELP,
    ConfigOpt,
    HandOpt,
    SetOpt,
    _client,
    _config,
    _needs,
    _progress,
    _tasks,
    _train_progress,
)
from grasp_stabilizer.shared.contracts.config import Config
from grasp_stabilizer.shared.model.evaluation import mark_key, marks_within, tension_figures_n, trial_steps


def _run_pipeline(
    cfg: Config, seconds: float, seed: int, json_path: Optional[Path], plant: str = "mujoco", task_name: str = ""
) -> None:
    from grasp_stabilizer.apps.pipeline import SYNTHETIC_TASKS, mujoco_plant, run_pipeline, synthetic_plant

    if plant not in ("mujoco", "synthetic"):
        raise CliError(f"--plant must be mujoco or synthetic, got {plant!r}")
    task_name = task_name or _tasks.default()
    if plant == "synthetic" and task_name not in SYNTHETIC_TASKS:
        raise CliError(f"the synthetic plant does only {', '.join(SYNTHETIC_TASKS)}; got {task_name!r}")
    factory = mujoco_plant(cfg, task_name) if plant == "mujoco" else synthetic_plant(cfg)
    console.print(f"config: {cfg.model_dump_json()}")
    console.print(f"plant: {plant}, task: {task_name}")
    with _progress() as progress:
        task = progress.add_task("train", total=cfg.train.epochs)
        out = run_pipeline(
            cfg,
            plant_factory=factory,
            eval_seconds=seconds,
            seed=seed,
            log=progress.console.print,
            train_progress=_train_progress(progress, task),
        )
    if json_path:
        keep = {k: v for k, v in out.items() if k not in ("trials", "model")}
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(keep, indent=2) + "\n")
        console.print(f"wrote {json_path}")


@app.command()
def collect(
    steps: int = typer.Option(900, help="Steps to record."),
    mode: str = typer.Option("variable", help="variable or constant."),
    seed: int = typer.Option(0),
    dataset: str = typer.Option("", "--dataset", help="Dataset id (default: assigned)."),
    resume: bool = typer.Option(
        False, "--resume", help="Go on with the unfinished recording --dataset until it holds --steps rows."
    ),
    during_task: bool = typer.Option(
        False,
        "--during-task",
        help="The tool is in use while it records (start the motion first): the narrower search range search.task_u_min..task_u_max, and the recording ends when the grip is lost (re-grasp, then record another).",
    ),
    config: Optional[Path] = ConfigOpt,
    set_: list[str] = SetOpt,
) -> None:
    """Ask a running system to record a random search; prints the dataset id."""
    if resume and not dataset:
        raise CliError("--resume needs --dataset (the recording to go on with)")
    with _client(config, set_) as client, _progress() as progress:
        task = progress.add_task("search", total=steps)
        ds = client.collect(
            steps,
            mode=mode,
            seed=seed,
            dataset_id=dataset,
            resume=resume,
            during_task=during_task,
            on_progress=lambda p: progress.update(task, completed=p.done),
        )
    typer.echo(ds)


@app.command()
def train(
    datasets: list[str] = typer.Argument(..., help="Dataset ids."),
    epochs: Optional[int] = typer.Option(None),
    config: Optional[Path] = ConfigOpt,
    set_: list[str] = SetOpt,
) -> None:
    """Ask a running system to train on datasets; prints the model version."""
    with _client(config, set_) as client, _progress() as progress:
        task = progress.add_task("train", total=epochs or client.cfg.train.epochs)
        version = client.train(
            datasets, epochs=epochs, on_progress=lambda p: progress.update(task, completed=p.done, total=p.total)
        )
    typer.echo(version)


@app.command()
def stabilize(
    seconds: float = typer.Option(60.0, help="How long to stabilize, s."),
    seed: int = typer.Option(0, help="Seed of the simulated trial (simulator only)."),
    algorithm: Optional[str] = typer.Option(
        None, "--algorithm", help="The controller to run (adaptive, stabilizer, ...; default: the optimizer's current one)."
    ),
    model: Optional[str] = typer.Option(
        None, "--model", help="The model version to run over (default: the optimizer's current one)."
    ),
    pre_roll: float = typer.Option(
        3.0, "--pre-roll", help="Simulator: control runs this long from the grasp before the task motion starts."
    ),
    config: Optional[Path] = ConfigOpt,
    set_: list[str] = SetOpt,
) -> None:
    """Stabilize the hand for SECONDS and print the figures.

    With a simulator on the bus: a re-grasp, the task motion, ground truth. On a real hand (no
    simulator): s_keep is captured from the grasp as it is, the optimizer takes over, and the
    figures come from the hand state alone - start the tool use yourself once it prints 'stabilizing'.
    """
    with _client(config, set_) as client:
        rate = client.cfg.control.rate_hz
        steps = trial_steps(seconds, rate)
        if algorithm is not None or model is not None:
            client.configure_optimizer(algorithm=algorithm, model_version=model)
        if client.has_simulator():
            tr = client.trial(steps, "optimizer", seed=seed, pre_roll_steps=round(pre_roll * rate))
            extra = {"hand": "simulated", **{k: tr.truth[k] for k in ("tool_slide_mm", "tool_rot_deg", "released_at_s")}}
        else:
            console.print(f"no simulator on the bus: stabilizing the hand as it is for {seconds:g} s (capturing s_keep first)")
            tr = client.hand_trial(steps)
            mean_n, peak_n = tension_figures_n(tr.tension_n)
            extra = {
                "hand": "real",
                "mean_tension_n": mean_n,
                "peak_tension_n": peak_n,
                "steps": len(tr.steps),
                "counters": {k: v for k, v in tr.counters.items() if v},
            }
        marks = {mark_key(m): tr.l_eval_ma_at(m, rate) for m in marks_within(seconds)}
        out = {"hand": extra.pop("hand"), **marks, **extra, "model_versions": sorted(tr.model_versions)}
    typer.echo(json.dumps(out, indent=2))


@app.command()
def pipeline(
    config: Optional[Path] = ConfigOpt,
    hand: Optional[str] = HandOpt,
    set_: list[str] = SetOpt,
    seconds: float = typer.Option(60.0, help="Length of each tool-use trial, s."),
    seed: int = typer.Option(0),
    plant: str = typer.Option("mujoco", help="mujoco (the simulated hand) or synthetic (the quick stand-in)."),
    task: str = typer.Option(_tasks.default(), help="The task: " + TASKS_HELP + " (MuJoCo only)."),
    json_path: Optional[Path] = typer.Option(None, "--json"),
) -> None:
    """The in-process pipeline (search -> train -> trials with and without the stabilizer)."""
    _needs("ml", "sim")
    _run_pipeline(_config(config, set_, hand), seconds, seed, json_path, plant, task)

"""The ``grasp-stabilizer`` command line: ``demo`` (the main job over the services), ``up`` and
``run`` (start services), ``collect``, ``train``, ``stabilize`` (drive a running system),
``pipeline`` (the story in one process), ``sim``, ``experiment``, ``report``, ``plot-recording``,
``bench ...`` and ``config``.

It works from the robot install (``pip install .``: no torch, mujoco or rerun); a command that
needs an extra says which one to install instead of failing on an import.
"""

from __future__ import annotations

import functools
import json
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

import numpy as np
import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from grasp_stabilizer.services.sim_hand import tasks as _tasks
from grasp_stabilizer.shared.contracts import controllers as _controllers
from grasp_stabilizer.shared.contracts.config import Config, ConfigError, load_config, with_overrides
from grasp_stabilizer.shared.model.evaluation import mark_key, marks_within, tension_figures_n, trial_steps
from grasp_stabilizer.shared.runtime.bus import BusError

#: the tasks this install ships, for the help texts (a plug-in's tasks are known once its config is read)
TASKS_HELP = ", ".join(_tasks.names()) + ", or a plug-in's"

console = Console(stderr=True, soft_wrap=True)  # an error line is one line, even in a log


class CliError(Exception):
    """A failure the user can act on, raised by a command: one red line and exit ``code``
    (2: the input was refused; 1: the system did not answer or a needed part is missing)."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


def expected_failures(fn: Callable[..., Any]) -> Callable[..., Any]:
    """The CLI's one error handler, on every command: an expected failure (:class:`CliError`,
    bad config or tool, a router that is not there, refused credentials, no reply, an unreadable
    dataset or model) is one red line and a non-zero exit; anything else is a fault of the
    software and keeps its traceback (what a bug report needs)."""

    @functools.wraps(fn)
    def run(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except Exception as err:  # noqa: BLE001 - sorted below: expected, or re-raised with its traceback
            code = _one_line(err)
            if code is None:
                raise
            raise typer.Exit(code) from None

    return run


def _one_line(err: BaseException) -> int | None:
    """Print an expected failure as one red line and return its exit code; None for a fault."""
    code = _expected_failure(err)
    if code is not None:
        from rich.markup import escape

        console.print(f"[red]error:[/red] {escape(str(err))}")
    return code


class _Typer(typer.Typer):
    """A Typer whose every command runs under :func:`expected_failures`."""

    def command(self, *args: Any, **kwargs: Any) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
        register = super().command(*args, **kwargs)

        def deco(fn: Callable[..., Any]) -> Callable[..., Any]:
            register(expected_failures(fn))
            return fn

        return deco


app = _Typer(help="Stable tool use for flexible tendon-driven hands (Kawaharazuka et al., ICRA 2020).", no_args_is_help=True)
bench_app = _Typer(help="Benchmarks that print figures.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")
sim_app = _Typer(help="The simulated (MuJoCo) hand.", no_args_is_help=True)
app.add_typer(sim_app, name="sim")

ConfigOpt = typer.Option(None, "--config", "-c", help="JSON config file; defaults are the paper's parameters.")
HandOpt = typer.Option(
    None,
    "--hand",
    help="The simulated hand: flexible (the project's, default) or myohand (MyoSuite's MyoHand); sets its preset (docs/hands.md).",
)
# tool overrides, the same for `sim run` and `experiment` (ToolParams fields, SI)
ToolMassOpt = typer.Option(None, "--tool-mass", help="Tool mass, kg.")
HandleRadiusOpt = typer.Option(None, "--handle-radius", help="Handle radius, m.")
HandleLengthOpt = typer.Option(None, "--handle-length", help="Handle length, m.")
FrictionOpt = typer.Option(None, "--friction", help="Friction of the task contact (plate or floor).")
SpeedOpt = typer.Option(None, "--speed", help="Speed of the task motion, x default.")
ToolOpt = typer.Option(
    [],
    "--tool",
    help="A tool parameter NAME=VALUE, the task's own included (a plug-in task's, e.g. plate_gap_m=0.02; repeatable).",
)
BoutsOpt = typer.Option(
    None,
    "--bouts",
    help="Work in bouts: WORK,REST seconds (e.g. 10,10), each drawn +-20 % from the seed (default: continuous work).",
)
TempoJitterOpt = typer.Option(None, "--tempo-jitter", help="Relative jitter of each motion cycle's period (default 0.05).")
AmplitudeJitterOpt = typer.Option(
    None, "--amplitude-jitter", help="Relative jitter of each motion cycle's amplitude (default 0.15)."
)


def _motion(bouts: Optional[str], tempo_jitter: Optional[float], amplitude_jitter: Optional[float]) -> dict[str, Optional[float]]:
    """The motion options as tool overrides (refused with one clear line)."""
    out: dict[str, Optional[float]] = {"tempo_jitter": tempo_jitter, "amplitude_jitter": amplitude_jitter}
    if bouts:
        try:
            work, rest = (float(x) for x in bouts.split(","))
        except ValueError:
            raise CliError(f"--bouts takes WORK,REST seconds, e.g. 10,10; got {bouts!r}") from None
        out.update(bout_work_s=work, bout_rest_s=rest)
    return out


SetOpt = typer.Option([], "--set", "-s", help="Override, e.g. --set stabilizer.c_epoch=5 (repeatable).")


#: What each extra brings, by the module a command imports from it.
EXTRAS = {"ml": ("torch", "safetensors", "pyarrow"), "sim": ("mujoco",), "viz": ("rerun", "matplotlib")}
#: The extras each service needs to run.
SERVICE_EXTRAS = {"sim_hand": ("sim",), "hand_io": (), "search_collector": ("ml",), "trainer": ("ml",), "optimizer": ("ml",)}


def _needs(*extras: str) -> None:
    """Exit with one line naming the extra to install if a module of ``extras`` is missing."""
    import importlib.util

    missing = [e for e in extras if any(importlib.util.find_spec(m) is None for m in EXTRAS[e])]
    if missing:
        spec = ",".join(missing)
        raise CliError(
            f"this command needs the {spec} extra{'s' if len(missing) > 1 else ''} "
            f"({', '.join(m for e in missing for m in EXTRAS[e])}): pip install 'grasp-stabilizer[{spec}]'",
            code=1,
        )


def _config(path: Optional[Path], sets: list[str], hand: Optional[str] = None) -> Config:
    """The config of the file and ``--set``s (a ConfigError is one line: expected_failures). The
    simulated hand (``--hand``, else ``sim_hand.hand``) brings its preset (its sizes, from its
    ``hands.NAME`` settings): over the file, under the ``--set``s."""
    import importlib.util

    from grasp_stabilizer.services.sim_hand import hands

    cfg = load_config(path, sets)
    name = hand or cfg.sim_hand.hand
    if name not in hands.HANDS:
        raise CliError(f"unknown hand {name!r}; choose one of {', '.join(hands.names())}")
    missing = [m for m in hands.get(name).needs if importlib.util.find_spec(m) is None]
    if missing:
        raise CliError(f"the hand {name} needs {', '.join(missing)}: pip install 'grasp-stabilizer[sim]'", code=1)
    try:
        preset = [f"{k}={json.dumps(v)}" for k, v in hands.preset(name, cfg.hands).items()]
    except ValueError as err:  # the hand's own settings (hands.NAME) are refused, each field named
        from pydantic import ValidationError

        why = (
            "; ".join(f"hands.{name}.{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in err.errors())
            if isinstance(err, ValidationError)
            else f"hands.{name}: {err}"
        )
        raise CliError(f"invalid configuration: {why}") from None
    return load_config(path, [*preset, *sets])


class _LineProgress:
    """Progress for a log that is not a terminal: one plain line when a job ends (no live bars,
    which a log file would get all at the end, cut to its width)."""

    def __init__(self) -> None:
        self.console = console
        self._tasks: dict[int, dict[str, Any]] = {}

    def __enter__(self) -> "_LineProgress":
        return self

    def __exit__(self, *exc: object) -> None:
        pass

    def add_task(self, description: str, total: float | None = None) -> int:
        k = len(self._tasks)
        self._tasks[k] = {"description": description, "total": total, "completed": 0, "t0": time.monotonic(), "done": False}
        return k

    def update(
        self, task: int, completed: float | None = None, total: float | None = None, description: str | None = None
    ) -> None:
        t = self._tasks[task]
        t.update({k: v for k, v in (("completed", completed), ("total", total), ("description", description)) if v is not None})
        if not t["done"] and t["total"] and t["completed"] >= t["total"]:
            t["done"] = True
            console.print(f"{t['description']}: {t['completed']:g}/{t['total']:g} in {time.monotonic() - t['t0']:.1f} s")


def _progress() -> Any:
    """A progress display on stderr, so that stdout stays clean for JSON: live bars on a terminal,
    one line per finished job in a log."""
    if not console.is_terminal:
        return _LineProgress()
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
    )


def _train_progress(progress: Progress, task: Any):  # type: ignore[no-untyped-def]
    def cb(epoch: int, epochs: int, tr: float, te: float) -> None:
        progress.update(task, completed=epoch, total=epochs, description=f"train  loss {tr:.4f} / test {te:.4f}")

    return cb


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
def demo(
    config: Optional[Path] = ConfigOpt,
    hand: Optional[str] = HandOpt,
    set_: list[str] = SetOpt,
    seed: int = typer.Option(0, help="Seed of search, training and trials."),
    seconds: float = typer.Option(60.0, help="Length of each hammering trial, s."),
    topology: str = typer.Option(
        "peer", help="peer (every service a peer on loopback) or router (a router process, services as clients)."
    ),
    record: Optional[Path] = typer.Option(
        None, "--record", help="Write the run's Rerun recording here (default: runs/demo-<time>/demo.rrd)."
    ),
    viewer: Optional[str] = typer.Option(
        None, "--viewer", help="Also stream live to a Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy."
    ),
    no_record: bool = typer.Option(False, "--no-record", help="Record nothing."),
    json_path: Optional[Path] = typer.Option(Path("runs/demo.json"), "--json", help="Where to write the figures."),
    pre_roll: float = typer.Option(
        3.0, "--pre-roll", help="Control runs this many seconds from the grasp before the hammering starts."
    ),
) -> None:
    """The main job, over Zenoh: every service its own process on loopback (lockstep clock, MuJoCo
    hand): search 3 simulated minutes -> train -> search during the hammering -> train again ->
    hammer 60 s with feedforward only, the paper's stabilizer, the adaptive one and the anticipatory one (the arm's plan as input)."""
    _needs("ml", "sim")
    from grasp_stabilizer.apps.system import run_demo

    cfg = _config(config, set_, hand)
    if "data_dir" not in cfg.model_fields_set:  # a fresh folder per demo, unless one was asked for
        cfg = with_overrides(cfg, {"data_dir": f"runs/demo-{time.strftime('%Y%m%d-%H%M%S')}"})
    data_dir = Path(cfg.data_dir)
    with _progress() as progress:
        tasks: dict[str, Any] = {}

        def on_progress(kind: str, p: Any) -> None:
            key = (kind, p.job)
            if key not in tasks:
                tasks[key] = progress.add_task(f"{kind} {p.job}", total=p.total)
            desc = f"{kind} {p.job}" + (f"  loss {p.train_loss:.4f} / test {p.test_loss:.4f}" if p.test_loss is not None else "")
            progress.update(tasks[key], completed=p.done, total=p.total, description=desc)

        rec_path = None if no_record else (record or data_dir / "demo.rrd")
        out = run_demo(
            cfg,
            seed=seed,
            trial_seconds=seconds,
            log=progress.console.print,
            on_progress=on_progress,
            log_dir=data_dir / "logs",
            topology=topology,
            record=rec_path,
            viewer=viewer,
            pre_roll_s=pre_roll,
        )
    if json_path:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(out, indent=2) + "\n")
        console.print(f"wrote {json_path}; service logs in {data_dir / 'logs'}")


@app.command()
def up(
    config: Optional[Path] = ConfigOpt,
    hand: Optional[str] = HandOpt,
    set_: list[str] = SetOpt,
    topology: str = typer.Option("router", help="router (a router process at --router, services as clients) or peer."),
    router: str = typer.Option(
        "tcp/127.0.0.1:7447",
        help='The router\'s endpoint; other commands join with --set bus.mode="client" --set \'bus.connect=["..."]\'.',
    ),
    only: Optional[str] = typer.Option(None, help="Comma-separated services to start (default: all)."),
    hands: int = typer.Option(
        1,
        min=1,
        help="Simulated hands: a sim_hand and a hand_io per hand (hand ids numbered from bus.hand_id: hand0, hand1, ...), one optimizer serving them all.",
    ),
) -> None:
    """Start every service as its own process with one shared config; Ctrl-C stops them all."""
    _needs(*sorted({e for n in (only.split(",") if only else SERVICE_EXTRAS) for e in SERVICE_EXTRAS.get(n, ())}))
    import signal as _signal
    import threading

    from grasp_stabilizer.apps.system import hand_clients, hand_ids, launch
    from grasp_stabilizer.shared.contracts.keys import SERVICES

    cfg = _config(config, set_, hand)
    names = tuple(only.split(",")) if only else SERVICES
    ids = hand_ids(cfg.bus.hand_id, hands)
    stop = threading.Event()
    _signal.signal(_signal.SIGINT, lambda *_: stop.set())
    _signal.signal(_signal.SIGTERM, lambda *_: stop.set())
    with launch(
        cfg,
        services=names,
        topology=topology,
        log_dir=Path(cfg.data_dir) / "logs",
        router_endpoint=router,
        hands=ids if hands > 1 else (),
    ) as sysp:
        clients = hand_clients(sysp, ids, names)
        try:
            console.print(
                f"up: {', '.join(names)} ({topology})"
                + (f" for hands {', '.join(ids)}" if hands > 1 else "")
                + f"; client endpoints {sysp.client_overrides}"
            )
            stop.wait()
            console.print("up: stopping")
        finally:
            for c in clients.values():
                c.close()
    if sysp.killed:
        console.print(f"[red]up: {', '.join(sysp.killed)} did not stop on SIGINT and were killed[/red]")
    if cfg.monitor.sink == "file" and cfg.monitor.path:
        from grasp_stabilizer.shared.monitor import merge_parts

        console.print(f"up: recording {merge_parts(cfg.monitor.path)}")
    console.print("up: stopped")


@app.command("run")
def run_one(
    service: str = typer.Argument(..., help="sim_hand, hand_io, search_collector, trainer or optimizer."),
    config: Optional[Path] = ConfigOpt,
    set_: list[str] = SetOpt,
) -> None:
    """Run one service in this process (as ``python -m grasp_stabilizer.services.<service>``)."""
    _needs(*SERVICE_EXTRAS.get(service, ()))
    import importlib

    from grasp_stabilizer.shared.contracts.keys import SERVICES

    if service not in SERVICES:
        raise CliError(f"unknown service {service!r}; one of {', '.join(SERVICES)}")
    args: list[str] = (["--config", str(config)] if config else []) + [a for s in set_ for a in ("--set", s)]
    importlib.import_module(f"grasp_stabilizer.services.{service}.node").main(args)


@app.command("monitor-relay")
def monitor_relay(
    config: Optional[Path] = ConfigOpt,
    set_: list[str] = SetOpt,
) -> None:
    """Log the hand state seen on the bus into the Rerun recording (for a robot whose hand_io runs without rerun)."""
    _needs("viz")
    from grasp_stabilizer.apps.monitor_relay import main as relay_main

    relay_main((["--config", str(config)] if config else []) + [a for s in set_ for a in ("--set", s)])


@app.command("deploy-test", context_settings={"allow_extra_args": True, "ignore_unknown_options": True, "help_option_names": []})
def deploy_test(ctx: typer.Context) -> None:
    """Build the images and drive the compose deployment on a Docker engine, stage by stage (make deploy-test; --help for its options)."""
    from grasp_stabilizer.apps.chaos import main as chaos_main  # deploy-test's options, and --chaos MINUTES

    raise typer.Exit(chaos_main(list(ctx.args)))


@contextmanager
def _client(config: Optional[Path], set_: list[str]) -> Iterator[Any]:
    """A client of the running system for one command, closed after it (a bus error or a
    time-out is one red line and exit 1: expected_failures)."""
    from grasp_stabilizer.apps.system import SystemClient

    client = SystemClient(_config(config, set_))
    try:
        yield client
    finally:
        client.close()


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


def _check_task(task: str) -> None:
    from grasp_stabilizer.services.sim_hand import tasks

    if task not in tasks.TASKS:
        raise CliError(f"unknown task {task!r}; choose one of {', '.join(tasks.names())}")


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
    from grasp_stabilizer.lab.bench import write_json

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
    write_json(json_path, {"task": task, "runs": runs})


@app.command("experiment")
def experiment_cmd(
    name: str = typer.Argument(
        ...,
        help="A task (" + TASKS_HELP + "), frontier TASK (the firm curve and T_min), heldout (tool variants drawn on "
        "held-out seeds, each with its firm curve), training, "
        "or all (every task, the tool variants, the firm curves, the training curves).",
    ),
    target: Optional[str] = typer.Argument(None, help="For frontier: the task whose firm curve to measure."),
    draws: Optional[int] = typer.Option(
        None, "--draws", help="heldout: tool variants drawn per task (default 12), on held-out seeds (docs/method.md)."
    ),
    tasks: Optional[str] = typer.Option(None, "--tasks", help="heldout: comma-separated tasks to draw (default hammer,broom)."),
    tuning: bool = typer.Option(
        False, "--tuning", help="Run the trials on tuning seeds, to choose a setting (a page's runs use evaluation seeds)."
    ),
    config: Optional[Path] = ConfigOpt,
    hand: Optional[str] = HandOpt,
    set_: list[str] = SetOpt,
    trials: int = typer.Option(5, help="Trials per condition (the paper: 5)."),
    seconds: Optional[float] = typer.Option(None, help="Length of each trial, s (default: the paper's, 60 s; vacuum 70 s)."),
    seed: int = typer.Option(0, help="Seed of search data, training and trials."),
    conditions: Optional[str] = typer.Option(
        None, help="Comma-separated subset of the conditions: " + ", ".join(_controllers.conditions()) + "."
    ),
    tool_mass: Optional[float] = ToolMassOpt,
    handle_radius: Optional[float] = HandleRadiusOpt,
    handle_length: Optional[float] = HandleLengthOpt,
    friction: Optional[float] = FrictionOpt,
    grip_friction: Optional[float] = typer.Option(
        None, "--grip-friction", help="Friction of the handle against the hand's pads (slicker: lower)."
    ),
    speed: Optional[float] = SpeedOpt,
    bouts: Optional[str] = BoutsOpt,
    tempo_jitter: Optional[float] = TempoJitterOpt,
    amplitude_jitter: Optional[float] = AmplitudeJitterOpt,
    tool_opt: list[str] = ToolOpt,
    json_path: Optional[Path] = typer.Option(
        None, "--json", help="Write every figure here (default: runs/experiment-<name>.json)."
    ),
    plots: Optional[Path] = typer.Option(None, "--plots", help="Write the PNG plots into this folder (all: docs/results)."),
    doc: Optional[Path] = typer.Option(None, "--doc", help="Write the results page here (all: docs/results.md)."),
    quick: bool = typer.Option(
        False, "--quick", help="One short trial per condition, tiny search and training: checks the harness, not the science."
    ),
    training_seeds: int = typer.Option(3, "--training-seeds", help="Seeds of the training-curve experiment."),
    epochs: Optional[int] = typer.Option(None, help="Training epochs (default: train.epochs, the paper's 300)."),
    cache: Path = typer.Option(
        Path("runs/experiments"), help="Where search data, models and the cache index live (reused across runs)."
    ),
    fresh: bool = typer.Option(False, "--fresh", help="Ignore the cache: search and train again."),
    record: Optional[Path] = typer.Option(None, "--record", help="Write a Rerun recording of the whole run here."),
    topology: str = typer.Option("peer", help="peer or router."),
    hands: int = typer.Option(
        2,
        "--hands",
        min=1,
        help="Simulated hands the trials are dealt to, at once (one trial keeps about one core busy; "
        "the figures do not depend on it; --record runs on one).",
    ),
    pre_roll: float = typer.Option(
        3.0,
        "--pre-roll",
        help="Control runs this many seconds from the grasp before the task motion starts, as on the paper's robot (0: the motion starts with control).",
    ),
    refine_frontier: Optional[bool] = typer.Option(
        None,
        "--refine-frontier/--no-refine-frontier",
        help="After the firm:K conditions ran, also measure the half level below the lightest that holds (default: on for all).",
    ),
    readme: Optional[Path] = typer.Option(
        Path("README.md"),
        "--readme",
        help="all: write the headline table between this file's results markers (if it has them; the default hand only).",
    ),
    long: Optional[float] = typer.Option(
        None,
        "--long",
        help="Seconds of a long stabilized hammer run, adaptive with and without its online fine-tunes (default: 300 for all, else none; 0: none).",
    ),
) -> None:
    """The paper's experiments in simulation, over the running services, against the baselines."""
    _needs("ml", "sim", "viz")
    from grasp_stabilizer.lab.experiment import make_plan, run_experiment
    from grasp_stabilizer.lab.experiment.report import update_readme, write_plots, write_results_md

    cfg = _config(config, set_, hand)
    tool = {
        "mass_kg": tool_mass,
        "handle_radius_m": handle_radius,
        "handle_length_m": handle_length,
        "friction": friction,
        "grip_friction": grip_friction,
        "speed": speed,
        **_motion(bouts, tempo_jitter, amplitude_jitter),
        **_tool_pairs(tool_opt),
    }
    plan = make_plan(  # bad input: an ExperimentError, one line (expected_failures)
        name,
        trials=trials,
        seconds=seconds,
        seed=seed,
        conditions=conditions,
        tool=tool,
        quick=quick,
        training_seeds=training_seeds,
        epochs=epochs,
        pre_roll_s=pre_roll,
        long_s=long,
        task=target,
        refine_frontier=refine_frontier,
        draws=draws,
        tasks=tasks,
        tuning=tuning,
    )
    if topology not in ("peer", "router"):
        raise CliError(f"--topology must be peer or router, got {topology!r}")
    from grasp_stabilizer.services.sim_hand import hands as _hands

    own_hand = cfg.sim_hand.hand == _hands.default()  # another hand's page never overwrites the project hand's
    if name == "all" and not quick:
        plots = plots or Path("docs/results" if own_hand else f"docs/results-{cfg.sim_hand.hand}")
        doc = doc or Path("docs/results.md" if own_hand else f"docs/results-{cfg.sim_hand.hand}.md")
    on_hand = "" if own_hand else f"-{cfg.sim_hand.hand}"
    json_path = json_path or Path(
        f"runs/experiment-{name}{'-' + target if target else ''}{on_hand}{'-quick' if quick else ''}.json"
    )
    command = "grasp-stabilizer experiment " + " ".join(
        sys.argv[2:] if len(sys.argv) > 2 and sys.argv[1] == "experiment" else [name]
    )
    json_path.parent.mkdir(parents=True, exist_ok=True)
    partial = json_path.with_name(json_path.stem + ".partial.json")

    def checkpoint(res: dict[str, Any]) -> None:
        partial.write_text(json.dumps(res, indent=1) + "\n")

    out = run_experiment(
        plan,
        cfg,
        cache,
        log=console.print,
        topology=topology,
        fresh=fresh,
        record=record,
        command=command,
        checkpoint=checkpoint,
        hands=hands,
    )
    partial.unlink(missing_ok=True)
    json_path.write_text(json.dumps(out, indent=1) + "\n")
    console.print(f"wrote {json_path} ({out['wall_s']:.0f} s)")
    files = write_plots(out, plots) if plots else []
    for f in files:
        console.print(f"plot: {f}")
    if doc:
        write_results_md(out, doc, files, json_path)
        console.print(f"wrote {doc}")
    if name == "all" and not quick and own_hand and readme is not None and update_readme(readme, out):
        console.print(f"wrote the results table of {readme}")
    for run_name, res in out["experiments"].items():
        _print_summary(run_name, res)
    if out.get("training"):
        fin = out["training"]["final_test_loss"]
        console.print(
            "training: final test L_origin "
            + ", ".join(f"{m} {v['mean']:.4f} ± {v['std']:.4f} (n={v['n']})" for m, v in fin.items() if v)
        )


def _print_summary(run_name: str, res: dict[str, Any]) -> None:
    from rich.table import Table

    t = Table(title=f"{run_name}: {res['task']['seconds']:g} s, mean ± sd over trials")
    for col in ("condition", "L_eval@0s", "L_eval@30s", "L_eval@60s", "slide mm", "held", "opt ms"):
        t.add_column(col, no_wrap=True)

    def ms(v: Any, f: str = ".2f") -> str:
        return "-" if v is None else f"{v['mean']:{f}}±{v['std']:{f}}"

    for cond, sm in res["summary"].items():
        t.add_row(
            cond,
            ms(sm["l_eval_ma_0s"], ".3f"),
            ms(sm["l_eval_ma_30s"]),
            ms(sm["l_eval_ma_60s"]),
            ms(sm["tool_slide_mm"], ".1f"),
            f"{sm['held_full']}/{sm['trials'] - sm['failed']}" + (f" ({sm['failed']} failed)" if sm["failed"] else ""),
            "-" if sm["opt_median_ms"] is None else f"{sm['opt_median_ms']['mean']:.2f}",
        )
    console.print(t)


@app.command("report")
def report_cmd(
    json_path: Path = typer.Argument(..., help="The JSON an `experiment` run wrote."),
    plots: Path = typer.Option(Path("docs/results"), "--plots", help="Folder for the PNG plots."),
    doc: Path = typer.Option(Path("docs/results.md"), "--doc", help="The results page to write."),
    readme: Optional[Path] = typer.Option(
        None, "--readme", help="Also write the headline table between this file's results markers (e.g. README.md)."
    ),
    heldout: Optional[list[Path]] = typer.Option(
        None,
        "--heldout",
        help="The JSON of an `experiment heldout` run whose summary the page shows too (repeatable: the runs' draws "
        "together, e.g. one run per task).",
    ),
) -> None:
    """Make the plots and the results page again from a saved experiment (no simulation)."""
    _needs("viz")
    from grasp_stabilizer.lab.experiment.report import update_readme, write_plots, write_results_md

    try:
        out = json.loads(json_path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CliError(f"cannot read {json_path}: {err}") from None
    held = None
    if heldout:
        from grasp_stabilizer.lab.experiment.heldout import HeldoutMergeError, merge_heldout

        parts = []
        for p in heldout:
            try:
                parts.append(json.loads(p.read_text()))
            except (OSError, json.JSONDecodeError) as err:
                raise CliError(f"cannot read {p}: {err}") from None
            if (parts[-1].get("plan") or {}).get("experiment") != "heldout":
                raise CliError(f"{p} is not the JSON of an `experiment heldout` run")
        try:
            held = merge_heldout(parts)
        except HeldoutMergeError as err:
            raise CliError(str(err)) from None
    files = write_plots(out, plots)
    write_results_md(out, doc, files, json_path, heldout=held, heldout_json=", ".join(p.as_posix() for p in heldout or []))
    console.print(f"wrote {doc} and {len(files)} plots in {plots}")
    if readme is not None:
        if not update_readme(readme, out):
            raise CliError(f"{readme} has no results markers ({'<!-- results:begin -->'} ... {'<!-- results:end -->'})")
        console.print(f"wrote the results table of {readme}")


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


@app.command("config")
def show_config(config: Optional[Path] = ConfigOpt, hand: Optional[str] = HandOpt, set_: list[str] = SetOpt) -> None:
    """Print the resolved configuration as JSON, every controller's settings with their defaults,
    and the simulated hand's."""
    from grasp_stabilizer.services.sim_hand import hands
    from grasp_stabilizer.shared.contracts import controllers

    cfg = _config(config, set_, hand)
    out = cfg.model_dump(mode="json")
    the_hand = hands.get(cfg.sim_hand.hand)
    st = the_hand.settings(cfg.hands)
    if st is not None:
        out["hands"] = {**out["hands"], the_hand.name: st.model_dump(mode="json")}
    try:
        out["controllers"] = {
            sec: controllers.settings_for(cfg, sec).model_dump(mode="json")
            for sec, ref in sorted(controllers.sections().items())
            if ref is not None
        }
    except ImportError as err:  # the controllers need the ml extra; without it, the sections as given
        console.print(f"[yellow]note:[/yellow] controller settings shown as given, not with their defaults ({err})")
    typer.echo(json.dumps(out, indent=2))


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
    from grasp_stabilizer.lab.bench import bench_optimizer, bench_optimizer_device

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
    from grasp_stabilizer.lab.bench import bench_scaling, plot_scaling, write_json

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
    for every hand at the control rate; the largest N with no deadline miss, per-hand latencies."""
    _needs("ml")
    from grasp_stabilizer.lab.bench import bench_replay

    out = bench_replay(
        _config(config, set_),
        hands=tuple(int(x) for x in hands.split(",") if x),
        seconds=seconds,
        rate_hz=rate,
        search=search,
        log=lambda m: console.print(m),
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
    from grasp_stabilizer.lab.bench import bench_loop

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
    from grasp_stabilizer.lab.bench import bench_trial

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
    from grasp_stabilizer.lab.bench import bench_sim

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
    from grasp_stabilizer.lab.bench import measure_stabilized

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
    from grasp_stabilizer.lab.bench import bench_soak, write_json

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
    from grasp_stabilizer.lab.bench import bench_train

    cfg = _config(config, set_)
    with _progress() as progress:
        task = progress.add_task("train", total=cfg.train.epochs)
        out = bench_train(cfg, progress=_train_progress(progress, task))
    _emit(out, json_path)


def _emit(out: dict, json_path: Optional[Path]) -> None:
    """A command's figures: to ``--json`` when given, and to stdout."""
    from grasp_stabilizer.lab.bench import write_json

    write_json(json_path, out)
    typer.echo(json.dumps(out, indent=2))


def _expected_failure(err: BaseException) -> int | None:
    """The exit code of a failure a user can act on (one clear line, no traceback), or None for a
    fault of the software (its traceback is what a bug report needs): a router that is not there,
    refused credentials, no reply, a trial that could not finish, bad input."""
    from grasp_stabilizer.shared.model.dataset import DatasetError
    from grasp_stabilizer.shared.model.predictive_model import ModelFormatError

    if isinstance(err, CliError):
        return err.code
    if isinstance(err, (ConfigError, DatasetError, ModelFormatError)):
        return 2
    if isinstance(err, (BusError, TimeoutError, ConnectionError)):
        return 1
    from grasp_stabilizer.apps.system import TrialFailed

    if isinstance(err, TrialFailed):  # its services went away, it stalled, the simulation failed it
        return 1
    try:
        from grasp_stabilizer.lab.experiment import ExperimentError
        from grasp_stabilizer.services.sim_hand.scene import ToolError
        from grasp_stabilizer.services.sim_hand.sim import SimulationDiverged
    except ImportError:  # the sim extra is not installed: then none of them can arise
        return None
    if isinstance(err, SimulationDiverged):
        return 3
    return 2 if isinstance(err, (ExperimentError, ToolError)) else None


def _tool_pairs(pairs: list[str]) -> dict[str, float]:
    """``--tool NAME=VALUE`` options as a dict of floats; a malformed one is refused, named."""
    out: dict[str, float] = {}
    for kv in pairs:
        name, sep, val = kv.partition("=")
        try:
            if not sep or not name.strip():
                raise ValueError
            out[name.strip()] = float(val)
        except ValueError:
            raise CliError(f"--tool {kv!r} is not NAME=NUMBER") from None
    return out


def _terminate(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point: every expected failure of any command is one red line and a
    non-zero exit (1: the system did not answer; 2: the input was refused). SIGTERM ends a command
    as Ctrl-C does, so that what it launched (``experiment``, ``demo``, ``pipeline``) is stopped
    with it, never left running."""
    import signal as _sig

    if _sig.getsignal(_sig.SIGTERM) in (_sig.SIG_DFL, None):
        _sig.signal(_sig.SIGTERM, _terminate)
    try:
        app(args=argv if argv is not None else sys.argv[1:], prog_name="grasp-stabilizer")
    except Exception as err:  # noqa: BLE001 - outside a command (e.g. while parsing): the same rule
        code = _one_line(err)
        if code is None:
            raise
        raise SystemExit(code) from None


if __name__ == "__main__":
    main()

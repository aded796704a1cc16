"""What the command modules share: the options (config, hand, ``--set``, the tool and its motion),
the extras a command needs, the config, progress on stderr, a client of the running system, the
task check and the figures a command prints."""

from __future__ import annotations

import json
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Optional

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from grasp_stabilizer.apps.cli.base import CliError, console
from grasp_stabilizer.services.sim_hand import tasks as _tasks
from grasp_stabilizer.shared.contracts.config import Config, load_config

#: the tasks this install ships, for the help texts (a plug-in's tasks are known once its config is read)
TASKS_HELP = ", ".join(_tasks.names()) + ", or a plug-in's"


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
        values = hands.preset(name, cfg.hands)
        if any(s.startswith("hand.n_loadcells=") for s in sets) and not any(s.startswith("hand.loadcell_pos_mm=") for s in sets):
            values.pop("hand.loadcell_pos_mm", None)  # the hand's layout no longer describes the cells set
        preset = [f"{k}={json.dumps(v)}" for k, v in values.items()]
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


def _check_task(task: str) -> None:
    from grasp_stabilizer.services.sim_hand import tasks

    if task not in tasks.TASKS:
        raise CliError(f"unknown task {task!r}; choose one of {', '.join(tasks.names())}")


def _write_json(path: Optional[Path], data: dict[str, Any]) -> None:
    """``data`` as JSON to ``path`` (its folder made), when given."""
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n")


def _emit(out: dict, json_path: Optional[Path]) -> None:
    """A command's figures: to ``--json`` when given, and to stdout."""
    _write_json(json_path, out)
    typer.echo(json.dumps(out, indent=2))

"""The command line's frame: the app and its ``sim`` group, the one error handler every command
runs under (:func:`expected_failures`, with the registry of expected failures a group module adds
to: :func:`expected_error`), the plug-ins that add their commands (:func:`load_plugins`) and
:func:`main`."""

from __future__ import annotations

import functools
import importlib
import sys
from typing import Any, Callable

import typer
from rich.console import Console

from grasp_stabilizer.shared.contracts.config import ConfigError
from grasp_stabilizer.shared.runtime.bus import BusError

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
sim_app = _Typer(help="The simulated (MuJoCo) hand.", no_args_is_help=True)
app.add_typer(sim_app, name="sim")

#: Failures a user can act on, by type, each with its exit code (the first that matches counts). A
#: type may be named ``"module:Name"``: it is imported only when a failure is sorted, and skipped if
#: its module cannot import (an extra that is not installed: then it cannot arise).
_EXPECTED: list[tuple[type[BaseException] | str, int]] = []


def expected_error(exc_type: type[BaseException] | str, code: int) -> None:
    """Make ``exc_type`` an expected failure of every command: one red line and exit ``code``. A
    group module (a plug-in's) registers its own errors here, so this module never imports it."""
    _EXPECTED.append((exc_type, code))


for _type, _code in (
    (ConfigError, 2),
    ("grasp_stabilizer.shared.model.dataset:DatasetError", 2),
    ("grasp_stabilizer.shared.model.predictive_model:ModelFormatError", 2),
    (BusError, 1),
    (TimeoutError, 1),
    (ConnectionError, 1),
    ("grasp_stabilizer.apps.system:TrialFailed", 1),  # its services went away, it stalled, the simulation failed it
    ("grasp_stabilizer.services.sim_hand.sim:SimulationDiverged", 3),
    ("grasp_stabilizer.services.sim_hand.scene:ToolError", 2),
):
    expected_error(_type, _code)


def _resolve(exc_type: type[BaseException] | str) -> type[BaseException] | None:
    if not isinstance(exc_type, str):
        return exc_type
    module, _, name = exc_type.partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except ImportError:  # its extra is not installed: then it cannot arise
        return None


def _expected_failure(err: BaseException) -> int | None:
    """The exit code of a failure a user can act on (one clear line, no traceback), or None for a
    fault of the software (its traceback is what a bug report needs): a router that is not there,
    refused credentials, no reply, a trial that could not finish, bad input."""
    if isinstance(err, CliError):
        return err.code
    for exc_type, code in _EXPECTED:
        t = _resolve(exc_type)
        if t is not None and isinstance(err, t):
            return code
    return None


#: The entry-point group of the CLI's plug-ins: each entry is a ``register(app)`` that adds its
#: commands (the lab's: ``experiment``, ``report``, ``bench ...``). The product never imports them.
PLUGIN_GROUP = "grasp_stabilizer.cli"
_plugged: set[str] = set()


def load_plugins() -> None:
    """Call every entry point of :data:`PLUGIN_GROUP` with :data:`app`, once each. One whose module
    cannot import (the extras it needs are missing, or it is not installed) is skipped quietly:
    the product's own commands work without it."""
    from importlib.metadata import entry_points

    for ep in entry_points(group=PLUGIN_GROUP):
        if ep.name in _plugged:
            continue
        try:
            register = ep.load()
        except (ImportError, AttributeError):  # AttributeError: its module is still being imported (it imported us first)
            continue
        _plugged.add(ep.name)
        register(app)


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
    load_plugins()
    try:
        app(args=argv if argv is not None else sys.argv[1:], prog_name="grasp-stabilizer")
    except Exception as err:  # noqa: BLE001 - outside a command (e.g. while parsing): the same rule
        code = _one_line(err)
        if code is None:
            raise
        raise SystemExit(code) from None

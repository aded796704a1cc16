"""The lab's commands, added to the product's ``grasp-stabilizer`` by the entry point
``grasp_stabilizer.cli: lab`` (the product never imports the lab): ``experiment`` (the paper's
experiments in simulation), ``report`` (the results page again from a saved run) and, from
:mod:`grasp_stabilizer.lab.bench_cli`, ``bench ...``."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any, Optional

import typer

from grasp_stabilizer.apps.cli.base import CliError, console, expected_error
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
    _config,
    _motion,
    _needs,
    _tool_pairs,
)
from grasp_stabilizer.shared.contracts import controllers as _controllers


def default_lanes() -> int:
    """``experiment --hands``'s default: the cores this process may use (its CPU affinity, which a
    container's cpuset limits), at least 2 and at most 8 (each lane is a sim_hand and a hand_io)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        cores = os.cpu_count() or 2
    return min(8, max(2, cores))


def register(app: typer.Typer) -> None:
    """Add the lab's commands to ``app`` (the product's), and its bad input (an ExperimentError:
    exit 2) to the expected failures."""
    from grasp_stabilizer.lab.bench_cli import bench_app

    expected_error("grasp_stabilizer.lab.experiment.plan:ExperimentError", 2)
    app.command("experiment")(experiment_cmd)
    app.command("report")(report_cmd)
    app.add_typer(bench_app, name="bench")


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
    tools: Optional[str] = typer.Option(
        None,
        "--tools",
        help="all: only these of its tools, comma-separated (e.g. hammer,broom,hammer-bouts), each with every condition "
        "asked for; no training curves, no long run.",
    ),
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
    hands: Optional[int] = typer.Option(
        None,
        "--hands",
        min=1,
        help="Simulated hands the trials are dealt to, at once (one trial keeps about one core busy; "
        "the figures do not depend on it; --record runs on one). Default: the cores this process may use, 2 to 8.",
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
    clock: str = typer.Option(
        "lockstep",
        "--clock",
        help="lockstep (the hand waits for each command: deterministic) or realtime (the hand on the machine's clock, "
        "every service free-running as deployed; all's page goes beside the lockstep one, its name ending in -all-realtime).",
    ),
    settings_from: Optional[Path] = typer.Option(
        None,
        "--settings-from",
        help="The JSON of an earlier run whose fitted settings and firm curve (T_min) this run takes instead of "
        "choosing its own: real-time trials at the settings a lockstep page chose.",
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
        only=tools,
    )
    if topology not in ("peer", "router"):
        raise CliError(f"--topology must be peer or router, got {topology!r}")
    if clock not in ("lockstep", "realtime"):
        raise CliError(f"--clock must be lockstep or realtime, got {clock!r}")
    reference = None
    if settings_from is not None:
        try:
            reference = json.loads(settings_from.read_text())
        except (OSError, ValueError) as err:
            raise CliError(f"--settings-from {settings_from}: {err}") from None
    from grasp_stabilizer.services.sim_hand import hands as _hands

    own_hand = cfg.sim_hand.hand == _hands.default()  # another hand's page never overwrites the project hand's
    # a real-time page goes beside the lockstep one (docs/results-realtime.md compares the two: lab/studies/clocks.py)
    rt = "" if clock == "lockstep" else "-all-realtime"
    if name == "all" and not quick and not tools:  # (some of its tools: no page by default)
        base = "docs/results" if own_hand else f"docs/results-{cfg.sim_hand.hand}"
        plots = plots or Path(base + rt)
        doc = doc or Path(base + rt + ".md")
    on_hand = ("" if own_hand else f"-{cfg.sim_hand.hand}") + ("" if clock == "lockstep" else "-realtime")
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
        hands=hands if hands is not None else default_lanes(),
        clock=clock,
        reference=reference,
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
    if (
        name == "all"
        and not quick
        and not tools
        and own_hand
        and clock == "lockstep"
        and readme is not None
        and update_readme(readme, out)
    ):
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

"""Services: ``demo`` (the main job over the services), ``up`` and ``run`` (start services),
``monitor-relay`` (the hand state into the recording) and ``config`` (the resolved configuration)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Optional

import typer

from grasp_stabilizer.apps.cli.base import CliError, app, console
from grasp_stabilizer.apps.cli.common import SERVICE_EXTRAS, ConfigOpt, HandOpt, SetOpt, _config, _needs, _progress
from grasp_stabilizer.shared.contracts.config import with_overrides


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

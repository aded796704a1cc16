"""The services the loop benchmarks run over: sim_hand, hand_io, optimizer and trainer launched as
processes on loopback with a model like a trained one, which of them got a real-time priority,
and the measurement of stabilized control on a running system (``bench joined`` and the loop)."""

from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from grasp_stabilizer.lab.bench.common import random_trained_like_model
from grasp_stabilizer.shared.contracts.config import Config


def pinning(names: tuple[str, ...], hands: tuple[str, ...], pin: bool) -> dict[str, list[str]]:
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
def bench_system(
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
            models / "bench.safetensors", random_trained_like_model(cfg, seed), ModelHeader.from_config(cfg, version="bench")
        )
    run_cfg = with_overrides(cfg, {"data_dir": str(data_dir), **base})
    names = ("sim_hand", "hand_io", "optimizer", "trainer")
    ids = hands or (run_cfg.bus.hand_id,)
    with launch(
        run_cfg, services=names, topology=topology, log_dir=log_dir, hands=hands, prefix_of=pinning(names, hands, pin)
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
def realtime_system(cfg: Config, data_dir: str | Path, base: dict[str, Any], log_dir: Path, seed: int = 0) -> Iterator[Any]:
    """:func:`bench_system` of one hand on the real-time clock; yields the launch and its client."""
    with bench_system(cfg, data_dir, {"sim_hand.clock": "realtime", **base}, log_dir, seed) as (sysp, clients):
        yield sysp, next(iter(clients.values()))


def realtime_processes(procs: dict[str, Any]) -> list[str]:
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

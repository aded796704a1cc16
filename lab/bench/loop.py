"""``bench loop`` and ``bench trial``: the closed loop over the services, in real time at rising
control rates, and as a lockstep trial of a task."""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from grasp_stabilizer.lab.bench.system import bench_system, measure_stabilized, pinning, realtime_processes
from grasp_stabilizer.shared.contracts.config import Config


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
            with bench_system(
                cfg,
                tmp,
                base,
                Path(tmp) / f"logs{int(rate)}",
                seed,
                ids if hands > 1 else (),
                topology="router" if hands > 1 else "peer",
                pin=pin,
            ) as (sysp, clients):
                fifo = realtime_processes(sysp.procs)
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
        "pinned": bool(pinning(("sim_hand",), (), pin)),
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
        with bench_system(cfg, tmp, {"bus.hand_id": "trial", "sim_hand.clock": "lockstep"}, Path(tmp) / "logs", seed) as (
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

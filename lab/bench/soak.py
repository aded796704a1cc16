"""``bench soak``: the closed loop in real time for minutes: deadline misses, the memory of every
service, the optimizer's skipped states."""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path
from typing import Any

from grasp_stabilizer.lab.bench.system import realtime_system
from grasp_stabilizer.shared.contracts.config import Config


def _rss_mib(pid: int) -> float | None:
    """Resident memory of a process, MiB (Linux /proc)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def bench_soak(
    cfg: Config, minutes: float = 10.0, rate_hz: float = 50.0, sample_s: float = 30.0, seed: int = 0, log: Any = print
) -> dict[str, Any]:
    """The closed loop over Zenoh in real time for ``minutes``: deadline misses per sample, the
    resident memory of every service at the start and the end, and the optimizer's skipped states
    (its only buffer is a one-state latest-value slot; hand_io keeps none)."""
    import tempfile
    import threading

    names = ("sim_hand", "hand_io", "optimizer", "trainer")
    with tempfile.TemporaryDirectory(prefix="gs-soak-") as tmp:
        with realtime_system(cfg, tmp, {"control.rate_hz": rate_hz, "bus.hand_id": "soak"}, Path(tmp) / "logs", seed) as (
            sysp,
            client,
        ):
            client.control(op="capture_keep", keep_s=1.0)
            client.sim("start_task")
            c0 = client.control(op="status").counters
            client.control(op="set_mode", mode="stabilize", controller="optimizer")
            stop = threading.Event()
            samples = []
            t0 = time.perf_counter()
            rss0 = {n: _rss_mib(sysp.procs[n].pid) for n in names}
            while not stop.wait(sample_s):
                st = client.control(op="status")
                opt = client.optimizer_status()
                row = {
                    "t_s": round(time.perf_counter() - t0, 1),
                    "step": st.step,
                    "missed": st.counters.get("missed", 0) - c0.get("missed", 0),
                    "accepted": st.counters.get("accepted", 0) - c0.get("accepted", 0),
                    "latency_median_ms": st.latency_median_ms,
                    "latency_p99_ms": st.latency_p99_ms,
                    "optimizer_skipped": opt.skipped,
                    "rss_mib": {n: _rss_mib(sysp.procs[n].pid) for n in names},
                }
                samples.append(row)
                log(json.dumps(row))
                if row["t_s"] >= minutes * 60:
                    stop.set()
            client.control(op="set_mode", mode="hold")
    rss1 = samples[-1]["rss_mib"] if samples else {}
    growth = {n: (rss1[n] - rss0[n]) / rss0[n] * 100 for n in names if rss0.get(n) and rss1.get(n)}
    # the first sample is after start-up allocations settled; growth from there is the leak figure
    first = samples[0]["rss_mib"] if samples else {}
    growth_after_first = {n: (rss1[n] - first[n]) / first[n] * 100 for n in names if first.get(n) and rss1.get(n)}
    return {
        "minutes": minutes,
        "rate_hz": rate_hz,
        "steps": samples[-1]["accepted"] if samples else 0,
        "deadline_misses": samples[-1]["missed"] if samples else None,
        "rss_mib_start": rss0,
        "rss_mib_end": rss1,
        "rss_growth_pct": growth,
        "rss_growth_after_first_sample_pct": growth_after_first,
        "samples": samples,
        "machine": {"python": platform.python_version(), "cores": os.cpu_count()},
    }

"""``bench replay``: one optimizer serving N hands in real time with no physics, recorded hand
states replayed for every hand; the largest N with no deadline miss."""

from __future__ import annotations

import gc
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from grasp_stabilizer.lab.bench.common import cpu_model, random_trained_like_model, steal_ticks
from grasp_stabilizer.shared.contracts.config import Config, build_config


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system) a process has used so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bench_replay(
    cfg: Config,
    hands: tuple[int, ...] = (4, 8, 16, 32, 64),
    seconds: float = 60.0,
    rate_hz: float = 20.0,
    seed: int = 0,
    log: Any = print,
    search: bool = True,
    overrides: tuple[str, ...] = (),
) -> dict[str, Any]:
    """One optimizer (its own process, behind a router) serving N hands in real time, with no
    physics: this process plays N hand-IOs, publishing recorded hand states (a Variable Search on
    the synthetic hand, model units) for every hand at ``rate_hz`` on the hand's own keys, and
    takes each command back. Latency: state published -> command received; a deadline miss: no
    command before the hand's next state. ``search``: after the listed N, if the largest still had
    no miss, double N until one misses, then bisect between the last clean N and it. ``overrides``:
    ``KEY=VALUE`` settings for the optimizer (``optimizer.stats_every_steps=20``)."""
    import tempfile
    import threading

    from grasp_stabilizer.apps.pipeline import collect_search, synthetic_plant
    from grasp_stabilizer.apps.system import hand_clients, hand_ids, launch
    from grasp_stabilizer.shared.contracts.msgs import Command, HandState
    from grasp_stabilizer.shared.model.predictive_model import ModelHeader
    from grasp_stabilizer.shared.model.torch_model import save_model

    eps = collect_search(cfg, synthetic_plant(cfg), steps=int(rate_hz * 30), episode_steps=int(rate_hz * 30), seed=seed)
    rec_s = np.concatenate([e.s for e in eps])
    rec_i = np.concatenate([e.i for e in eps])
    rec_u = np.concatenate([e.u for e in eps])
    s_keep = rec_s[: int(rate_hz)].mean(axis=0)
    period = 1.0 / rate_hz
    rows: list[dict[str, Any]] = []

    def run(n: int, tmp: str) -> dict[str, Any]:
        ids = hand_ids("replay0", n)
        version = "replay"
        save_model(
            Path(tmp) / "models" / f"{version}.safetensors",
            random_trained_like_model(cfg, seed),
            ModelHeader.from_config(cfg, version=version),
        )
        # the optimizer's config: the defaults (no hand preset: no grip forecast) with the caller's --set
        base = build_config(
            overrides=[*overrides, f"data_dir={json.dumps(tmp)}", f"bus.hand_id={ids[0]}", f"control.rate_hz={rate_hz}"]
        )
        with launch(
            base, services=("optimizer", "trainer"), topology="router", log_dir=Path(tmp) / f"logs{n}", hands=ids
        ) as sysp:
            clients = hand_clients(sysp, ids, ("optimizer", "trainer"))
            try:
                for k, c in enumerate(clients.values()):
                    c.configure_optimizer(algorithm="stabilizer", model_version=version, seed=k)
                lat: dict[str, list[float]] = {h: [] for h in ids}
                sent: dict[str, dict[int, float]] = {h: {} for h in ids}
                lock = threading.Lock()

                def on_cmd(h: str, cmd: Command) -> None:
                    t = time.perf_counter()
                    with lock:
                        t0 = sent[h].get(cmd.step)
                        if t0 is not None and t - t0 < period:
                            lat[h].append((t - t0) * 1e3)

                subs = [c.bus.subscribe("hand/command", lambda m, h=h: on_cmd(h, m)) for h, c in clients.items()]
                # this process plays the hands: a full collection over what it imported (torch) stalls it
                # ~0.1 s, and a state it sends late or a command it takes in late counts as a miss of the
                # optimizer's; the services freeze theirs at start (run_service), so does this
                gc.collect()
                gc.freeze()
                acct0 = next(iter(clients.values())).optimizer_status()  # the worker's own account (optimizer/status)
                opt_cpu0 = _cpu_s(sysp.procs["optimizer"].pid)
                router_cpu0 = _cpu_s(sysp.procs["router"].pid)
                steal0 = steal_ticks()
                own_cpu0 = time.process_time()
                steps = int(seconds * rate_hz)
                t_w0 = time.perf_counter()  # the CPU figures' window: from the baselines to the last deadline
                t_start = time.perf_counter() + 0.5
                for k in range(steps + 1):
                    for j, (h, c) in enumerate(clients.items()):
                        # the hands tick at staggered phases, as simulated hands on one machine do
                        t_due = t_start + k * period + j * period / n
                        delay = t_due - time.perf_counter()
                        if delay > 0:
                            time.sleep(delay)
                        if k == steps:
                            continue
                        r = (k + 37 * j) % len(rec_s)
                        msg = HandState(
                            step=k,
                            hand_time_s=k * period,
                            s=rec_s[r].tolist(),
                            i=rec_i[r].tolist(),
                            u_applied=rec_u[r].tolist(),
                            mode="stabilize",
                            controller="optimizer",
                            s_keep=s_keep.tolist(),
                            keep_id=1,
                        )
                        with lock:
                            sent[h][k] = time.perf_counter()
                        c.bus.publish("hand/state", msg)
                time.sleep(period)  # the last commands' deadline
                opt_cpu = _cpu_s(sysp.procs["optimizer"].pid) - opt_cpu0
                acct1 = next(iter(clients.values())).optimizer_status()
                window = time.perf_counter() - t_w0
                router_cpu = _cpu_s(sysp.procs["router"].pid) - router_cpu0
                steal1 = steal_ticks()
                own_cpu = time.process_time() - own_cpu0
                del subs
            finally:
                gc.unfreeze()
                for c in clients.values():
                    c.close()
        per_hand = {
            h: {
                "answered": len(v),
                "misses": steps - len(v),
                "latency_median_ms": float(np.median(v)) if v else None,
                "latency_p99_ms": float(np.percentile(v, 99)) if v else None,
            }
            for h, v in lat.items()
        }
        allv = [x for v in lat.values() for x in v]
        row = {
            "hands": n,
            "steps_per_hand": steps,
            "deadline_misses": int(sum(p["misses"] for p in per_hand.values())),
            "latency_median_ms": float(np.median(allv)) if allv else None,
            "latency_p99_ms": float(np.percentile(allv, 99)) if allv else None,
            "worst_hand_p99_ms": max((p["latency_p99_ms"] or 0.0) for p in per_hand.values()),
            # the optimizer process's CPU time per answered step (its worker, Zenoh, messages, stats)
            "optimizer_cpu_ms_per_step": opt_cpu * 1e3 / max(1, len(allv)),
            "optimizer_cpu_share": opt_cpu / window,
            # of it, the steps' computation (the search, batched per tick) and what is left: messages, runtime, stats
            "search_cpu_ms_per_step": (acct1.search_s - acct0.search_s) * 1e3 / max(1, len(allv)),
            "outside_search_cpu_ms_per_step": (opt_cpu - (acct1.search_s - acct0.search_s)) * 1e3 / max(1, len(allv)),
            "mean_batch_hands": (acct1.batch_steps - acct0.batch_steps) / max(1, acct1.ticks - acct0.ticks),
            # the rest of the 2 cores' load: the router between them, and this process playing the hands
            "router_cpu_share": router_cpu / window,
            # misses that strike every hand at once are the machine's stalls, not the optimizer's load:
            # the hands that missed, and the VM's steal time over the run (time the hypervisor ran others)
            "hands_with_misses": sum(1 for p in per_hand.values() if p["misses"]),
            "steal_share": None if steal0 is None or steal1 is None else (steal1[0] - steal0[0]) / max(1, steal1[1] - steal0[1]),
            "hands_cpu_share": own_cpu / window,
            "per_hand": per_hand,
        }
        log(json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items() if k != "per_hand"}))
        return row

    with tempfile.TemporaryDirectory(prefix="gs-replay-") as tmp:
        for n in hands:
            rows.append(run(n, tmp))
        if search:
            clean = [r["hands"] for r in rows if r["deadline_misses"] == 0]
            dirty = [r["hands"] for r in rows if r["deadline_misses"] > 0]
            lo = max(clean) if clean else 0
            hi = min([d for d in dirty if d > lo], default=None)
            while hi is None and lo:  # double until a miss
                r = run(lo * 2, tmp)
                rows.append(r)
                lo, hi = (lo * 2, None) if r["deadline_misses"] == 0 else (lo, lo * 2)
                if lo >= 1024:
                    break
            while hi is not None and hi - lo > max(1, lo // 8):
                mid = (lo + hi) // 2
                r = run(mid, tmp)
                rows.append(r)
                lo, hi = (mid, hi) if r["deadline_misses"] == 0 else (lo, mid)
    best = max((r["hands"] for r in rows if r["deadline_misses"] == 0), default=0)
    return {
        "rate_hz": rate_hz,
        "seconds": seconds,
        "largest_clean_hands": best,
        "rows": sorted(rows, key=lambda r: r["hands"]),
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "stack_hands": cfg.stabilizer.stack_hands,
        "optimizer_overrides": list(overrides),
    }

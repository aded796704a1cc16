"""``make chaos-test``: the compose deployment kept at work under a seeded schedule of faults.

``grasp-stabilizer deploy-test --chaos MINUTES`` builds the deployment as ``make deploy-test``
does (secrets, images, the Python router where the official one cannot be pulled), brings it up
with the viewer profile and the monitor relay on and the compute side dialling the router over
TLS, and keeps it at work: an operator loop collects, trains and stabilizes again and again,
first at the shipped rate (5 Hz), then, for the second half, at 20 Hz set by config (a config
file mounted into every service). Meanwhile a schedule drawn from ``--seed`` strikes every
20-60 s, sometimes two faults at once:

  kill       SIGKILL of a container's main process (a crash); the restart policy brings it back
  restart    ``docker restart`` (SIGTERM, then SIGKILL after 10 s)
  pause      ``docker pause`` for 2-8 s (a frozen process), then unpause
  partition  ``docker network disconnect`` of one to three compute containers for 5-20 s, then connect
  fill       the shared data volume (a size-limited tmpfs) filled to the brim for 10-30 s, then freed

Any service container can be hit, the router included. What the run restarts itself: nothing
that the restart policy (``unless-stopped``) restarts; a container still not running 30 s after
its fault is started by the run (``docker start``, counted as a supervisor restart) and one not
back after ``--down-limit`` s is a breach.

An observer on the bus (as the ``operator`` user, from the host) records every target sent to
the driver, every hand state, command, event, progress report and model announcement; at the
end of each phase the datasets and models are read back. Checks, each a breach naming the
fault, the time and the seed when it fails:

  * every target within the driver's limits and, between consecutive steps of one driver
    session, within the rate limit (``hand_io.max_du_per_step`` a step);
  * the watchdog: after a controller falls quiet while hand-IO keeps publishing, a ``watchdog``
    event within ``watchdog_periods`` + 1 steps, and the command held from then on;
  * recovery after each fault (median, max per kind): the container back (running, healthy),
    control back (hand-IO accepting the controller's commands again, when control was on), the
    job going on or failing with its reason (a collection or a training run); a job that neither
    goes on nor fails within its bound is a breach;
  * no row the collector reported written (``Progress.written``) is missing when read back, and
    every dataset reads;
  * every model announced or named by a command reads back whole and valid;
  * no service stayed down; memory per container at the start and the end of each phase.

The traffic stays between the deployment's containers and loopback; the run is bounded in time
and stops by itself; ``compose down -v`` at the end leaves nothing behind. The report (JSON) is
``runs/chaos/report.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import re
import signal
import statistics
import threading
import time
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from grasp_stabilizer.apps.deploy_test import (
    HEALTHY,
    ROOT,
    DeployTest,
    StageFailed,
    _run,
    compose_command,
    docker_engine,
)
from grasp_stabilizer.apps.deploy_test import parser as deploy_test_parser

#: Every container the schedule may strike (with the viewer profile on).
#: The liveliness token each service declares (the viewer has none).
TOKENS = ("hand_io", "sim_hand", "search_collector", "trainer", "optimizer", "monitor_relay")
TARGETS = ("router", "hand_io", "sim_hand", "search_collector", "trainer", "optimizer", "viewer", "monitor_relay")
#: The compute side: what a partition cuts off (it dials the router over TLS).
COMPUTE = ("search_collector", "trainer", "optimizer")
KINDS = {"kill": 0.3, "restart": 0.15, "pause": 0.2, "partition": 0.2, "fill": 0.15}
RATES_HZ = (5.0, 20.0)
#: A dataset id in a collector's message: the recording a failed collection was writing.
DATASET_ID = re.compile(r"ds-\d{8}-\d{6}-[a-z]+-\d+")


@dataclass
class Fault:
    """One strike of the schedule: when (s from the start of the faults), what, at whom, how long."""

    at_s: float
    kind: str
    targets: list[str]
    hold_s: float = 0.0
    # filled in when it runs
    wall_start: float = 0.0
    wall_end: float = 0.0
    phase_hz: float = 0.0
    job: str = ""  # what the operator was doing: collect, train, stabilize
    error: str = ""
    recovery: dict[str, float] = field(default_factory=dict)
    started_at: dict[str, str] = field(default_factory=dict)


def schedule(seed: int, seconds: float) -> list[Fault]:
    """The faults of a run of ``seconds`` from ``seed``: the same seed, the same schedule."""
    rng = random.Random(seed)
    out: list[Fault] = []
    t = rng.uniform(20, 60)
    kinds, weights = list(KINDS), list(KINDS.values())
    while t < seconds - 20:
        n = 2 if rng.random() < 0.25 else 1  # sometimes two at once
        used: set[str] = set()
        for _ in range(n):
            kind = rng.choices(kinds, weights)[0]
            if kind == "partition":
                pool = [c for c in COMPUTE if c not in used]
                who = rng.sample(pool, rng.randint(1, len(pool))) if pool else []
                hold = rng.uniform(5, 20)
            elif kind == "fill":
                who, hold = ["grasp-data"], rng.uniform(10, 30)
            else:
                pool = [c for c in TARGETS if c not in used]
                who = [rng.choice(pool)]
                hold = rng.uniform(2, 8) if kind == "pause" else 0.0
            if not who or (kind == "fill" and "grasp-data" in used):
                continue
            used.update(who)
            out.append(Fault(round(t, 2), kind, who, round(hold, 2)))
        t += rng.uniform(20, 60)
    return out


# --- the observer: what reached the driver, and what the hand-IO said --------------------------
class Observer:
    """Records the bus traffic the checks need, as the ``operator`` user (read-only)."""

    def __init__(self, bus_cfg: Any, cfg: Any):
        self.bus_cfg, self.cfg = bus_cfg, cfg
        self.lock = threading.Lock()
        self.targets: list[tuple[float, int, list[float], int]] = []  # (t, step, target, driver session)
        self.states: list[tuple[float, int, str, str, list[float], int, int]] = []  # t, step, mode, ctrl, u, episode, session
        # (driver session, step) -> {controller: when its command for that step arrived}; the
        # episode each state went out in, and when each state arrived
        self.commands: dict[tuple[int, int], dict[str, float]] = defaultdict(dict)
        self.state_t: dict[tuple[int, int], float] = {}
        self.episode_at: dict[tuple[int, int], int] = {}
        self.versions: set[str] = set()  # model versions named by commands or announced
        self.events: list[tuple[float, int, str]] = []
        self.progress: list[tuple[float, str, int, int, bool, str, str]] = []  # t, job, done, written, finished, error, result
        self.status: list[tuple[float, str, str, int]] = []  # t, mode, controller, accepted
        self.written: dict[str, int] = {}  # dataset -> the most rows it reported in whole parts
        self.poll_errors: Counter[str] = Counter()
        self.limits: dict[int, tuple[list[float], list[float]]] = {}  # session -> (min, max)
        self.session = 0  # driver session: +1 whenever the driver's token goes away
        self.reopens = 0
        self.bus: Any = None
        self._stop = threading.Event()
        self._last_rx = time.monotonic()
        self._thread = threading.Thread(target=self._loop, name="chaos-observer", daemon=True)

    def start(self) -> "Observer":
        self._open()
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)
        if self.bus is not None:
            self.bus.close()

    def _open(self) -> None:
        from grasp_stabilizer.shared.runtime.bus import open_bus

        if self.bus is not None:
            try:
                self.bus.close()
            except Exception:  # noqa: BLE001 - a session of a dead router may not close cleanly
                pass
            self.reopens += 1
        bus = open_bus(self.bus_cfg, stop=self._stop)
        bus.subscribe("hand/raw/targets", self._on_targets)
        bus.subscribe("hand/state", self._on_state)
        bus.subscribe("hand/command", self._on_command)
        bus.subscribe("hand/events", lambda e: self._add(self.events, (time.monotonic(), e.step, e.kind)))
        bus.subscribe("collect/progress", self._on_collect)
        bus.subscribe("train/progress", self._on_progress)
        bus.subscribe("model/announce", lambda a: self.versions.add(a.version))
        bus.watch_alive(self._on_token)
        self.bus = bus
        self._last_rx = time.monotonic()

    def _add(self, where: list[Any], row: tuple[Any, ...]) -> None:
        with self.lock:
            where.append(row)
        self._last_rx = time.monotonic()

    def _on_token(self, service: str, up: bool) -> None:
        if service == "driver" and not up:
            with self.lock:
                self.session += 1

    def _on_targets(self, m: Any) -> None:
        self._add(self.targets, (time.monotonic(), m.step, list(m.target_length_m), self.session))

    def _on_state(self, st: Any) -> None:
        with self.lock:
            self.episode_at[(self.session, st.step)] = st.episode
            self.state_t[(self.session, st.step)] = time.monotonic()
        self._add(self.states, (time.monotonic(), st.step, st.mode, st.controller, list(st.u_applied), st.episode, self.session))

    def _on_command(self, c: Any) -> None:
        with self.lock:
            self.commands[(self.session, c.step)].setdefault(c.controller, time.monotonic())
            if c.model_version:
                self.versions.add(c.model_version)

    def _on_collect(self, p: Any) -> None:
        with self.lock:
            self.written[p.job] = max(self.written.get(p.job, 0), p.written)
        self._on_progress(p)

    def _on_progress(self, p: Any) -> None:
        self._add(self.progress, (time.monotonic(), p.job, p.done, p.written, p.finished, p.error, p.result))

    def _loop(self) -> None:
        from grasp_stabilizer.shared.contracts.msgs import ControlRequest, InfoQuery

        next_info = 0.0
        while not self._stop.wait(0.5):
            try:
                rep = self.bus.query("hand/control", ControlRequest(op="status"), timeout_s=2.0)
                self._add(self.status, (time.monotonic(), rep.mode, rep.controller, int(rep.counters.get("accepted", 0))))
                with self.lock:
                    known = self.session in self.limits
                if not known or time.monotonic() > next_info:
                    info = self.bus.query("hand/raw/info", InfoQuery(), timeout_s=2.0)
                    with self.lock:
                        self.limits[self.session] = (list(info.min_length_m), list(info.max_length_m))
                    next_info = time.monotonic() + 10.0
            except Exception as err:  # noqa: BLE001 - a fault in progress: the next poll tries again
                self.poll_errors[type(err).__name__] += 1
            if time.monotonic() - self._last_rx > 20.0:  # our own link gave up (a router restart): open again
                try:
                    self._open()
                except Exception:  # noqa: BLE001
                    self._last_rx = time.monotonic()


# --- the checks ----------------------------------------------------------------------------------
@dataclass
class Breach:
    """Something the deployment promises that did not hold."""

    what: str
    at_s: float  # from the start of the run
    detail: str
    fault: str = ""  # the fault closest before it
    context: dict[str, Any] = field(default_factory=dict)  # what the observer saw around it


def check_targets(obs: Observer, du_m: float, t0: float) -> tuple[list[Breach], dict[str, Any]]:
    """Every target within its driver session's limits, and within the rate limit of the target
    before it in the same grasp: the same driver session and episode (a re-grasp of the simulated
    hand starts from its own posture), steps going forward (a step that goes back is a driver that
    restarted while the observer's own link was down)."""
    breaches: list[Breach] = []
    with obs.lock:
        rows = sorted(obs.targets, key=lambda r: r[0])  # as they went out
        limits = dict(obs.limits)
        episode_at = dict(obs.episode_at)
    checked_lim = checked_rate = unknown = 0
    prev: tuple[int, list[float], tuple[int, int]] | None = None
    worst_rate = 0.0
    for t, step, target, sess in rows:
        lim = limits.get(sess)
        if lim is not None:
            checked_lim += 1
            for k, (x, lo, hi) in enumerate(zip(target, *lim)):
                if not lo - 1e-9 <= x <= hi + 1e-9:
                    breaches.append(
                        Breach("target_out_of_limits", t - t0, f"step {step} channel {k}: {x:.5f} m outside [{lo:.5f}, {hi:.5f}]")
                    )
        episode = episode_at.get((sess, step))
        if episode is None:
            unknown += 1  # its state was not seen: which grasp it belongs to is unknown
            prev = None
            continue
        grasp = (sess, episode)
        if prev is not None and prev[2] == grasp and step > prev[0]:
            gap = step - prev[0]
            d = max(abs(a - b) for a, b in zip(target, prev[1]))
            checked_rate += 1
            worst_rate = max(worst_rate, d / gap / du_m)
            if d > du_m * gap + 1e-9:
                breaches.append(
                    Breach(
                        "target_rate",
                        t - t0,
                        f"step {prev[0]} -> {step}: {d * 1e3:.2f} mm in {gap} step(s), limit {du_m * 1e3:.2f} mm a step",
                    )
                )
        prev = (step, target, grasp)
    stats = {
        "targets": len(rows),
        "checked_against_limits": checked_lim,
        "checked_against_rate": checked_rate,
        "of_unseen_grasp": unknown,
        "worst_rate_fraction": round(worst_rate, 4),
    }
    return breaches, stats


def check_watchdog(obs: Observer, periods: int, t0: float) -> tuple[list[Breach], dict[str, Any]]:
    """After the active controller falls quiet while states go on, the watchdog within its periods
    and the command held.

    A step counts as answered only by a command that arrived before the state two steps later
    (hand-IO refuses an older one as ``old_step``, so late commands - a burst after a partition -
    do not end an outage). A quiet run that starts right after a gap in what the observer saw,
    with the state before the gap quiet too, may continue an outage whose watchdog already
    fired: it must be held, the event is not asked again."""
    with obs.lock:
        states = sorted(obs.states, key=lambda r: r[0])
        commands = {k: dict(v) for k, v in obs.commands.items()}
        state_t = dict(obs.state_t)
        events = [(t, step) for t, step, kind in obs.events if kind == "watchdog"]
    breaches: list[Breach] = []
    outages = held = continued = 0
    run: list[tuple[float, int, str, str, list[float], int, int]] = []
    before: tuple[tuple[float, int, str, str, list[float], int, int], bool] | None = None  # last row, was it quiet

    def answered(sess: int, step: int, ctrl: str) -> bool:
        t = commands.get((sess, step), {}).get(ctrl)
        return t is not None and t < state_t.get((sess, step + 2), math.inf)

    def context(first: int, last: int, sess: int) -> dict[str, Any]:
        lo, hi = first - 4, last + 4
        return {
            "states": [(round(r[0] - t0, 2), r[1], r[2], r[3]) for r in states if r[6] == sess and lo <= r[1] <= hi],
            "commands": {
                k[1]: {c: round(t - t0, 2) for c, t in v.items()}
                for k, v in commands.items()
                if k[0] == sess and lo <= k[1] <= hi
            },
            "watchdog_events": [(round(t - t0, 2), st) for t, st in events if lo - 20 <= st <= hi],
        }

    def close_run(after_gap: bool) -> None:
        nonlocal outages, held, continued
        if len(run) <= periods + 1:
            return
        outages += 1
        first, sess = run[0][1], run[0][6]
        fired = [st for _, st in events if first <= st <= first + periods + 1]
        if not fired and after_gap:
            continued += 1
        elif not fired:
            breaches.append(
                Breach(
                    "watchdog_late",
                    run[0][0] - t0,
                    f"{run[0][3]} quiet from step {first} for {len(run)} steps; no watchdog event by step {first + periods + 1}",
                    context=context(first, run[-1][1], sess),
                )
            )
        us = [r[4] for r in run[1:]]
        moved = max((max(abs(a - b) for a, b in zip(u, us[0])) for u in us), default=0.0)
        if moved > 1e-9:
            breaches.append(
                Breach(
                    "watchdog_not_held",
                    run[0][0] - t0,
                    f"u moved {moved:.4f} model units while {run[0][3]} was quiet (steps {first}..{run[-1][1]})",
                    context=context(first, run[-1][1], sess),
                )
            )
        else:
            held += 1

    gap_before_run = False
    for row in states:
        _, step, mode, ctrl, _, _, sess = row
        quiet = bool(mode != "hold" and ctrl and not answered(sess, step, ctrl))
        contiguous = bool(run) and run[-1][1] == step - 1 and run[-1][6] == sess and run[-1][3] == ctrl and run[-1][2] == mode
        if not (quiet and (not run or contiguous)):
            close_run(gap_before_run)
            run = []
        if quiet:
            if not run:  # a run starts: right after a gap in what was seen, the state before it quiet?
                gap_before_run = bool(before and before[1] and before[0][6] == sess and before[0][1] < step - 1)
            run.append(row)
        before = (row, quiet)
    close_run(gap_before_run)
    stats = {"controller_outages": outages, "held": held, "continued_after_a_gap": continued, "watchdog_events": len(events)}
    return breaches, stats


def recovery(fault: Fault, obs: Observer, spans: list[tuple[float, float, str, bool]]) -> dict[str, float]:
    """From the fault's start: control back and the job going on.

    Control (when it was on): 0 if hand-IO kept accepting the controller's commands for as long
    as the operator's job at the fault ran (or 5 s past the fault); else the time until it
    accepts a controller's commands again - the same job's, or, when that job failed, the next
    one's. The job (a collection or a training run): its next progress report, or its end (done,
    or failed with its reason). ``spans``: the operator's jobs, (start, end, job, ok).
    """
    out: dict[str, float] = {}
    with obs.lock:
        status = [r for r in obs.status if r[0] >= fault.wall_start]
        before = [r for r in obs.status if r[0] < fault.wall_start][-1:]
        progress = [r[0] for r in obs.progress if r[0] >= fault.wall_end]
    span = next((sp for sp in spans if sp[0] <= fault.wall_start <= sp[1]), None)
    if fault.job == "stabilize" or (before and before[0][1] != "hold"):
        # a job that ended well lets go of the hand just before its command returns
        watch_until = fault.wall_end + 5.0 if span is None else span[1] - (2.0 if span[3] else 0.0)
        failed_at = span[1] if span is not None and not span[3] else None
        prev = before[0] if before else None
        lost_at = None
        for r in status:
            gap = prev is None or r[0] - prev[0] > 1.5  # polls went unanswered
            same = prev is not None and (r[1], r[2]) == (prev[1], prev[2])
            accepting = not gap and r[1] != "hold" and r[3] > 0 and (not same or r[3] > prev[3])  # type: ignore[index]
            if lost_at is None and failed_at is not None and r[0] >= failed_at:
                lost_at = failed_at  # the job the fault hit failed: control is back with the next one
            if lost_at is None and not accepting:
                if r[0] >= watch_until:
                    break  # it kept control until its job ended by itself
                lost_at = r[0]
            elif lost_at is not None and accepting and r[0] > lost_at:
                out["control_back_s"] = round(r[0] - fault.wall_start, 2)
                break
            prev = r
        if lost_at is None:
            out["control_back_s"] = 0.0  # control was not interrupted
        elif "control_back_s" not in out:
            out["control_not_back"] = 1.0  # not within the phase: the report counts these
    if fault.job in ("collect", "train"):
        ends = [sp[1] for sp in spans if sp[2] == fault.job and sp[1] >= fault.wall_start]
        first = min(progress[:1] + ends[:1], default=None)
        if first is not None:
            out["job_on_s"] = round(first - fault.wall_start, 2)
    return out


def summarise(values: list[float]) -> dict[str, float | int]:
    if not values:
        return {"n": 0}
    return {"n": len(values), "median": round(statistics.median(values), 2), "max": round(max(values), 2)}


# --- the run -------------------------------------------------------------------------------------
class ChaosRun(DeployTest):
    """A deploy-test that stays up: the work loop, the fault schedule, the observer, the checks."""

    TAG = "chaos"

    def __init__(self, args: argparse.Namespace, log: Callable[[str], None] = print):
        args.json = args.report
        super().__init__(args, log)
        self.seconds = args.chaos * 60.0
        self.faults = schedule(args.seed, self.seconds)
        self.breaches: list[Breach] = []
        self.jobs: list[dict[str, Any]] = []
        self.current_job = ""
        self.t0 = 0.0
        self.config_file = self.work / "compose.json"
        self.hz = RATES_HZ[0]
        self.supervisor_restarts = 0
        self.memory: dict[str, dict[str, float]] = {}
        self.memory_timeline: list[dict[str, float]] = []
        self.rows: dict[str, dict[str, int]] = {}
        self.written: dict[str, int] = {}
        self.models_checked: dict[str, str] = {}
        self.stopping = threading.Event()
        self.striking = threading.Event()  # a fault (and its supervision) in progress
        self.faults_thread: threading.Thread | None = None
        self.run_errors: list[str] = []
        # compose's own spelling of the project name (lower case, [a-z0-9_-]): its labels and names
        self.project_label = re.sub(r"[^a-z0-9_-]", "", self.project.lower())
        self.obs: Observer | None = None
        self.quiet_s, self.quiet_since = 0.0, 0.0
        self.summary.update({"seed": args.seed, "minutes": args.chaos, "schedule": [asdict(f) for f in self.faults]})

    # compose with the chaos override (size-limited volume, mounted config)
    def dc(self, *argv: str, env: dict[str, str] | None = None, timeout_s: float = 600, check: bool = True):  # type: ignore[override]
        e = env or self.env()
        e.setdefault("GS_CONFIG_FILE", str(self.config_file))
        e.setdefault("GS_CHAOS_DATA_MB", str(self.args.data_mb))
        files = ["-f", str(ROOT / "docker-compose.yml")]
        if self.router == "python":
            files += ["-f", str(ROOT / "deploy/compose.router-python.yml")]
        files += ["-f", str(ROOT / "deploy/compose.chaos.yml")]
        cmd = [*self.compose, *files, "--project-directory", str(ROOT), "--env-file", str(self.env_file), "-p", self.project]
        cmd += ["--profile", "cpu", "--profile", "viewer", *argv]
        return _run(cmd, env=e, timeout_s=timeout_s, check=check)

    def now(self) -> float:
        return round(time.monotonic() - self.t0, 1)

    def cid(self, svc: str) -> str:
        return self.dc("ps", "-q", svc).stdout.strip()

    def write_config(self, hz: float) -> None:
        cfg = json.loads((ROOT / "deploy/config/compose.json").read_text())
        cfg.setdefault("control", {})["rate_hz"] = hz
        self.config_file.write_text(json.dumps(cfg, indent=2))

    def op_args(self) -> list[str]:
        return ["--set", f"control.rate_hz={self.hz:g}"]

    # --- bringing a phase up ----------------------------------------------------------------------
    def s_up_phase(self) -> str:
        """Robot side over tcp, compute side over TLS, viewer and relay on; every health check healthy."""
        self.write_config(self.hz)
        self.dc("up", "-d", "--force-recreate", "router", "hand_io", "sim_hand", "viewer", "monitor_relay", timeout_s=600)
        tls = self.env(GS_ROUTER="tls/router:7448")
        self.dc("up", "-d", "--force-recreate", "--no-deps", *COMPUTE, env=tls, timeout_s=600)
        healthy = self.wait_healthy(HEALTHY, self.args.health_timeout)
        self.memory[f"{self.hz:g}hz_start"] = self.mem()
        return f"{self.hz:g} Hz; healthy: " + ", ".join(f"{k} {v:.0f} s" for k, v in healthy.items())

    def sample_memory(self, every_s: float = 300.0) -> None:
        """Memory per container every ``every_s``: growth that goes on, not just start and end."""
        while not self.stopping.wait(every_s):
            self.memory_timeline.append({"at_s": self.now(), "hz": self.hz, **self.mem()})

    def mem(self) -> dict[str, float]:
        r = _run(["docker", "stats", "--no-stream", "--format", "{{.Name}} {{.MemUsage}}"], check=False, timeout_s=60)
        out = {}
        for line in r.stdout.splitlines():
            name, _, use = line.partition(" ")
            if not name.startswith((self.project_label + "_", self.project_label + "-")):  # compose v1 or v2
                continue
            val = use.split("/")[0].strip()
            num = float("".join(ch for ch in val if ch.isdigit() or ch == ".") or 0)
            scale = {"KiB": 1 / 1024, "MiB": 1.0, "GiB": 1024.0, "B": 1 / 2**20}
            unit = next((u for u in ("KiB", "MiB", "GiB", "B") if val.endswith(u)), "MiB")
            out[re.sub(r"[-_]\d+$", "", name[len(self.project_label) + 1 :])] = round(num * scale[unit], 1)
        return out

    # --- the operator's work ----------------------------------------------------------------------
    def op(self, kind: str, argv: list[str], bound_s: float) -> str | None:
        """One operator command; its outcome recorded. A command past its bound is a breach."""
        self.current_job = kind
        t = self.now()
        try:
            out = self.operator(*argv, *self.op_args(), timeout_s=bound_s)
            self.jobs.append(
                {"job": kind, "at_s": t, "wall_s": round(self.now() - t, 1), "ok": True, "hz": self.hz, "argv": argv[1:]}
            )
            return out
        except StageFailed as err:
            msg = str(err)
            hung = "ran past" in msg
            self.jobs.append(
                {
                    "job": kind,
                    "at_s": t,
                    "wall_s": round(self.now() - t, 1),
                    "ok": False,
                    "hz": self.hz,
                    "argv": argv[1:],
                    "error": msg[-400:],
                }
            )
            if hung:
                self.breach("job_hung", f"{kind} neither went on nor failed within {bound_s:.0f} s")
            self.stopping.wait(2.0)  # as an operator would: a moment before trying again
            return None
        finally:
            self.current_job = ""

    def work_loop(self, until_fault_s: float) -> None:
        """Collect, train, stabilize, again and again, until the phase's share of fault time is up.
        A recording cut short is resumed (``collect --resume``), as docs/reliability.md tells an
        operator to, at most three times before a new one is started."""
        datasets: list[str] = []
        k, resume, tries = 0, "", 0

        def over() -> bool:
            return self.fault_clock() >= until_fault_s or self.stopping.is_set()

        while not over():
            k += 1
            argv = ["collect", "--steps", str(round(self.args.collect_s * self.hz)), "--seed", str(k)]
            if resume:
                argv += ["--resume", "--dataset", resume]
            out = self.op("collect", argv, bound_s=self.args.collect_s * 3 + 120)
            if out:
                datasets = (datasets + [out.strip().splitlines()[-1]])[-2:]
                resume, tries = "", 0
            else:
                err = self.jobs[-1].get("error", "")
                cut = DATASET_ID.search(err)
                if resume and "is complete" in err:
                    # the collector went on with it while the operator's command had given up
                    # (a partition): the recording is whole
                    datasets = (datasets + [resume])[-2:]
                    resume, tries = "", 0
                elif resume and "to resume" in err:
                    resume, tries = "", 0  # nothing of it reached the disk (a full volume at its start)
                else:
                    tries = tries + 1 if cut and cut.group(0) == resume else 1
                    resume = cut.group(0) if cut and tries <= 3 else ""
            if over() or not datasets or resume:
                continue
            self.op("train", ["train", *datasets, "--epochs", str(self.args.epochs)], bound_s=900)
            if over():
                continue
            self.op("stabilize", ["stabilize", "--seconds", str(self.args.stabilize_s)], bound_s=self.args.stabilize_s * 3 + 120)

    # --- the faults -------------------------------------------------------------------------------
    def breach(self, what: str, detail: str, at_s: float | None = None) -> None:
        at = self.now() if at_s is None else at_s
        near = [f for f in self.faults if f.wall_start and f.wall_start - self.t0 <= at]
        tag = f"{near[-1].kind} {','.join(near[-1].targets)} at {near[-1].wall_start - self.t0:.0f} s" if near else "none"
        b = Breach(what, at, detail, tag)
        self.breaches.append(b)
        self.log(f"[chaos] BREACH {what} at {at:.0f} s (seed {self.args.seed}, fault: {tag}): {detail}")

    def strike(self, f: Fault) -> None:
        f.phase_hz, f.job = self.hz, self.current_job
        for svc in f.targets if f.kind in ("kill", "restart") else []:
            st = json.loads(_run(["docker", "inspect", "-f", "{{json .State}}", self.cid(svc)]).stdout)
            f.started_at[svc] = st.get("StartedAt", "")
        f.wall_start = time.monotonic()
        try:
            if f.kind == "kill":
                self.kill(self.cid(f.targets[0]))
            elif f.kind == "restart":
                _run(["docker", "restart", self.cid(f.targets[0])], timeout_s=120)
            elif f.kind == "pause":
                c = self.cid(f.targets[0])
                _run(["docker", "pause", c])
                time.sleep(f.hold_s)
                _run(["docker", "unpause", c])
            elif f.kind == "partition":
                net = f"{self.project_label}_default"
                ids = [self.cid(s) for s in f.targets]
                cut: list[tuple[str, str]] = []
                try:
                    for svc, c in zip(f.targets, ids):
                        _run(["docker", "network", "disconnect", net, c])
                        cut.append((svc, c))
                    time.sleep(f.hold_s)
                finally:  # whatever failed, nothing stays cut off
                    for svc, c in cut:
                        _run(["docker", "network", "connect", "--alias", svc, net, c], check=False)
            elif f.kind == "fill":
                self.fill(f.hold_s)
        except (StageFailed, OSError, ValueError) as err:
            f.error = str(err)[-300:]
        f.wall_end = time.monotonic()

    def kill(self, cid: str) -> None:
        """SIGKILL of the container's main process, as a crash: the restart policy applies (a
        ``docker kill`` counts as an operator's stop). Signalled from here only where this is
        the engine's own machine and we are root (the PID's cgroup names the container);
        otherwise ``docker kill -s KILL`` (the run then starts it, after 30 s)."""
        pid = int(_run(["docker", "inspect", "-f", "{{.State.Pid}}", cid]).stdout.strip() or 0)
        full = _run(["docker", "inspect", "-f", "{{.Id}}", cid]).stdout.strip()
        try:
            mine = os.geteuid() == 0 and pid > 0 and full in Path(f"/proc/{pid}/cgroup").read_text()
        except OSError:
            mine = False
        if mine:
            os.kill(pid, signal.SIGKILL)
        else:
            _run(["docker", "kill", "-s", "KILL", cid])

    def data_volume(self) -> str:
        """The deployment's data volume, found by its compose labels; refused unless it is the
        size-limited tmpfs of deploy/compose.chaos.yml (a fill must never reach the host's disk)."""
        names = _run(
            [
                "docker",
                "volume",
                "ls",
                "-q",
                "--filter",
                f"label=com.docker.compose.project={self.project_label}",
                "--filter",
                "label=com.docker.compose.volume=grasp-data",
            ]
        ).stdout.split()
        if len(names) != 1:
            raise StageFailed(f"the data volume of {self.project_label} not found ({names})")
        opts = json.loads(_run(["docker", "volume", "inspect", "-f", "{{json .Options}}", names[0]]).stdout) or {}
        if opts.get("type") != "tmpfs" or "size=" not in opts.get("o", ""):
            raise StageFailed(f"{names[0]} is not a size-limited tmpfs ({opts}): not filling it")
        return names[0]

    def fill(self, hold_s: float) -> None:
        """The data volume filled to the brim by a helper container, held, then freed."""
        vol = self.data_volume()
        # unbuffered writes, the file removed in any case: a full volume is never left behind
        script = (
            "import os,time\n"
            "p='/data/.chaos-fill'\n"
            "f=open(p,'wb',buffering=0)\n"
            "try:\n"
            "    try:\n"
            "        while True: f.write(b'\\0'*(1<<20))\n"
            "    except OSError: pass\n"
            f"    time.sleep({hold_s})\n"
            "finally:\n"
            "    os.remove(p); f.close()\n"
        )
        _run(
            [
                "docker",
                "run",
                "--rm",
                "--name",
                f"{self.project_label}-filler",
                "--label",
                f"com.docker.compose.project={self.project_label}",  # so that down's check would see it left
                "-v",
                f"{vol}:/data",
                "grasp-stabilizer-robot:0.1.0",
                "python",
                "-c",
                script,
            ],
            timeout_s=hold_s + 120,
        )

    def supervise(self, f: Fault) -> None:
        """Every container hit back: running (a new start after a kill or restart) and its
        liveliness token on the bus again; the run starts one the policy left down after 30 s; one
        not back after ``--down-limit`` s is a breach."""
        if f.kind == "fill":
            return
        for svc in f.targets:
            tokens = set(HEALTHY) if svc == "router" else ({svc} if svc in TOKENS else set())
            started = False
            while True:
                c = self.cid(svc)
                st = json.loads(_run(["docker", "inspect", "-f", "{{json .State}}", c]).stdout) if c else {}
                running = st.get("Running") and not st.get("Paused") and not st.get("Restarting")
                fresh = f.kind not in ("kill", "restart") or st.get("StartedAt", "") != f.started_at.get(svc, "")
                alive = self.alive() if tokens and running and fresh else set()
                if running and fresh and tokens <= alive:
                    f.recovery[f"{svc}_back_s"] = round(time.monotonic() - f.wall_start, 2)
                    break
                if not st.get("Running") and not st.get("Restarting") and time.monotonic() - f.wall_end > 30 and not started:
                    _run(["docker", "start", c], check=False)
                    self.supervisor_restarts += 1
                    started = True
                if time.monotonic() > f.wall_start + self.args.down_limit:
                    self.breach("stayed_down", f"{svc} not back {self.args.down_limit:.0f} s after {f.kind}")
                    break
                time.sleep(0.5)

    def alive(self) -> set[str]:
        try:
            return set(self.obs.bus.alive(timeout_s=2.0)) if self.obs is not None else set()
        except Exception:  # noqa: BLE001 - the observer's own link may be down (the router)
            return set()

    def fault_clock(self) -> float:
        """Seconds of fault time: the run's time less the quiet spells (a phase change)."""
        quiet = self.quiet_s + (time.monotonic() - self.quiet_since if self.quiet_since else 0.0)
        return time.monotonic() - self.t0 - quiet

    def faults_loop(self) -> None:
        groups: dict[float, list[Fault]] = defaultdict(list)
        for f in self.faults:
            groups[f.at_s].append(f)
        for at_s, same in sorted(groups.items()):
            while not self.stopping.is_set() and (self.quiet_since or self.fault_clock() < at_s):
                self.stopping.wait(0.2)
            if self.stopping.is_set():
                return
            self.striking.set()
            try:
                threads = [threading.Thread(target=self.strike, args=(g,)) for g in same]
                for th in threads:
                    th.start()
                for th in threads:
                    th.join()
                self.log(f"[chaos] {self.now():7.1f} s  " + "; ".join(self.describe(g) for g in same))
                for g in same:
                    if not g.error:  # a strike that did not happen has nothing to come back from
                        self.supervise(g)
            except Exception as err:  # noqa: BLE001 - the schedule goes on; the run reports it
                self.run_errors.append(f"{self.now():.0f} s: {type(err).__name__}: {err}")
                self.log(f"[chaos] the fault schedule hit an error (reported): {err}")
            finally:
                self.striking.clear()

    @staticmethod
    def describe(g: Fault) -> str:
        return (
            f"{g.kind} {','.join(g.targets)}"
            + (f" {g.hold_s:.0f} s" if g.hold_s else "")
            + (f" (during {g.job})" if g.job else "")
            + (f" error: {g.error}" if g.error else "")
        )

    def settled_cycle(self) -> None:
        """With the faults stopped: one collection, training run and trial must each succeed -
        a deployment that merely came back up but no longer works is a breach."""
        n0 = len(self.jobs)
        out = self.op(
            "collect",
            ["collect", "--steps", str(round(self.args.collect_s * self.hz)), "--seed", "999"],
            bound_s=self.args.collect_s * 3 + 120,
        )
        ds = out.strip().splitlines()[-1] if out else ""
        ok = bool(ds) and self.op("train", ["train", ds, "--epochs", str(self.args.epochs)], bound_s=900) is not None
        ok = (
            ok
            and self.op(
                "stabilize", ["stabilize", "--seconds", str(self.args.stabilize_s)], bound_s=self.args.stabilize_s * 3 + 120
            )
            is not None
        )
        for j in self.jobs[n0:]:
            j["settled"] = True
        if not ok:
            self.breach(
                "not_working_after_faults",
                f"{self.hz:g} Hz: {self.jobs[-1]['job']} failed with the faults stopped: {self.jobs[-1].get('error', '')[-300:]}",
            )

    def ask(self, obs: Observer, key: str, msg: Any, within_s: float = 120.0) -> Any:
        """A query the settled deployment must answer; retried while its server is still
        finding the router again after the last fault (a health check lags up to 30 s)."""
        from grasp_stabilizer.shared.runtime.bus import BusError

        deadline = time.monotonic() + within_s
        while True:
            try:
                return obs.bus.query(key, msg, timeout_s=60)
            except BusError as err:
                if time.monotonic() > deadline:
                    raise StageFailed(f"{key}: no answer {within_s:.0f} s after the faults stopped: {err}") from None
                time.sleep(2.0)

    # --- read back ------------------------------------------------------------------------------
    def read_back(self, obs: Observer) -> None:
        """Every dataset the collector reported rows of, and every model seen, read back."""
        from grasp_stabilizer.shared.contracts.msgs import DatasetQuery, ModelQuery
        from grasp_stabilizer.shared.model.dataset import episodes_from_parquet
        from grasp_stabilizer.shared.model.predictive_model import ModelFormatError, read_artifact

        with obs.lock:
            for ds, w in obs.written.items():  # across phases: the most any report said
                self.written[ds] = max(self.written.get(ds, 0), w)
            written = dict(self.written)
            versions = set(obs.versions)
        listed = self.ask(obs, "dataset/list", DatasetQuery()).ids
        for ds in listed:
            try:
                rep = self.ask(obs, "dataset/get", DatasetQuery(dataset_id=ds))
                rows = sum(len(e) for e in episodes_from_parquet(rep.parquet)) if rep.ok else -1
                err = rep.error
            except Exception as e:  # noqa: BLE001
                rows, err = -1, str(e)
            self.rows[ds] = {"reported_written": written.get(ds, 0), "read_back": rows}
            if rows < 0 and written.get(ds, 0) == 0 and "no rows" in err:
                self.rows[ds]["read_back"] = 0  # cut before its first part: nothing was promised of it
            elif rows < 0:
                self.breach("dataset_unreadable", f"{ds}: {err}")
            elif rows < written.get(ds, 0):
                self.breach("rows_lost", f"{ds}: {written[ds]} rows reported written, {rows} read back")
        for ds, w in written.items():
            if ds not in self.rows and w > 0:
                self.rows[ds] = {"reported_written": w, "read_back": 0}
                self.breach("rows_lost", f"{ds}: {w} rows reported written, the dataset is not listed")
        for v in sorted(versions - set(self.models_checked)):
            try:
                rep = self.ask(obs, "model/get", ModelQuery(version=v))
                if not rep.ok:
                    raise ModelFormatError(rep.error)
                read_artifact(rep.artifact, obs.cfg)  # header, every tensor's shape, finite values
                self.models_checked[v] = "ok"
            except Exception as e:  # noqa: BLE001
                self.models_checked[v] = str(e)[-200:]
                self.breach("model_invalid", f"{v}: {e}")

    # --- the whole run ----------------------------------------------------------------------------
    def s_chaos(self) -> str:
        from grasp_stabilizer.shared.contracts.config import build_config
        from grasp_stabilizer.shared.contracts.units import length_model_to_m

        pw = dict(line.split("=", 1) for line in self.env_file.read_text().splitlines() if "=" in line)["GS_PW_OPERATOR"]
        os.environ["GRASP_ZENOH_PASSWORD"] = pw
        self.t0 = time.monotonic()
        faults = self.faults_thread = threading.Thread(target=self.faults_loop, name="chaos-faults", daemon=True)
        threading.Thread(target=self.sample_memory, name="chaos-memory", daemon=True).start()
        phase_s = self.seconds / len(RATES_HZ)
        checks: dict[str, Any] = {}
        for n, hz in enumerate(RATES_HZ):
            self.hz = hz
            if n > 0:
                self.stage(f"{hz:g}hz-up", self.s_up_phase)
            cfg = build_config(
                overrides=[
                    'bus.mode="client"',
                    f'bus.connect=["tcp/127.0.0.1:{self.ports["GS_ROUTER_PORT"]}"]',
                    'bus.user="operator"',
                    "bus.open_retry_s=120",
                    f"control.rate_hz={hz:g}",
                ]
            )
            obs = self.obs = Observer(cfg.bus, cfg).start()
            if self.quiet_since:  # the faults go on once the new phase is watched
                self.quiet_s += time.monotonic() - self.quiet_since
                self.quiet_since = 0.0
            try:
                if n == 0:
                    faults.start()
                self.work_loop(until_fault_s=(n + 1) * phase_s)
                # the phase ends: no new fault until the next one is up; the last strikes settle
                self.quiet_since = time.monotonic()
                while self.striking.is_set():
                    time.sleep(0.5)
                self.log(f"[chaos] {self.now():7.1f} s  {hz:g} Hz phase over; waiting for every service, reading back")
                self.wait_healthy(HEALTHY, self.args.health_timeout)
                try:  # and on the bus: a health check can be up to 30 s behind a partition
                    obs.bus.wait_alive(list(TOKENS), self.args.down_limit)
                except Exception as err:  # noqa: BLE001
                    self.breach("stayed_down", f"not every service on the bus after the phase: {err}")
                self.settled_cycle()
                self.read_back(obs)
                du_m = float(length_model_to_m(cfg.hand_io.max_du_per_step))
                tb, tstats = check_targets(obs, du_m, self.t0)
                wb, wstats = check_watchdog(obs, cfg.hand_io.watchdog_periods, self.t0)
                for b in tb + wb:
                    self.breach(b.what, b.detail, b.at_s)
                spans = [(self.t0 + j["at_s"], self.t0 + j["at_s"] + j["wall_s"], j["job"], j["ok"]) for j in self.jobs]
                for f in self.faults:
                    if f.wall_start and f.phase_hz == hz:
                        f.recovery.update(recovery(f, obs, spans))
                        if f.recovery.get("control_not_back"):
                            self.breach(
                                "control_not_back",
                                f"{self.describe(f)}: hand-IO never accepted a controller's commands again in the phase",
                                f.wall_start - self.t0,
                            )
                checks[f"{hz:g}hz"] = {
                    **tstats,
                    **wstats,
                    "observer_reopens": obs.reopens,
                    "states": len(obs.states),
                    "status_polls": len(obs.status),
                    "poll_errors": dict(obs.poll_errors),
                }
                self.memory[f"{hz:g}hz_end"] = self.mem()
            finally:
                self.obs = None
                obs.close()
        self.stopping.set()
        faults.join(timeout=120)
        self.summary["checks"] = checks
        return self.report()

    def report(self) -> str:
        """The summary's figures, and the verdict: any breach fails the run."""
        done = self.fill_summary()
        counts = self.summary["fault_counts"]
        if self.breaches:
            b = self.breaches[0]
            raise StageFailed(f"{len(self.breaches)} breach(es), first: {b.what} at {b.at_s:.0f} s: {b.detail}")
        return (
            f"{len(done)} faults ({', '.join(f'{k} {v}' for k, v in counts.items())}), 0 breaches; "
            f"jobs {dict(self.summary['job_counts'])}; rows {self.summary['rows_written_total']} written, "
            f"{self.summary['rows_read_back_total']} read back; {len(self.models_checked)} models valid"
        )

    def fill_summary(self) -> list[Fault]:
        done = [f for f in self.faults if f.wall_start]
        counts = Counter(f.kind for f in done)
        rec: dict[str, dict[str, Any]] = {}
        for kind in KINDS:
            groups: dict[str, list[float]] = defaultdict(list)
            for f in (f for f in done if f.kind == kind):
                for k, v in f.recovery.items():
                    groups[k if k in ("control_back_s", "job_on_s", "control_not_back") else "service_back_s"].append(v)
            rec[kind] = {k: summarise(v) for k, v in sorted(groups.items())}
        growth = {}
        for phase in (f"{h:g}hz" for h in RATES_HZ):
            a, b = self.memory.get(f"{phase}_start", {}), self.memory.get(f"{phase}_end", {})
            growth[phase] = {
                k: {"start_mib": a[k], "end_mib": b.get(k), "growth_mib": round(b.get(k, a[k]) - a[k], 1)} for k in a
            }
        jobs = Counter((j["job"], j["ok"]) for j in self.jobs)
        self.summary.update(
            {
                "faults": [asdict(f) for f in done],
                "fault_counts": dict(counts),
                "overlapping": sum(1 for f in done if sum(g.at_s == f.at_s for g in done) > 1),
                "recovery": rec,
                "breaches": [asdict(b) for b in self.breaches],
                "jobs": self.jobs,
                "job_counts": {f"{k}:{'ok' if ok else 'failed'}": v for (k, ok), v in jobs.items()},
                "rows": self.rows,
                "rows_written_total": sum(r["reported_written"] for r in self.rows.values()),
                "rows_read_back_total": sum(max(r["read_back"], 0) for r in self.rows.values()),
                "models_checked": self.models_checked,
                "memory": growth,
                "memory_timeline_mib": self.memory_timeline,
                "supervisor_restarts": self.supervisor_restarts,
                "run_errors": self.run_errors,
                "restart_by": "the restart policy (unless-stopped); the run starts a container only if it is still down 30 s after its fault",
            }
        )
        return done

    def run(self) -> int:  # type: ignore[override]
        out_dir = Path(self.args.report).parent
        out_dir.mkdir(parents=True, exist_ok=True)
        (ROOT / "runs" / "deploy-test").mkdir(parents=True, exist_ok=True)
        t_all = time.monotonic()
        engine = docker_engine(self.args.start_engine, self.log)
        if engine is False:
            self.log("[chaos] skipped: no Docker engine (install docker.io and start dockerd, or run where one runs)")
            return 0
        self.log(
            f"[chaos] engine   ok (project {self.project}, seed {self.args.seed}, {self.args.chaos:g} min, {len(self.faults)} faults scheduled)"
        )
        busy = self.in_use()
        if busy:  # never strike, clean up or bring down another run's containers
            self.log(f"[chaos] refused: {busy}")
            return 1
        up, rc = False, 0

        def interrupted(signum: int, _frame: Any) -> None:
            self.stopping.set()  # the loops end; the main thread unwinds to the clean-up
            raise KeyboardInterrupt(signal.Signals(signum).name)

        signal.signal(signal.SIGINT, interrupted)
        signal.signal(signal.SIGTERM, interrupted)
        try:
            self.compose = compose_command(self.args.compose)
            self.stage("secrets", self.s_secrets)
            self.stage("build", self.s_build)
            up = True
            self.hz = RATES_HZ[0]
            self.stage("5hz-up", self.s_up_phase)
            self.stage("chaos", self.s_chaos)
        except StageFailed:
            rc = 1
            if up:
                self._dump_logs()
        except Exception as err:  # noqa: BLE001 - a fault of the run itself: reported, and still cleaned up
            rc = 1
            self.summary["error"] = f"{type(err).__name__}: {err}"
            self.log(f"[chaos] FAILED: {type(err).__name__}: {err}")
            if up:
                self._dump_logs()
        except KeyboardInterrupt as sig:
            rc = 130
            self.stopping.set()
            self.log(f"[chaos] interrupted ({sig}): the faults stop, the deployment comes down")
        finally:
            self.stopping.set()
            if self.faults_thread is not None:  # a strike in flight ends (a pause, a partition, a fill) first
                self.faults_thread.join(timeout=240)
            if up:  # only what this run started: an interrupted fill, an interrupted pause
                _run(["docker", "rm", "-f", f"{self.project_label}-filler"], check=False)
                label = f"label=com.docker.compose.project={self.project_label}"
                for c in _run(["docker", "ps", "-q", "--filter", label, "--filter", "status=paused"], check=False).stdout.split():
                    _run(["docker", "unpause", c], check=False)  # down must be able to stop it
            if up:
                try:
                    self.stage("down", self.s_down)
                except StageFailed:
                    rc = rc or 1
            if not isinstance(engine, bool):
                engine.terminate()
            import shutil

            shutil.rmtree(self.work, ignore_errors=True)
        if "fault_counts" not in self.summary:
            self.fill_summary()  # a run cut short still reports what it saw
        self.summary["wall_s"] = round(time.monotonic() - t_all, 1)
        self.summary["ok"] = rc == 0
        Path(self.args.report).write_text(json.dumps(self.summary, indent=2, default=str))
        self.log(f"[chaos] {'passed' if rc == 0 else 'FAILED'} in {self.summary['wall_s']:.0f} s; report {self.args.report}")
        return rc


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument(
        "--chaos", type=float, default=0.0, metavar="MINUTES", help="keep the deployment under faults this long (make chaos-test)"
    )
    ap.add_argument("--seed", type=int, default=0, help="seed of the fault schedule (the same seed replays it)")
    ap.add_argument("--data-mb", type=int, default=256, help="size of the chaos run's data volume, MB")
    ap.add_argument("--down-limit", type=float, default=120.0, help="s a container may take to be back after its fault")
    ap.add_argument("--collect-s", type=float, default=60.0, help="s of each collection")
    ap.add_argument("--epochs", type=int, default=40, help="epochs of each training run")
    ap.add_argument("--stabilize-s", type=float, default=45.0, help="s of each stabilized trial")
    ap.add_argument("--report", default=str(ROOT / "runs" / "chaos" / "report.json"), help="the report's path")


def main(argv: list[str] | None = None) -> int:
    """``grasp-stabilizer deploy-test --chaos MINUTES [...]``: deploy-test's options and these."""
    ap = deploy_test_parser()
    add_arguments(ap)
    args = ap.parse_args(argv)
    if args.chaos <= 0:
        return DeployTest(args).run()
    args.project = args.project if args.project != "gs-deploy-test" else "gs-chaos"
    return ChaosRun(args).run()

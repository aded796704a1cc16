"""Driving a running system: start the services as processes, and a client that collects, trains
and runs trials over the bus. Used by the CLI (``up``, ``collect``, ``train``, ``stabilize``,
``demo``) and by the end-to-end tests."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from grasp_stabilizer.shared.bus import BusError, ZenohBus
from grasp_stabilizer.shared.config import TASK_SEARCH_MAX_RECORDINGS, Config, build_config, save_config, with_overrides
from grasp_stabilizer.shared.evaluation import KEEP_S, mark_key, marks_within, tension_figures_n, trial_steps
from grasp_stabilizer.shared.keys import SERVICES
from grasp_stabilizer.shared.losses import l_eval, l_eval_ma_at
from grasp_stabilizer.shared.msgs import (
    CollectRequest,
    Command,
    ControlRequest,
    HandState,
    OptimizerControl,
    OptimizerQuery,
    OptimizerStats,
    Progress,
    SimRequest,
    SimTruth,
    TrainRequest,
)
from grasp_stabilizer.shared.units import tension_model_to_n


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def listen_port(taken: tuple[int, ...] | list[int] = ()) -> int:
    """A free port for a service to listen on, below Linux's ephemeral range (32768-60999): a port
    from :func:`free_port` lies in that range, and between choosing it and the service binding it,
    any process's outgoing connection may be given it (the service then fails: address in use)."""
    import random

    rng = random.Random()
    for _ in range(200):
        port = rng.randrange(20000, 32768)
        if port in taken:
            continue
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        return port
    return free_port()  # pragma: no cover - everything below the range taken


@dataclass
class Launch:
    """Processes of a running system, and the bus overrides a client needs to join it."""

    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    client_overrides: dict[str, Any] = field(default_factory=dict)
    config: Config | None = None  # the resolved config every process was started from
    logs: Path | None = None
    killed: list[str] = field(default_factory=list)  # processes that ignored SIGINT and were killed
    argv: dict[str, list[str]] = field(default_factory=dict)
    restarts: dict[str, int] = field(default_factory=dict)
    _spawn: Callable[[str, list[str]], None] | None = None

    def dead(self) -> list[str]:
        """The processes that have exited."""
        return [n for n, p in self.procs.items() if p.poll() is not None]

    def revive(self) -> list[str]:
        """Start again, with the same arguments, every process that has exited; their names.
        (The caller waits for their liveliness tokens.)"""
        names = self.dead()
        for name in names:
            assert self._spawn is not None
            self._spawn(name, self.argv[name])
            self.restarts[name] = self.restarts.get(name, 0) + 1
        return names

    def stop(self, timeout_s: float = 10.0) -> None:
        """SIGINT to the services, then to the router (so that their last words still have a
        route); SIGKILL whatever is left after ``timeout_s`` (named in ``killed``)."""
        services = [n for n in self.procs if n != "router"]
        for group in (services, ["router"] if "router" in self.procs else []):
            for name in group:
                p = self.procs[name]
                if p.poll() is None:
                    try:
                        os.killpg(p.pid, signal.SIGINT)
                    except ProcessLookupError:
                        pass
            deadline = time.monotonic() + timeout_s
            for name in group:
                p = self.procs[name]
                try:
                    p.wait(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    self.killed.append(name)
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()

    def __enter__(self) -> "Launch":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _stop_with_parent() -> None:
    """In the child before exec (Linux): SIGINT when the launching process dies, so that a killed
    experiment or test never leaves services behind. Elsewhere a no-op."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGINT))  # PR_SET_PDEATHSIG
        except OSError:
            pass


def launch(
    base: Config | dict[str, Any] | None = None,
    services: tuple[str, ...] = SERVICES,
    topology: str = "peer",
    log_dir: str | Path | None = None,
    per_service: dict[str, dict[str, Any]] | None = None,
    router_endpoint: str | None = None,
    router_args: list[str] | None = None,
    env_of: dict[str, dict[str, str]] | None = None,
    prefix_of: dict[str, list[str]] | None = None,
    hands: tuple[str, ...] = (),
) -> Launch:
    """Start ``services`` as their own processes on loopback.

    ``hands``: several hands (hand ids, see :func:`hand_ids`): the robot-side services (sim_hand,
    hand_io) run once per hand, each under its own ``bus.hand_id`` (process ``sim_hand`` for the
    first hand, ``sim_hand@<hand_id>`` for the others), and the optimizer serves them all
    (``optimizer.hands``); the rest run once, for the first hand (where models come from).

    ``topology="peer"``: every process listens on its own free port and connects to all the others
    (peers do not relay for each other). ``"router"``: a router process, every service a client.
    ``router_args``: more arguments for the router (e.g. ``--config deploy/zenoh/router.json5``);
    ``env_of``: extra environment per process (a password); ``prefix_of``: a command to run a
    process under (e.g. ``ip netns exec robot``).
    """
    # one config path: the resolved config, with each process's bus settings, goes to that
    # process as one file (--config); nothing travels as a second set of overrides
    cfg = base if isinstance(base, Config) else build_config(overrides=dict(base or {}))
    out = Launch(config=cfg)
    processes = _processes(services, hands)
    log_path = Path(log_dir) if log_dir else None
    if log_path:
        log_path.mkdir(parents=True, exist_ok=True)
        out.logs = log_path
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}

    def spawn(name: str, argv: list[str]) -> None:
        out.argv[name] = argv
        stdout = open(log_path / f"{name}.log", "a") if log_path else subprocess.DEVNULL
        full = [*(prefix_of or {}).get(name, []), *argv]
        # a new session per process: its group can be signalled without touching ours; and it is
        # told to stop (SIGINT: its orderly shutdown) if this process dies without stopping it
        out.procs[name] = subprocess.Popen(
            full,
            stdout=stdout,
            stderr=subprocess.STDOUT,
            env={**env, **(env_of or {}).get(name, {})},
            start_new_session=True,
            preexec_fn=_stop_with_parent,
        )

    out._spawn = spawn
    if topology == "router":
        ep = router_endpoint or f"tcp/127.0.0.1:{listen_port()}"
        rt = (
            ["--realtime-priority", str(cfg.control.realtime_priority)] if cfg.control.realtime_priority else []
        )  # on the control path
        spawn("router", [sys.executable, "-m", "grasp_stabilizer.shared.router", "--listen", ep, *rt, *(router_args or [])])
        bus_of = lambda name: {"bus.mode": "client", "bus.connect": [ep], "bus.listen": []}  # noqa: E731
        out.client_overrides = {"bus.mode": "client", "bus.connect": [ep]}
    else:
        procs = [*(p for p, _, _ in processes), "client"]
        ports: list[int] = []
        while len(ports) < len(procs):
            ports.append(listen_port(ports))
        eps = {proc: f"tcp/127.0.0.1:{port}" for proc, port in zip(procs, ports)}
        bus_of = lambda name: {
            "bus.mode": "peer",
            "bus.listen": [eps[name]],
            "bus.connect": [e for n, e in eps.items() if n != name],
        }  # noqa: E731
        out.client_overrides = bus_of("client")
    conf_dir = (log_path or Path(tempfile.mkdtemp(prefix="grasp-config-"))) / "config"
    for proc, service, over in processes:
        path = save_config(
            with_overrides(cfg, {**over, **bus_of(proc), **(per_service or {}).get(proc, {})}), conf_dir / f"{proc}.json"
        )
        spawn(proc, [sys.executable, "-m", f"grasp_stabilizer.services.{service}", "--config", str(path)])
    return out


#: The services that run once per hand, on the robot side of each (the rest serve every hand).
PER_HAND = ("sim_hand", "hand_io")


def hand_ids(first: str, n: int) -> tuple[str, ...]:
    """``n`` hand ids numbered from ``first``'s stem: ``hand0`` -> hand0, hand1, ...; ``left`` ->
    left, left1, left2, ..."""
    if n < 1:
        raise ValueError(f"at least one hand, got {n}")
    stem = first.rstrip("0123456789")
    base = int(first[len(stem) :]) if first != stem else 0
    return (first, *(f"{stem}{base + k}" for k in range(1, n)))


def hand_clients(
    launch_: Launch, hands: tuple[str, ...], services: tuple[str, ...] = SERVICES, timeout_s: float = 60.0
) -> dict[str, "SystemClient"]:
    """One client per hand of a multi-hand launch, each returned once the services it sees are up
    (on a hand's own keys: its sim_hand and hand_io, and the optimizer; on the first hand's: all)."""
    clients: dict[str, SystemClient] = {}
    try:
        for k, h in enumerate(hands):
            # peers: only the first client listens on the launch's client endpoint (one port, one
            # listener); the others connect out
            assert launch_.config is not None
            over = {**launch_.client_overrides, "bus.hand_id": h, **({"bus.listen": []} if k > 0 else {})}
            c = clients[h] = SystemClient(with_overrides(launch_.config, over))
            c.wait_up(services if k == 0 else tuple(n for n in services if n in (*PER_HAND, "optimizer")), timeout_s)
    except BaseException:
        for c in clients.values():
            c.close()
        raise
    return clients


def _processes(services: tuple[str, ...], hands: tuple[str, ...]) -> list[tuple[str, str, dict[str, Any]]]:
    """(process name, service, config overrides) of every process of a launch."""
    if len(hands) <= 1:
        return [(n, n, {"bus.hand_id": hands[0]} if hands else {}) for n in services]
    out: list[tuple[str, str, dict[str, Any]]] = []
    for n in services:
        if n in PER_HAND:
            # simulated hands on one machine tick at staggered phases (sim_hand.clock_phase)
            out += [
                (
                    n if k == 0 else f"{n}@{h}",
                    n,
                    {"bus.hand_id": h, **({"sim_hand.clock_phase": k / len(hands)} if n == "sim_hand" else {})},
                )
                for k, h in enumerate(hands)
            ]
        else:
            out.append((n, n, {"bus.hand_id": hands[0], **({"optimizer.hands": list(hands)} if n == "optimizer" else {})}))
    return out


class TrialFailed(RuntimeError):
    """A trial could not run to its end (a service died, the simulation diverged, it stalled)."""


class _LEvalSeries:
    """What a trial's L_eval series answers: its 2 s average at a mark."""

    l_eval: np.ndarray

    def l_eval_ma_at(self, seconds: float, rate_hz: float) -> float:
        return l_eval_ma_at(self.l_eval, seconds, rate_hz)


def summed_tension_n(states: list[HandState], n_muscles: int) -> np.ndarray:
    """The summed muscle tension of each state, N (the grip effort)."""
    return np.array([float(np.sum(tension_model_to_n(np.array(r.s[:n_muscles])))) for r in states])


@dataclass
class TrialFigures(_LEvalSeries):
    """A trial seen from the bus: L_eval per step, the commands, ground truth."""

    l_eval: np.ndarray
    u: np.ndarray
    steps: list[int]
    truth: dict[str, Any]
    command_steps_ok: bool
    model_versions: set[str]
    tool_slide_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))  # ground truth per step of the trial
    tool_rot_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    opt_ms: list[float] = field(default_factory=list)  # the optimiser's time per step, when it commanded
    phase_rad: list[float | None] = field(default_factory=list)  # the task motion's phase per step (ground truth)
    tension_n: np.ndarray = field(default_factory=lambda: np.zeros(0))  # summed muscle tension per step, N
    pred_error: list[tuple[int, float, float]] = field(default_factory=list)  # (step, 1 step ahead, T ahead): the model's error
    version_per_step: list[str] = field(default_factory=list)  # the model behind each step's command (online adaptation swaps it)
    commands: list[list[float] | None] = field(
        default_factory=list
    )  # the controller's command answering each step (None: none came)
    effort_tension_n: np.ndarray = field(
        default_factory=lambda: np.zeros(0)
    )  # summed tension per step over all controlled steps (pre-roll included), N
    load_n: np.ndarray = field(
        default_factory=lambda: np.zeros(0)
    )  # the tool's load on the hand over the trial, every load_dt_s (ground truth)
    load_tension_n: np.ndarray = field(
        default_factory=lambda: np.zeros(0)
    )  # the summed tension at the same samples (no sensor noise)
    load_dt_s: float = 0.0
    plan_steps: int = 0  # steps answered by a controller that takes the arm's plan ...
    plan_fallbacks: int = 0  # ... of which without a fresh plan


#: How long a client waits for the liveliness history of the running services, s.
HISTORY_WAIT_S = 10.0


class SystemClient:
    """The operator's side of a running system."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.bus = ZenohBus(cfg.bus)
        self._progress: dict[str, Progress] = {}
        self._pcv = threading.Condition()
        self._up: set[str] = set()
        # tokens seen withdrawn, per service: "went away" means withdrawn since a job began, not
        # "not yet seen" (the subscriber's history of present tokens arrives asynchronously, and
        # through a router it can come after a quick first reply)
        self._downs: Counter[str] = Counter()
        self.bus.subscribe("collect/progress", self._on_progress)
        self.bus.subscribe("train/progress", self._on_progress)
        self.bus.watch_alive(self._on_alive)

    def close(self) -> None:
        self.bus.close()

    def _on_alive(self, service: str, up: bool) -> None:
        with self._pcv:
            (self._up.add if up else self._up.discard)(service)
            if not up:
                self._downs[service] += 1
            self._pcv.notify_all()

    def _on_progress(self, p: Progress) -> None:
        with self._pcv:
            self._progress[p.job] = p
            self._pcv.notify_all()

    def wait_up(self, services: tuple[str, ...] = SERVICES, timeout_s: float = 60.0) -> None:
        self.bus.wait_alive(list(services), timeout_s)

    def wait_gone(self, services: tuple[str, ...], timeout_s: float = 30.0) -> None:
        """Until none of ``services`` has its liveliness token up (a killed process's token can
        outlive it briefly: wait for this before waiting for its successor to come up)."""
        with self._pcv:
            if not self._pcv.wait_for(lambda: not (set(services) & self._up), timeout=timeout_s):
                raise TimeoutError(f"{', '.join(sorted(set(services) & self._up))} still up after {timeout_s} s")

    def wait_job(
        self, job: str, on_progress: Callable[[Progress], None] | None = None, timeout_s: float = 3600, needs: str | None = None
    ) -> Progress:
        """Until ``job`` reports finished; :class:`BusError` if it failed, or if the service
        ``needs`` (the one running it) loses its liveliness token meanwhile."""
        deadline = time.monotonic() + timeout_s
        seen = -1
        with self._pcv:
            downs0 = self._downs[needs] if needs is not None else 0
            while True:
                p = self._progress.get(job)
                if p is not None and p.done != seen:
                    seen = p.done
                    if on_progress:
                        on_progress(p)
                if p is not None and p.finished:
                    if p.error:
                        raise BusError(f"{job} failed: {p.error}")
                    return p
                if needs is not None and needs not in self._up and self._downs[needs] > downs0:
                    raise BusError(f"{job}: the {needs} service went away")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"{job} did not finish within {timeout_s} s")
                self._pcv.wait(timeout=min(left, 1.0))

    def sim(self, op: str, **kw: Any) -> Any:
        rep = self.bus.query("sim/control", SimRequest(op=op, **kw), timeout_s=60.0)  # type: ignore[arg-type]
        if not rep.ok:
            raise BusError(rep.error)
        return rep

    def reset(self, seed: int, task: str | None = None, tool: dict[str, float] | None = None) -> Any:
        """Re-grasp the simulated hand and return once hand-IO has published the new grasp.

        Without the wait, whatever is asked of hand-IO next (a mode switch, an s_keep capture) could
        reach it before or after the new grasp's first reading, and the run would start one step
        earlier or later depending on timing.
        """
        episodes: set[int] = set()
        ecv = threading.Condition()

        def on_state(st: HandState) -> None:
            with ecv:
                episodes.add(st.episode)
                ecv.notify_all()

        sub = self.bus.subscribe("hand/state", on_state)
        try:
            rep = self.sim("reset", seed=seed, task=task, tool=tool or {})
            with ecv:
                if not ecv.wait_for(lambda: rep.episode in episodes, timeout=30.0):
                    raise TimeoutError(f"hand-IO never published the re-grasp (episode {rep.episode})")
        finally:
            sub.undeclare()
        return rep

    def collect_during_task(
        self, episodes: int, steps: int, seed: int, task: str, tool: dict[str, float] | None = None, name: str = ""
    ) -> list[str]:
        """Search while the task motion runs (simulator only): per recording a fresh grasp, the motion
        started, then a ``during_task`` recording that ends at ``steps`` or when the grip is lost;
        every recording its own dataset, so no training window spans a re-grasp.

        It records until ``episodes * steps`` rows are in (at most ``TASK_SEARCH_MAX_RECORDINGS``
        times ``episodes`` recordings): a search that loses the grip early is the data that shows
        what loses it, and ending the episode there would leave a tool that is lost easily (the
        broom: 15-58 rows a recording) with a fifth of the task data of one that is not."""
        ids: list[str] = []
        rows = 0
        for e in range(TASK_SEARCH_MAX_RECORDINGS * episodes):  # noqa: B007 - e names the recording's seed
            if rows >= episodes * steps:
                break
            sim_seed = seed * 1000 + 500 + e
            self.control(op="set_mode", mode="hold")
            self.reset(seed=sim_seed, task=task, tool=tool)
            self.sim("start_task")
            ds, n = self.collect_rows(steps, mode="variable", seed=sim_seed, tool=name or task, during_task=True)
            ids.append(ds)
            rows += n
        self.control(op="set_mode", mode="hold")
        return ids

    def control(self, **kw: Any) -> Any:
        rep = self.bus.query("hand/control", ControlRequest(**kw), timeout_s=60.0)
        if not rep.ok:
            raise BusError(rep.error)
        return rep

    def collect(self, steps: int, **kw: Any) -> str:
        """Record ``steps`` states of a search (``mode``) on the hand; returns the dataset's id."""
        return self.collect_rows(steps, **kw)[0]

    def collect_rows(
        self,
        steps: int,
        mode: str = "variable",
        seed: int = 0,
        dataset_id: str = "",
        tool: str = "",
        on_progress: Callable[[Progress], None] | None = None,
        resume: bool = False,
        during_task: bool = False,
    ) -> tuple[str, int]:
        """:meth:`collect`, and how many rows the recording holds (fewer than ``steps`` when a
        search during the task lost the grip)."""
        rep = self.bus.query(
            "collect",
            CollectRequest(
                steps=steps,
                mode=mode,
                seed=seed,
                dataset_id=dataset_id,
                tool=tool,
                resume=resume,  # type: ignore[arg-type]
                during_task=during_task,
            ),
        )
        if not rep.ok:
            raise BusError(rep.error)
        done = self.wait_job(rep.dataset_id, on_progress, needs="search_collector")
        return rep.dataset_id, done.done

    def train(
        self,
        dataset_ids: list[str],
        epochs: int | None = None,
        on_progress: Callable[[Progress], None] | None = None,
        seed: int | None = None,
        plan_features: list[str] | None = None,
    ) -> str:
        rep = self.bus.query(
            "train", TrainRequest(dataset_ids=dataset_ids, epochs=epochs, seed=seed, plan_features=plan_features), timeout_s=60.0
        )
        if not rep.ok:
            raise BusError(rep.error)
        return self.wait_job(rep.run_id, on_progress, needs="trainer").result

    def optimizer_status(self) -> Any:
        return self.bus.query("optimizer/status", OptimizerQuery(), timeout_s=5.0)

    def wait_model(self, version: str, timeout_s: float = 60.0) -> None:
        """Until the optimizer uses ``version`` (it fetches on announcement, or when told to)."""
        deadline = time.monotonic() + timeout_s
        while (st := self.optimizer_status()).model_version != version:
            if version in st.error:
                raise BusError(f"the optimizer cannot use model {version}: {st.error}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"optimizer did not load model {version} within {timeout_s} s")
            time.sleep(0.05)

    def wait_model_any(self, timeout_s: float = 60.0) -> str:
        """Until the optimizer has some model; its version."""
        deadline = time.monotonic() + timeout_s
        while not (st := self.optimizer_status()).model_version:
            if time.monotonic() > deadline:
                raise TimeoutError(f"optimizer has no model after {timeout_s} s" + (f" ({st.error})" if st.error else ""))
            time.sleep(0.05)
        return st.model_version

    def configure_optimizer(
        self,
        algorithm: str | None = None,
        model_version: str | None = None,
        seed: int | None = None,
        settings: dict[str, float] | None = None,
    ) -> Any:
        """Pick the optimizer's algorithm, model, seed and the controller's config overrides
        (``settings``: a condition's parameter; ``{}`` clears them); returns once the model is in use."""
        rep = self.bus.query(
            "optimizer/control",
            OptimizerControl(
                algorithm=algorithm,
                model_version=model_version,
                seed=seed,  # type: ignore[arg-type]
                settings=settings,
            ),
            timeout_s=10.0,
        )
        if not rep.ok:
            raise BusError(rep.error)
        if model_version is not None:
            self.wait_model(model_version)
        return rep

    def has_simulator(self) -> bool:
        """Whether a simulated hand answers (``sim_hand``'s token): only then are re-grasps, the
        task motion and ground truth there; a real hand has none of them."""
        # From the liveliness watcher's history, not a liveliness query: a query sent right after
        # the session opened, with its subscribers, was answered empty through a router (seen in the
        # compose deployment: the simulator was taken for a real hand). The present tokens come
        # in one batch, so once hand_io's is there, a missing sim_hand's means there is none.
        with self._pcv:
            self._pcv.wait_for(lambda: "hand_io" in self._up, timeout=HISTORY_WAIT_S)
            self._pcv.wait_for(lambda: "sim_hand" in self._up, timeout=0.5)
            return "sim_hand" in self._up

    def hand_trial(
        self, steps: int, controller: str = "optimizer", keep_s: float = KEEP_S, stall_s: float = 20.0
    ) -> HandTrialFigures:
        """Stabilize a real hand (no simulator): hold, capture ``s_keep`` from the grasp as it is,
        hand control to ``controller`` for ``steps`` states, hold again. The operator starts the
        tool use; figures come from the hand state alone (L_eval, tensions, hand-IO's counters)."""
        self.control(op="set_mode", mode="hold")
        keep = self.control(op="capture_keep", keep_s=keep_s)
        s_keep = np.array(keep.s_keep)
        rows: list[HandState] = []
        cmds: list[Command] = []
        cv = threading.Condition()

        def on_state(st: HandState) -> None:
            if st.mode == "stabilize" and st.controller == controller:
                with cv:
                    rows.append(st)
                    cv.notify_all()

        subs = [self.bus.subscribe("hand/state", on_state), self.bus.subscribe("hand/command", cmds.append)]
        try:
            self.control(op="set_mode", mode="stabilize", controller=controller)
            with cv:
                while len(rows) < steps:
                    n = len(rows)
                    if not cv.wait_for(lambda: len(rows) > n, timeout=stall_s):
                        raise TrialFailed(
                            f"no hand state for {stall_s:.0f} s after {len(rows)} of {steps} steps "
                            f"({self.control(op='status').driver_error or 'is hand_io running?'})"
                        )
            status = self.control(op="status")
        finally:
            self.control(op="set_mode", mode="hold")
            for sub in subs:
                sub.undeclare()
        rows = rows[:steps]
        le = np.array([l_eval(np.array(r.s), s_keep, self.cfg.stabilizer.c_loss) for r in rows])
        tension = summed_tension_n(rows, self.cfg.hand.n_muscles)
        versions = {c.model_version for c in cmds if c.controller == controller}
        return HandTrialFigures(
            le, np.array([r.u_applied for r in rows]), [r.step for r in rows], tension, status.counters, versions
        )

    def trial(
        self,
        steps: int,
        controller: str,
        seed: int,
        task: str | None = None,
        tool: dict[str, float] | None = None,
        stall_s: float = 20.0,
        pre_roll_steps: int = 0,
    ) -> TrialFigures:
        """Re-grasp, capture s_keep, start the task, run ``steps`` under ``controller``.

        ``pre_roll_steps``: control runs from the grasp that many steps before the task motion
        starts (the simulator starts it on that step: deterministic in lockstep); the figures are
        of the ``steps`` from the motion's start.

        ``controller="feedforward"``: this client answers every state with u = 0 (so the lockstep
        hand runs at full speed); ``"optimizer"``: the optimizer service commands. Raises
        :class:`TrialFailed` as soon as the simulation reports a failure, a service the trial
        needs loses its liveliness token, or no new state arrives for ``stall_s``.
        """
        needs = ("sim_hand", "hand_io") + (("optimizer",) if controller == "optimizer" else ())
        with self._pcv:
            downs0 = {n: self._downs[n] for n in needs}
        self.control(op="set_mode", mode="hold")
        self.reset(seed=seed, task=task, tool=tool)
        keep = self.control(op="capture_keep", keep_s=KEEP_S)
        s_keep = np.array(keep.s_keep)
        rows: list[HandState] = []
        cmds: list[Command] = []
        opt_ms: list[float] = []
        pred: list[tuple[int, float, float]] = []  # (step, error 1 step ahead, T steps ahead) from the optimizer
        done = threading.Event()
        own = controller == "feedforward"
        cv = threading.Condition()
        failure: list[str] = []
        truths: dict[int, SimTruth] = {}

        def on_state(st: HandState) -> None:
            if st.mode != "stabilize" or done.is_set():
                return
            with cv:
                rows.append(st)
                cv.notify_all()
            if own:
                self.bus.publish(
                    "hand/command", Command(step=st.step, controller="feedforward", u=[0.0] * self.cfg.hand.n_muscles)
                )
            if len(rows) >= pre_roll_steps + steps:
                done.set()

        def on_cmd(c: Command) -> None:
            # kept after the last state too: the command answering the last-but-one state reaches
            # this subscriber on its own path, and may come after the state it caused
            with cv:
                cmds.append(c)
                cv.notify_all()

        plan_use = [0, 0]

        def on_stats(s: OptimizerStats) -> None:
            if not done.is_set():
                opt_ms.append(s.opt_ms)
                if s.plan_fallback is not None:
                    plan_use[0] += 1
                    plan_use[1] += int(s.plan_fallback)
                if s.pred_error_1 is not None and s.pred_error_T is not None:
                    pred.append((s.step, s.pred_error_1, s.pred_error_T))

        def on_truth(t: SimTruth) -> None:
            with cv:
                truths[t.step] = t
                if t.error and not failure:
                    failure.append(f"simulation failed at step {t.step}: {t.error}")
                cv.notify_all()

        subs = [
            self.bus.subscribe("hand/state", on_state),
            self.bus.subscribe("hand/command", on_cmd),
            self.bus.subscribe("sim/truth", on_truth),
            self.bus.subscribe("optimizer/stats", on_stats),
        ]
        try:
            if pre_roll_steps > 0:
                # the hand holds at step keep.step; the first controlled state is the next one
                self.sim("start_task", at_step=keep.step + pre_roll_steps)
            else:
                self.sim("start_task")
            self.control(op="set_mode", mode="stabilize", controller=controller)
            with cv:
                last_n, last_t = -1, time.monotonic()
                while not done.is_set():
                    if failure:
                        raise TrialFailed(failure[0])
                    with self._pcv:
                        gone = [n for n in needs if n not in self._up and self._downs[n] > downs0[n]]
                    if gone:
                        raise TrialFailed(f"service {', '.join(gone)} went away after {len(rows)} of {steps} steps")
                    if len(rows) != last_n:
                        last_n, last_t = len(rows), time.monotonic()
                    elif time.monotonic() - last_t > stall_s:
                        raise TrialFailed(f"trial stalled after {len(rows)} of {steps} steps (no new state for {stall_s:.0f} s)")
                    cv.wait(timeout=0.25)
            self.control(op="set_mode", mode="hold")
            controlled = rows[: pre_roll_steps + steps]  # all the time the controller was in charge: its effort
            rows = rows[pre_roll_steps : pre_roll_steps + steps]  # from the task motion's start
            # ground truth at the trial's last step, not whenever the hold landed
            last = rows[-1].step
            with cv:
                if not cv.wait_for(lambda: last in truths, timeout=10.0):
                    raise TrialFailed(f"no ground truth for step {last}")
                if failure:
                    raise TrialFailed(failure[0])
            answered = {r.step for r in rows[1:-1]}
            with cv:  # every controlled step's command, or as many as come within a few seconds
                cv.wait_for(lambda: answered <= {c.step for c in cmds if c.controller == controller}, timeout=5.0)
                mine = [c for c in cmds if c.controller == controller and c.step < last]  # the trial's, not the hold's
            truth = truths[last].model_dump()
            missing = [r.step for r in rows if r.step not in truths]
            if missing:
                raise TrialFailed(f"no ground truth for {len(missing)} steps (first {missing[0]})")
            slide = np.array([truths[r.step].tool_slide_mm for r in rows])
            rot = np.array([truths[r.step].tool_rot_deg for r in rows])
            phase = [truths[r.step].phase_rad for r in rows]
            # the load samples of the trial's periods: reading k's truth holds the period ending at k
            load = np.concatenate([truths[r.step].load_n for r in rows[1:]]) if len(rows) > 1 else np.zeros(0)
            load_t = np.concatenate([truths[r.step].tension_n for r in rows[1:]]) if len(rows) > 1 else np.zeros(0)
            load_dt = truths[last].load_dt_s
        finally:
            for sub in subs:
                sub.undeclare()
        c_loss = self.cfg.stabilizer.c_loss
        le = np.array([l_eval(np.array(r.s), s_keep, c_loss) for r in rows])
        by_step = {c.step for c in mine}
        ok = all(r.step in by_step for r in rows[1:-1])  # every step answered by a command naming it
        versions = {c.model_version for c in mine}
        by_version = {c.step: c.model_version for c in mine}
        tension = summed_tension_n(rows, self.cfg.hand.n_muscles)
        by_u = {c.step: list(c.u) for c in mine}
        return TrialFigures(
            le,
            np.array([r.u_applied for r in rows]),
            [r.step for r in rows],
            truth,
            ok,
            versions,
            slide,
            rot,
            opt_ms if not own else [],
            phase,
            tension,
            [p for p in pred if p[0] >= rows[0].step],
            [by_version.get(r.step, "") for r in rows],
            [by_u.get(r.step) for r in rows],
            summed_tension_n(controlled, self.cfg.hand.n_muscles),
            load,
            load_t,
            load_dt,
            plan_use[0],
            plan_use[1],
        )


@dataclass
class HandTrialFigures(_LEvalSeries):
    """A stabilized run on a hand without a simulator: what the hand state alone tells."""

    l_eval: np.ndarray
    u: np.ndarray
    steps: list[int]
    tension_n: np.ndarray  # summed muscle tension per step, N
    counters: dict[str, int]
    model_versions: set[str]


def client_config(launch_: Launch, base: Config | dict[str, Any] | None = None) -> Config:
    """The config of a client joining ``launch_``: its config (or ``base``) with the client's bus settings."""
    cfg = base if isinstance(base, Config) else (build_config(overrides=dict(base)) if base else launch_.config)
    assert cfg is not None
    return with_overrides(cfg, launch_.client_overrides)


def run_demo(
    cfg: Config,
    seed: int = 0,
    episodes: int = 5,
    episode_steps: int = 180,
    trial_seconds: float = 60.0,
    epochs: int | None = None,
    log: Callable[[str], None] = print,
    on_progress: Callable[[str, Progress], None] | None = None,
    log_dir: str | Path | None = None,
    topology: str = "peer",
    record: str | Path | None = None,
    viewer: str | None = None,
    pre_roll_s: float = 3.0,
) -> dict[str, Any]:
    """The whole story over the bus, each service its own process (lockstep clock): search, train,
    search during the task and train again, then the task with feedforward only (``none``), the
    paper's stabilizer and the adaptive one (online fine-tunes), control running ``pre_roll_s``
    before the motion.

    ``record``: write the run's Rerun recording there (every service's part, merged at the end);
    ``viewer``: also stream it live to a Rerun viewer at that URL.
    """
    from grasp_stabilizer.apps.pipeline import log_conditions
    from grasp_stabilizer.shared.monitor import merge_parts, new_recording_id

    if record or viewer:
        cfg = with_overrides(
            cfg,
            {
                "monitor.sink": "file" if record else "grpc",
                "monitor.path": str(record or ""),
                "monitor.url": viewer or "",
                "monitor.recording_id": new_recording_id(),
            },
        )
    t0 = time.perf_counter()
    with launch(cfg, topology=topology, log_dir=log_dir) as sysp:
        client = SystemClient(client_config(sysp))
        try:
            client.wait_up()
            log(f"services up in {time.perf_counter() - t0:.1f} s: {', '.join(SERVICES)}")
            ids = []
            for k in range(episodes):
                client.reset(seed=seed * 1000 + k)
                ids.append(
                    client.collect(
                        episode_steps,
                        mode=cfg.search.mode,
                        seed=seed * 1000 + k,
                        tool=cfg.sim_hand.task,
                        on_progress=(lambda p: on_progress("search", p)) if on_progress else None,
                    )
                )
            log(f"search: {episodes} x {episode_steps} steps recorded ({time.perf_counter() - t0:.1f} s)")
            prog = lambda what: (lambda p: on_progress(what, p)) if on_progress else None  # noqa: E731
            version = client.train(ids, epochs=epochs, on_progress=prog("train"))
            client.wait_model(version)
            log(f"train: model {version} in use by the optimizer ({time.perf_counter() - t0:.1f} s)")
            # the adaptive stabilizer's model has also seen the task: search while the tool is in use
            task_ids = client.collect_during_task(cfg.search.task_episodes, episode_steps, seed, cfg.sim_hand.task)
            task_version = client.train(ids + task_ids, epochs=epochs, on_progress=prog("train (with the task)"))
            log(
                f"search during the task: {len(task_ids)} episodes; model {task_version} trained on both ({time.perf_counter() - t0:.1f} s)"
            )
            # the anticipatory stabilizer's model takes the arm's plan: search during the task in bouts
            # (onsets and pauses, the plan recorded with every step), trained with the plan as input
            from grasp_stabilizer.services.sim_hand.sim import HandSim

            work, rest = cfg.search.plan_bouts_s
            plan_ids = client.collect_during_task(
                cfg.search.task_episodes, episode_steps, seed + 1, cfg.sim_hand.task, {"bout_work_s": work, "bout_rest_s": rest}
            )
            plan_version = client.train(
                ids + plan_ids,
                epochs=epochs,
                on_progress=prog("train (with the plan)"),
                plan_features=list(HandSim.PLAN_FEATURES),
            )
            log(
                f"search during the task in bouts: {len(plan_ids)} episodes; motion-aware model {plan_version} ({time.perf_counter() - t0:.1f} s)"
            )
            steps = trial_steps(trial_seconds, cfg.control.rate_hz)
            pre = round(pre_roll_s * cfg.control.rate_hz)
            trials = {"none": client.trial(steps, "feedforward", seed=10_000 + seed, pre_roll_steps=pre)}
            client.configure_optimizer(algorithm="stabilizer", model_version=version, seed=seed)
            trials["stabilizer"] = client.trial(steps, "optimizer", seed=10_000 + seed, pre_roll_steps=pre)
            client.configure_optimizer(algorithm="adaptive", model_version=task_version, seed=seed)
            trials["adaptive"] = client.trial(steps, "optimizer", seed=10_000 + seed, pre_roll_steps=pre)
            swaps = client.optimizer_status().adapt_swaps
            client.configure_optimizer(algorithm="anticipatory", model_version=plan_version, seed=seed)
            trials["anticipatory"] = client.trial(steps, "optimizer", seed=10_000 + seed, pre_roll_steps=pre)
        finally:
            client.close()
    rate = cfg.control.rate_hz
    marks = list(marks_within(trial_seconds))
    table = {
        name: {
            **{mark_key(s): tr.l_eval_ma_at(s, rate) for s in marks},
            "tool_slide_mm": tr.truth["tool_slide_mm"],
            "tool_rot_deg": tr.truth["tool_rot_deg"],
            "released_at_s": tr.truth["released_at_s"],
            "mean_tension_n": tension_figures_n(tr.effort_tension_n)[
                0
            ],  # over all the time it was in charge, the pre-roll included
            "pred_error_T": float(np.mean([p[2] for p in tr.pred_error])) if tr.pred_error else None,
            "commands_named_their_step": tr.command_steps_ok,
        }
        for name, tr in trials.items()
    }
    log_conditions(table, marks, log)
    wall = time.perf_counter() - t0
    log(f"demo over the bus: {wall:.1f} s wall")
    if record:
        log(f"recording: {merge_parts(record)} (open it with: rerun {record})")
    return {
        "model_version": version,
        "task_model_version": task_version,
        "plan_model_version": plan_version,
        "datasets": ids,
        "task_datasets": task_ids,
        "plan_datasets": plan_ids,
        "conditions": table,
        "wall_s": wall,
        "adapt_swaps": swaps,
        "model_versions_used": sorted(trials["stabilizer"].model_versions),
        "adaptive_model_versions": sorted(trials["adaptive"].model_versions),
    }

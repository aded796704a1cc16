"""The operator's side of a running system: a client that collects, trains, configures the optimizer and runs trials over the bus, and the figures of a trial."""

from __future__ import annotations

import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from grasp_stabilizer.apps.system.launch import PER_HAND, Launch
from grasp_stabilizer.shared.contracts.config import TASK_SEARCH_MAX_RECORDINGS, Config, build_config, with_overrides
from grasp_stabilizer.shared.contracts.keys import SERVICES
from grasp_stabilizer.shared.contracts.msgs import (
    ArmPlan,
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
from grasp_stabilizer.shared.contracts.units import tension_model_to_n
from grasp_stabilizer.shared.model.evaluation import KEEP_S
from grasp_stabilizer.shared.model.losses import l_eval, l_eval_ma_at
from grasp_stabilizer.shared.runtime.bus import BusError, ZenohBus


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
    channel_tension_n: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # per step and channel, N
    arm_amplitude_m: np.ndarray = field(
        default_factory=lambda: np.zeros(0)
    )  # the arm's planned stroke amplitude for each step's period (0: at rest), NaN where no plan came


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

        stats: dict[int, OptimizerStats] = {}

        def on_stats(s: OptimizerStats) -> None:
            # by step, kept after the last state too (they come on their own path, after the
            # command): the trial's figures are then those of its steps, whenever each arrived
            with cv:
                stats[s.step] = s
                cv.notify_all()

        amplitude: dict[int, float] = {}

        def on_plan(p: ArmPlan) -> None:
            # row 0 is the period from this reading to the next: work (amplitude > 0) or rest
            if "amplitude_m" in p.features and p.values:
                with cv:
                    amplitude[p.step] = float(p.values[p.features.index("amplitude_m")])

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
            self.bus.subscribe("arm/plan", on_plan),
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
                if controller == "optimizer":  # and the stats the optimizer sent after each of them
                    cv.wait_for(lambda: {c.step for c in mine} <= set(stats), timeout=5.0)
                first_controlled = controlled[0].step if controlled else last
                ours = [stats[k] for k in sorted(stats) if first_controlled <= k < last]
            opt_ms: list[float] = [x.opt_ms for x in ours]
            plan_use = [sum(x.plan_fallback is not None for x in ours), sum(bool(x.plan_fallback) for x in ours)]
            pred: list[tuple[int, float, float]] = [  # (step, error 1 step ahead, T steps ahead)
                (x.step, x.pred_error_1, x.pred_error_T)
                for x in ours
                if x.pred_error_1 is not None and x.pred_error_T is not None
            ]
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
            np.array([tension_model_to_n(np.array(r.s[: self.cfg.hand.n_muscles])) for r in rows]),
            np.array([amplitude.get(r.step, np.nan) for r in rows]),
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


def lane_services(k: int, services: tuple[str, ...] = SERVICES) -> tuple[str, ...]:
    """The services the client of a launch's ``k``-th hand sees on its own keys: all of them on
    the first hand's; on another's, its sim_hand and hand_io, and the optimizer that serves it."""
    return services if k == 0 else tuple(n for n in services if n in (*PER_HAND, "optimizer"))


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
            c.wait_up(lane_services(k, services), timeout_s)
    except BaseException:
        for c in clients.values():
            c.close()
        raise
    return clients

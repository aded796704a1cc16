"""The operator's side of a running system: a client that collects, trains, configures the optimizer
and runs trials over the bus (their recording and figures: :mod:`.trial`)."""

from __future__ import annotations

import threading
import time
from collections import Counter
from typing import Any, Callable

import numpy as np

from grasp_stabilizer.apps.system.launch import PER_HAND, Launch
from grasp_stabilizer.apps.system.trial import (
    HandTrialFigures,
    TrialFailed,
    TrialFigures,
    TrialRecording,
    reading_of,
    summed_tension_n,
)
from grasp_stabilizer.shared.contracts.config import TASK_SEARCH_MAX_RECORDINGS, Config, build_config, with_overrides
from grasp_stabilizer.shared.contracts.keys import SERVICES
from grasp_stabilizer.shared.contracts.msgs import (
    CollectRequest,
    Command,
    ControlRequest,
    HandState,
    OptimizerControl,
    OptimizerQuery,
    Progress,
    SimRequest,
    TrainRequest,
)
from grasp_stabilizer.shared.model.evaluation import KEEP_S, keep_steps
from grasp_stabilizer.shared.model.losses import l_eval
from grasp_stabilizer.shared.runtime.bus import BusError, ZenohBus

#: How long a client waits for the liveliness history of the running services, s.
HISTORY_WAIT_S = 10.0


#: Real time: the motion starts this many control steps later than the capture of s_keep and the
#: pre-roll need after the grasp, for the requests' own time (600 ms at 5 Hz).
REALTIME_SLACK_STEPS = 3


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
        self._train_downs: dict[str, int] = {}  # per training run started: the trainer's withdrawals then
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
        self,
        job: str,
        on_progress: Callable[[Progress], None] | None = None,
        timeout_s: float = 3600,
        needs: str | None = None,
        downs0: int | None = None,
    ) -> Progress:
        """Until ``job`` reports finished; :class:`BusError` if it failed, or if the service
        ``needs`` (the one running it) loses its liveliness token meanwhile (``downs0``: its count
        of withdrawals when the job began, if that was before this call)."""
        deadline = time.monotonic() + timeout_s
        seen = -1
        with self._pcv:
            if downs0 is None:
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
        """Train a model on ``dataset_ids`` and return its version once it is stored."""
        return self.wait_train(self.start_train(dataset_ids, epochs, seed, plan_features), on_progress)

    def start_train(
        self,
        dataset_ids: list[str],
        epochs: int | None = None,
        seed: int | None = None,
        plan_features: list[str] | None = None,
    ) -> str:
        """Ask the trainer for a run and return its id at once (the trainer runs one at a time): the
        hand is free meanwhile, e.g. for the next search (:meth:`wait_train` for the model)."""
        with self._pcv:
            downs0 = self._downs["trainer"]
        rep = self.bus.query(
            "train", TrainRequest(dataset_ids=dataset_ids, epochs=epochs, seed=seed, plan_features=plan_features), timeout_s=60.0
        )
        if not rep.ok:
            raise BusError(rep.error)
        self._train_downs[rep.run_id] = downs0  # a trainer that goes away before wait_train is still seen
        return rep.run_id

    def wait_train(self, run_id: str, on_progress: Callable[[Progress], None] | None = None) -> str:
        """Until the training run ``run_id`` ends; the version of its model."""
        return self.wait_job(run_id, on_progress, needs="trainer", downs0=self._train_downs.pop(run_id, None)).result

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
        grip_classifier: Any = None,
    ) -> Any:
        """Pick the optimizer's algorithm, model, seed and the controller's config overrides
        (``settings``: a condition's parameter; ``{}`` clears them), and the grip forecast's
        classifier calibrated for them (None: the model's own); returns once the model is in use."""
        rep = self.bus.query(
            "optimizer/control",
            OptimizerControl(
                algorithm=algorithm,
                model_version=model_version,
                seed=seed,  # type: ignore[arg-type]
                settings=settings,
                grip_classifier=grip_classifier,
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
        closed = [False]  # set once the run is over: a callback still in flight then adds nothing

        def on_state(st: HandState) -> None:
            if st.mode == "stabilize" and st.controller == controller:
                with cv:
                    if not closed[0]:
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
                sub.undeclare()  # a callback already running may still land after this
            with cv:
                closed[0] = True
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
        grasp = self.reset(seed=seed, task=task, tool=tool)
        k = self.cfg.control.readings_per_step  # the simulator counts readings
        realtime = self.cfg.sim_hand.clock == "realtime"
        if realtime:
            # the hand does not stand still while this client asks: the motion starts a fixed time
            # after the grasp - as long as the capture takes, the pre-roll and a margin - on a
            # control step's reading, and the simulator is told so at once, before the capture. A
            # trial's course then does not depend on how fast the requests go through (asked after
            # the capture, a loaded machine could make the request come after that reading, and the
            # motion start late)
            at = grasp.step + (keep_steps(KEEP_S, self.cfg.control.rate_hz) + pre_roll_steps + REALTIME_SLACK_STEPS) * k
            at = -(-at // k) * k
            self.sim("start_task", at_step=at)
        keep = self.control(op="capture_keep", keep_s=KEEP_S)
        s_keep = np.array(keep.s_keep)
        if not realtime:
            # the motion starts before this reading goes out (its period is the motion's first):
            # the hold's last reading plus the pre-roll
            at = (keep.reading if keep.reading is not None else keep.step) + pre_roll_steps * k
        # the trial's states: from the first after the hold's (keep.step) under control, its own
        # ``steps`` from the motion's first period on (real time may skip one)
        first, trial_first = keep.step + 1, at // k + 1
        rec = TrialRecording(
            self.bus,
            self.cfg.hand.n_muscles,
            pre_roll_steps + steps,
            own=controller == "feedforward",
            until_step=trial_first + steps - 1,
        )
        subs = rec.subscribe()
        try:
            if realtime:
                pass  # asked for above, before the capture
            elif pre_roll_steps > 0:
                self.sim("start_task", at_step=at)
            else:
                self.sim("start_task")
            self.control(op="set_mode", mode="stabilize", controller=controller)
            self._wait_trial(rec, needs, downs0, steps, stall_s)
            self.control(op="set_mode", mode="hold")
            end = trial_first + steps
            # all the time the controller was in charge (its effort), and the trial's steps from the motion's start
            controlled = [r for r in rec.rows if first <= r.step < end]
            rows = [r for r in controlled if r.step >= trial_first]
            if not rows:
                raise TrialFailed(f"no controlled state in steps {trial_first}..{end - 1}")
            # ground truth at the trial's last step, not whenever the hold landed
            last = rows[-1].step
            rec.wait_truth(reading_of(rows[-1]))
            mine, ours = rec.wait_answers(rows, controlled, controller, last, self.cfg.optimizer.stats_every_steps)
            gt = rec.ground_truth(rows, reading_of(rows[-1]))
        finally:
            for sub in subs:
                sub.undeclare()
        return rec.figures(rows, controlled, mine, ours, gt, s_keep, self.cfg.stabilizer.c_loss)

    def _gone(self, needs: tuple[str, ...], downs0: dict[str, int]) -> list[str]:
        """The services of ``needs`` whose liveliness token was withdrawn since ``downs0`` and is not back."""
        with self._pcv:
            return [n for n in needs if n not in self._up and self._downs[n] > downs0[n]]

    def _wait_trial(
        self, rec: TrialRecording, needs: tuple[str, ...], downs0: dict[str, int], steps: int, stall_s: float
    ) -> None:
        """Until ``rec`` has its states; :class:`TrialFailed` as soon as the simulation reports a
        failure, a service of ``needs`` goes away, or no new state arrives for ``stall_s``."""
        with rec.cv:
            last_n, last_t = -1, time.monotonic()
            while not rec.done.is_set():
                if rec.failure:
                    raise TrialFailed(rec.failure[0])
                gone = self._gone(needs, downs0)
                if gone:
                    raise TrialFailed(f"service {', '.join(gone)} went away after {len(rec.rows)} of {steps} steps")
                if len(rec.rows) != last_n:
                    last_n, last_t = len(rec.rows), time.monotonic()
                elif time.monotonic() - last_t > stall_s:
                    raise TrialFailed(f"trial stalled after {len(rec.rows)} of {steps} steps (no new state for {stall_s:.0f} s)")
                rec.cv.wait(timeout=0.25)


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

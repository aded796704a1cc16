"""The search collector on the bus: runs Variable/Constant Search through hand-IO and records it.

``collect`` starts a recording (one at a time) and answers at once with the dataset id; progress
goes out on ``collect/progress``. Each HandState in search mode is recorded with the command in
effect, and answered with the search's next command. ``dataset/list`` and ``dataset/get`` serve
what is on disk.
"""

from __future__ import annotations

import errno
import logging
import queue
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from grasp_stabilizer.services.search_collector.core import RandomSearch
from grasp_stabilizer.shared.contracts.config import Config
from grasp_stabilizer.shared.contracts.msgs import (
    ArmPlan,
    CollectReply,
    CollectRequest,
    Command,
    ControlRequest,
    DatasetQuery,
    DatasetReply,
    HandState,
    Progress,
    SimTruth,
)
from grasp_stabilizer.shared.model.dataset import TRUTH_FIELDS, DatasetError, DatasetWriter, dataset_bytes, list_datasets
from grasp_stabilizer.shared.runtime.bus import BusError, ZenohBus

log = logging.getLogger("grasp.search_collector")
CONTROLLER = "search_collector"
#: A recording ends (with its reason) when hand-IO publishes states in another mode this long
#: (at least this many periods): it restarted, or the operator took the hand.
LEFT_SEARCH_S = 3.0
LEFT_SEARCH_PERIODS = 10
#: A state this many steps behind the last one recorded: the driver restarted; the recording ends.
STEP_BACK_STEPS = 5


class SearchCollectorNode:
    """The collector's wiring: ``collect`` starts one recording at a time on a worker thread, fed
    the hand states through a queue; ``dataset/list`` and ``dataset/get`` serve what is on disk."""

    def __init__(self, bus: ZenohBus, cfg: Config, stop: threading.Event):
        self.bus, self.cfg, self.stop = bus, cfg, stop
        self.root = Path(cfg.data_dir) / "datasets"
        self.root.mkdir(parents=True, exist_ok=True)
        self.states: queue.Queue[HandState] = queue.Queue()
        self.busy = threading.Lock()  # held while a recording runs
        self.thread: threading.Thread | None = None
        bus.subscribe("hand/state", self.on_state)
        bus.subscribe("arm/plan", self.on_plan)
        self.plans: dict[tuple[int, int], tuple[list[str], list[float]]] = {}  # (episode, step) -> the plan's first row
        self.plan_cv = threading.Condition()
        # the tool's pose where the hand has a ground truth (the simulator's sim/truth): recorded
        # beside each row, it labels the grip forecast's calibration (a real hand records none)
        bus.subscribe("sim/truth", self.on_truth)
        self.truths: dict[tuple[int, int], list[float]] = {}  # (episode, step) -> TRUTH_FIELDS
        bus.queryable("collect", self.on_collect)
        bus.queryable("dataset/list", self.on_list)
        bus.queryable("dataset/get", self.on_get)

    def close(self) -> None:
        self.stop.set()
        if self.thread is not None:
            self.thread.join(timeout=5.0)  # the recording's last rows go to disk before the process ends

    # --- bus callbacks --------------------------------------------------------------------------------
    def on_state(self, st: HandState) -> None:
        if self.busy.locked():
            self.states.put(st)

    def on_plan(self, p: ArmPlan) -> None:
        with self.plan_cv:
            self.plans[(p.episode, p.step)] = (list(p.features), list(p.values[: len(p.features)]))
            while len(self.plans) > 64:  # only the recent ones are ever asked for
                self.plans.pop(next(iter(self.plans)))
            self.plan_cv.notify_all()

    def on_truth(self, t: SimTruth) -> None:
        if t.error:
            return
        with self.plan_cv:
            self.truths[(t.episode, t.step)] = [t.tool_slide_mm, t.tool_rot_deg]  # in TRUTH_FIELDS' order
            while len(self.truths) > 64:
                self.truths.pop(next(iter(self.truths)))
            self.plan_cv.notify_all()

    def truth_for(self, st: HandState) -> list[float] | None:
        """The ground truth of state ``st``'s step, where the hand publishes one (waited for as the plan is)."""
        key = (st.episode, st.step)
        with self.plan_cv:
            if self.truths and st.lockstep:
                self.plan_cv.wait_for(lambda: key in self.truths, timeout=self.cfg.optimizer.plan_wait_ms / 1e3)
            return self.truths.get(key)

    def plan_for(self, st: HandState) -> tuple[list[str], list[float]] | None:
        """The plan row recorded with state ``st``: it goes out ahead of the reading but on another
        path, so wait for it briefly (lockstep) when the hand publishes plans at all."""
        key = (st.episode, st.step)
        with self.plan_cv:
            if self.plans and st.lockstep:
                self.plan_cv.wait_for(lambda: key in self.plans, timeout=self.cfg.optimizer.plan_wait_ms / 1e3)
            return self.plans.get(key)

    def on_collect(self, req: CollectRequest) -> CollectReply:
        root = self.root
        dataset_id = req.dataset_id or f"ds-{time.strftime('%Y%m%d-%H%M%S')}-{req.mode}-{req.seed}"
        if req.resume:
            if not (root / dataset_id / "meta.json").exists():
                return CollectReply(ok=False, error=f"no dataset {dataset_id!r} to resume", dataset_id=dataset_id)
            if (root / dataset_id / "done").exists():
                return CollectReply(
                    ok=False, error=f"dataset {dataset_id!r} is complete; nothing to resume", dataset_id=dataset_id
                )
        elif (root / dataset_id).exists():
            return CollectReply(ok=False, error=f"dataset {dataset_id!r} exists already", dataset_id=dataset_id)
        if not self.busy.acquire(blocking=False):
            return CollectReply(ok=False, error="a recording is already running")
        self.thread = threading.Thread(target=self.job, args=(req, dataset_id), name="collect", daemon=True)
        self.thread.start()
        return CollectReply(ok=True, dataset_id=dataset_id)

    def on_list(self, _: DatasetQuery) -> DatasetReply:
        return DatasetReply(ok=True, ids=list_datasets(self.root))

    def on_get(self, q: DatasetQuery) -> DatasetReply:
        try:
            data, rows = dataset_bytes(self.root, q.dataset_id)
        except DatasetError as err:
            return DatasetReply(ok=False, error=str(err))
        return DatasetReply(ok=True, ids=[q.dataset_id], rows=rows, parquet=data)

    # --- the recording ---------------------------------------------------------------------------------
    def next_state(self, last_step: int, what: str) -> HandState | None:
        """The next search-mode state after ``last_step``; None when stopping. Short waits: a
        shutdown must reach the flush at once, not after 10 s."""
        quiet_since = searched_at = time.monotonic()
        # states that keep coming in another mode: hand-IO restarted (it starts in hold) or the
        # operator took the hand; never take it back - the recording ends here, with its reason
        left_s = max(LEFT_SEARCH_S, LEFT_SEARCH_PERIODS * self.cfg.control.period_s)
        while not self.stop.is_set():
            try:
                st = self.states.get(timeout=0.2)
            except queue.Empty:
                if time.monotonic() - quiet_since > 10.0:
                    raise BusError(f"no hand state for 10 s{what}: is hand_io running?") from None
                continue
            quiet_since = time.monotonic()
            if st.mode == "search" and st.controller in ("", CONTROLLER):
                searched_at = quiet_since
                if st.step > last_step:
                    return st
                if last_step - st.step > STEP_BACK_STEPS:
                    # the driver restarted (its counter begins again): a new grasp, not this recording's
                    raise BusError(
                        f"the hand's step went back from {last_step} to {st.step}{what} (the driver restarted); "
                        "the recording stops here"
                    )
            elif quiet_since - searched_at > left_s:
                who = f" under {st.controller}" if st.controller else ""
                raise BusError(
                    f"hand-IO left search mode{what} (now {st.mode}{who} for {quiet_since - searched_at:.1f} s: "
                    "it restarted, or the hand was taken over); the recording stops here"
                )
        return None

    def home(self, last_step: int, answer: HandState | None = None) -> None:
        """Bring the hand back to its grasp posture (u = 0) before letting go: hold keeps whatever
        was applied last, and the search's last random command may be ~20 mm looser than the grasp
        (on a real hand that can drop the tool). At the rate limit, one step at a time."""
        cfg = self.cfg
        du = cfg.hand_io.max_du_per_step
        budget = int(np.ceil(max(abs(cfg.limits.u_min), abs(cfg.limits.u_max)) / du)) + 5
        while budget > 0:
            # ``answer``: a state read but not answered yet (in lockstep the hand waits for it)
            st, answer = (
                (answer, None)
                if answer is not None
                else (self.next_state(last_step, " while returning to the grasp posture"), None)
            )
            if st is None:
                return
            last_step = st.step
            u = np.asarray(st.u_applied, dtype=np.float64)
            if not np.any(u):
                return
            budget -= 1
            self.bus.publish("hand/command", Command(step=st.step, controller=CONTROLLER, u=(u - np.clip(u, -du, du)).tolist()))
        log.warning("the hand did not reach u = 0 before hold")

    def job(self, req: CollectRequest, dataset_id: str) -> None:
        bus, cfg = self.bus, self.cfg
        writer: DatasetWriter | None = None
        try:
            search_cfg = cfg.search.model_copy(update={"mode": req.mode, "seed": req.seed})
            limits = cfg.limits
            if req.during_task:
                # a moving tool: no 20 mm loosening (it drops), the same tightening
                limits = limits.model_copy(
                    update={"u_min": max(limits.u_min, cfg.search.task_u_min), "u_max": min(limits.u_max, cfg.search.task_u_max)}
                )
            search = RandomSearch(search_cfg, limits, cfg.hand.n_muscles)
            writer = DatasetWriter(
                self.root,
                dataset_id,
                {
                    "tool": req.tool,
                    "mode": req.mode,
                    "seed": req.seed,
                    "rate_hz": cfg.control.rate_hz,
                    "steps": req.steps,
                    "hand_id": cfg.bus.hand_id,
                    "started_unix_s": time.time(),
                    "during_task": req.during_task,
                },
                resume=req.resume,
            )
            grip_ref: float | None = None  # the summed load cells at the recording's start (during_task)
            grips: list[float] = []
            released: HandState | None = None
            while not self.states.empty():
                self.states.get_nowait()
            bus.query("hand/control", ControlRequest(op="set_mode", mode="search", controller=CONTROLLER))
            last_step = -1
            while writer.rows < req.steps:
                st = self.next_state(last_step, "")
                if st is None:
                    break
                last_step = st.step
                if req.during_task:
                    # s = (F, C): the load cells; over one stroke-long window, so that a hit's
                    # momentary unloading is not taken for a release
                    grips.append(float(np.sum(st.s[cfg.hand.n_muscles :])))
                    grip_ref = grips[0] if grip_ref is None else grip_ref
                    grip = float(np.mean(grips[-cfg.search.release_window_steps :]))
                    if grip_ref > 0 and grip < cfg.search.release_fraction * grip_ref:
                        released = st  # the grip is lost: this state is not a grasp any more
                        log.info(
                            "%s: grip lost at step %d (load cells %.2f of %.2f): the recording ends for a re-grasp",
                            dataset_id,
                            st.step,
                            grip,
                            grip_ref,
                        )
                        break
                plan = self.plan_for(st)
                if plan is not None and "plan_features" not in writer.meta:
                    writer.meta["plan_features"] = plan[0]
                truth = self.truth_for(st)
                if truth is not None and "truth_fields" not in writer.meta:
                    writer.meta["truth_fields"] = list(TRUTH_FIELDS)
                writer.add(
                    st.step,
                    st.hand_time_s,
                    st.s,
                    st.i,
                    st.u_applied,
                    plan[1] if plan is not None and plan[0] == writer.meta.get("plan_features") else None,
                    truth,
                )
                bus.publish("hand/command", Command(step=st.step, controller=CONTROLLER, u=search.next().tolist()))
                if writer.rows % 10 == 0 or writer.rows == req.steps:
                    bus.publish(
                        "collect/progress", Progress(job=dataset_id, done=writer.rows, total=req.steps, written=writer.written)
                    )
            if self.stop.is_set() and writer.rows < req.steps and not released:
                # shutting down mid-recording: the rows so far go to disk, but it is not complete
                # (no `done`): `collect --resume` goes on with it
                writer.flush()
                log.info("interrupted: %d of %d steps of %s on disk", writer.rows, req.steps, dataset_id)
                bus.publish(
                    "collect/progress",
                    Progress(
                        job=dataset_id,
                        done=writer.rows,
                        total=req.steps,
                        written=writer.written,
                        finished=True,
                        error="interrupted (service stopping); resume it with resume=true",
                    ),
                )
                return
            if released is not None:
                writer.meta["released_at_row"] = writer.rows
            writer.close()
            self.home(last_step, answer=released)
            bus.query("hand/control", ControlRequest(op="set_mode", mode="hold"))
            bus.publish(
                "collect/progress",
                Progress(
                    job=dataset_id, done=writer.rows, total=req.steps, written=writer.written, finished=True, result=dataset_id
                ),
            )
            log.info("recorded %d steps into %s", writer.rows, dataset_id)
        except Exception as err:
            log.exception("collection %s failed", dataset_id)
            if writer is not None and getattr(err, "errno", None) != errno.ENOSPC:
                try:
                    writer.flush()  # the rows so far are whole: keep them for `collect --resume`
                except Exception:  # noqa: BLE001 - the disk may be what failed
                    log.exception("could not keep the last rows of %s", dataset_id)
            bus.publish(
                "collect/progress",
                Progress(
                    job=dataset_id,
                    done=0,
                    total=req.steps,
                    written=0 if writer is None else writer.written,
                    finished=True,
                    error=str(err),
                ),
            )
        finally:
            self.busy.release()


def start(bus: ZenohBus, cfg: Config, stop: threading.Event) -> Callable[[], None]:
    return SearchCollectorNode(bus, cfg, stop).close


def main(argv: list[str] | None = None) -> None:
    from grasp_stabilizer.shared.runtime.service import parse_config, run_service

    cfg = parse_config(argv, "The search collector: random search through hand-IO, recorded to Parquet")
    from grasp_stabilizer.shared.contracts.msgs import DatasetQuery

    # the probe lists the datasets through the router: a directory listing, no data sent
    run_service("search_collector", start, cfg, probe=("dataset/list", DatasetQuery()))

"""The search collector on the bus: runs Variable/Constant Search through hand-IO and records it.

``collect`` starts a recording (one at a time) and answers at once with the dataset id; progress
goes out on ``collect/progress``. Each HandState in search mode is recorded with the command in
effect, and answered with the search's next command. ``dataset/list`` and ``dataset/get`` serve
what is on disk.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from grasp_stabilizer.shared.bus import BusError, ZenohBus
from grasp_stabilizer.shared.config import Config
from grasp_stabilizer.shared.msgs import CollectReply, CollectRequest, Command, ControlRequest, DatasetQuery, DatasetReply, HandState, Progress
from grasp_stabilizer.services.search_collector.core import RandomSearch
from grasp_stabilizer.shared.dataset import DatasetError, DatasetWriter, dataset_bytes, list_datasets

log = logging.getLogger("grasp.search_collector")
CONTROLLER = "search_collector"


def start(bus: ZenohBus, cfg: Config, stop: threading.Event) -> Callable[[], None]:
    root = Path(cfg.data_dir) / "datasets"
    root.mkdir(parents=True, exist_ok=True)
    states: queue.Queue = queue.Queue()
    busy = threading.Lock()
    jobs: dict = {}

    def on_state(st: HandState) -> None:
        if busy.locked():
            states.put(st)

    def home(last_step: int) -> None:
        """Bring the hand back to its grasp posture (u = 0) before letting go: hold keeps whatever
        was applied last, and the search's last random command may be ~20 mm looser than the grasp
        (on a real hand that can drop the tool). At the rate limit, one step at a time."""
        du = cfg.hand_io.max_du_per_step
        budget = int(np.ceil(max(abs(cfg.limits.u_min), abs(cfg.limits.u_max)) / du)) + 5
        quiet_since = time.monotonic()
        while budget > 0 and not stop.is_set():
            try:
                st: HandState = states.get(timeout=0.2)
            except queue.Empty:
                if time.monotonic() - quiet_since > 10.0:
                    raise BusError("no hand state for 10 s while returning to the grasp posture: is hand_io running?") from None
                continue
            quiet_since = time.monotonic()
            if st.mode != "search" or st.step <= last_step:
                continue
            last_step = st.step
            u = np.asarray(st.u_applied, dtype=np.float64)
            if not np.any(u):
                return
            budget -= 1
            bus.publish("hand/command", Command(step=st.step, controller=CONTROLLER, u=(u - np.clip(u, -du, du)).tolist()))
        log.warning("the hand did not reach u = 0 before hold")

    def job(req: CollectRequest, dataset_id: str) -> None:
        try:
            search_cfg = cfg.search.model_copy(update={"mode": req.mode, "seed": req.seed})
            search = RandomSearch(search_cfg, cfg.limits, cfg.hand.n_muscles)
            writer = DatasetWriter(root, dataset_id, {
                "tool": req.tool, "mode": req.mode, "seed": req.seed, "rate_hz": cfg.control.rate_hz, "steps": req.steps,
                "hand_id": cfg.bus.hand_id, "started_unix_s": time.time(),
            }, resume=req.resume)
            jobs["writer"] = writer
            while not states.empty():
                states.get_nowait()
            bus.query("hand/control", ControlRequest(op="set_mode", mode="search", controller=CONTROLLER))
            last_step = -1
            quiet_since = time.monotonic()
            while writer.rows < req.steps and not stop.is_set():
                try:
                    # short waits: a shutdown must reach the flush below at once, not after 10 s
                    st: HandState = states.get(timeout=0.2)
                except queue.Empty:
                    if time.monotonic() - quiet_since > 10.0:
                        raise BusError("no hand state for 10 s: is hand_io running?") from None
                    continue
                quiet_since = time.monotonic()
                if st.mode != "search" or st.step <= last_step:
                    continue
                last_step = st.step
                writer.add(st.step, st.hand_time_s, st.s, st.i, st.u_applied)
                bus.publish("hand/command", Command(step=st.step, controller=CONTROLLER, u=search.next().tolist()))
                if writer.rows % 10 == 0 or writer.rows == req.steps:
                    bus.publish("collect/progress", Progress(job=dataset_id, done=writer.rows, total=req.steps))
            if stop.is_set() and writer.rows < req.steps:
                # shutting down mid-recording: the rows so far go to disk, but it is not complete
                # (no `done`): `collect --resume` goes on with it
                writer.flush()
                log.info("interrupted: %d of %d steps of %s on disk", writer.rows, req.steps, dataset_id)
                bus.publish("collect/progress", Progress(job=dataset_id, done=writer.rows, total=req.steps, finished=True,
                                                         error="interrupted (service stopping); resume it with resume=true"))
                return
            writer.close()
            home(last_step)
            bus.query("hand/control", ControlRequest(op="set_mode", mode="hold"))
            bus.publish("collect/progress", Progress(job=dataset_id, done=writer.rows, total=req.steps, finished=True, result=dataset_id))
            log.info("recorded %d steps into %s", writer.rows, dataset_id)
        except Exception as err:
            log.exception("collection %s failed", dataset_id)
            bus.publish("collect/progress", Progress(job=dataset_id, done=0, total=req.steps, finished=True, error=str(err)))
        finally:
            busy.release()

    def on_collect(req: CollectRequest) -> CollectReply:
        dataset_id = req.dataset_id or f"ds-{time.strftime('%Y%m%d-%H%M%S')}-{req.mode}-{req.seed}"
        if req.resume:
            if not (root / dataset_id / "meta.json").exists():
                return CollectReply(ok=False, error=f"no dataset {dataset_id!r} to resume", dataset_id=dataset_id)
            if (root / dataset_id / "done").exists():
                return CollectReply(ok=False, error=f"dataset {dataset_id!r} is complete; nothing to resume", dataset_id=dataset_id)
        elif (root / dataset_id).exists():
            return CollectReply(ok=False, error=f"dataset {dataset_id!r} exists already", dataset_id=dataset_id)
        if not busy.acquire(blocking=False):
            return CollectReply(ok=False, error="a recording is already running")
        th = threading.Thread(target=job, args=(req, dataset_id), name="collect", daemon=True)
        jobs["thread"] = th
        th.start()
        return CollectReply(ok=True, dataset_id=dataset_id)

    def on_list(_: DatasetQuery) -> DatasetReply:
        return DatasetReply(ok=True, ids=list_datasets(root))

    def on_get(q: DatasetQuery) -> DatasetReply:
        try:
            data, rows = dataset_bytes(root, q.dataset_id)
        except DatasetError as err:
            return DatasetReply(ok=False, error=str(err))
        return DatasetReply(ok=True, ids=[q.dataset_id], rows=rows, parquet=data)

    bus.subscribe("hand/state", on_state)
    bus.queryable("collect", on_collect)
    bus.queryable("dataset/list", on_list)
    bus.queryable("dataset/get", on_get)
    def close() -> None:
        stop.set()
        th = jobs.get("thread")
        if th is not None:
            th.join(timeout=5.0)  # the recording's last rows go to disk before the process ends

    return close


def main(argv: list[str] | None = None) -> None:
    from grasp_stabilizer.shared.service import parse_config, run_service

    cfg = parse_config(argv, "The search collector: random search through hand-IO, recorded to Parquet")
    run_service("search_collector", start, cfg)

"""The optimizer on the bus: the grasping stabilizer as a service.

HandState arrives on zenoh's thread and goes into a latest-value slot; a worker takes the newest
state, optimises, and publishes the command tagged with that state's step (a state that went
stale while the worker was busy is skipped, never queued). Models are fetched on announcement
and hot-swapped only once validated against the hand's dims; the old one runs until then.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Callable

import numpy as np

from shared.bus import BusError, ZenohBus
from shared.config import Config
from shared.monitor import Monitor
from shared.msgs import Command, HandState, ModelAnnouncement, ModelQuery, OptimizerQuery, OptimizerReply, OptimizerStats
from shared.predictive_model import FoldedNetwork, ModelFormatError
from services.optimizer.core import GraspStabilizer

log = logging.getLogger("grasp.optimizer")
CONTROLLER = "optimizer"


def start(bus: ZenohBus, cfg: Config, stop: threading.Event) -> Callable[[], None]:
    mon = Monitor(cfg.monitor, "optimizer")
    cv = threading.Condition()
    slot: dict = {"state": None, "recv": 0.0}
    model = {"stab": None, "version": ""}
    counts = {"steps": 0, "skipped": 0, "refused": 0}

    def load(version: str) -> None:
        try:
            rep = bus.query("model/get", ModelQuery(version=version), timeout_s=30.0)
        except BusError as err:
            log.warning("cannot fetch model %s: %s", version, err)
            return
        if not rep.ok:
            log.warning("model %s: %s", version, rep.error)
            return
        try:
            net = FoldedNetwork.load(rep.artifact, cfg, dtype=cfg.stabilizer.dtype)
        except ModelFormatError as err:
            counts["refused"] += 1
            log.error("refused model %s, keeping %s: %s", rep.version, model["version"] or "none", err)
            mon.text("events", f"optimizer: refused model {rep.version}: {err}", level="ERROR")
            return
        stab = GraspStabilizer(net, cfg, rng=0)
        with cv:
            model.update(stab=stab, version=rep.version, keep_id=None)
        log.info("using model %s", rep.version)
        mon.text("events", f"optimizer: using model {rep.version}")

    def on_state(st: HandState) -> None:
        with cv:
            if slot["state"] is not None:
                counts["skipped"] += 1  # the worker never got to it: latest value wins
            slot["state"], slot["recv"] = st, time.perf_counter()
            cv.notify()

    def on_announce(a: ModelAnnouncement) -> None:
        threading.Thread(target=load, args=(a.version,), daemon=True).start()

    def on_status(_: OptimizerQuery) -> OptimizerReply:
        return OptimizerReply(model_version=model["version"], steps=counts["steps"], skipped=counts["skipped"], refused_models=counts["refused"])

    def worker() -> None:
        while not stop.is_set():
            with cv:
                cv.wait_for(lambda: slot["state"] is not None or stop.is_set(), timeout=0.5)
                st, recv = slot["state"], slot["recv"]
                slot["state"] = None
                stab, version = model["stab"], model["version"]
                new_trial = st is not None and model.get("keep_id") != st.keep_id
                if new_trial and st is not None:
                    model["keep_id"] = st.keep_id
            if st is None or stab is None or st.mode != "stabilize" or st.s_keep is None:
                continue
            if new_trial:
                stab.reset()  # a new s_keep: a new trial, forget the previous solution
            res = stab.step(np.array(st.s), np.array(st.i), np.array(st.s_keep), u_sent=np.array(st.u_applied))
            bus.publish("hand/command", Command(step=st.step, controller=CONTROLLER, u=res.u_next.tolist(), model_version=version))
            counts["steps"] += 1
            latency_ms = (time.perf_counter() - recv) * 1e3
            bus.publish("optimizer/stats", OptimizerStats(
                step=st.step, latency_ms=latency_ms, opt_ms=res.elapsed_ms, l_opt=res.l_opt,
                skipped=counts["skipped"], model_version=version,
            ))
            if mon.enabled:  # after the command went out: off the latency path
                k, t, plan = st.step, st.hand_time_s, res.u_seq.copy()
                mon.row("loss/L_opt", k, t, res.l_opt)
                mon.row("timing/opt_ms", k, t, res.elapsed_ms)
                mon.row("timing/latency_ms", k, t, latency_ms)
                if k % 5 == 0:
                    # the planned sequence u[t..t+T-1], one strip per muscle, x = steps ahead
                    mon.submit(lambda rr, rec: rec.log("optimizer/plan", rr.LineStrips2D(
                        [[[j, float(plan[j, m])] for j in range(len(plan))] for m in range(plan.shape[1])])), k, t)
                if k % 25 == 0:
                    mon.flush_rows()

    bus.subscribe("hand/state", on_state)
    bus.subscribe("model/announce", on_announce)
    bus.queryable("optimizer/status", on_status)
    def on_alive(service: str, up: bool) -> None:
        # a trainer (re)appeared and we have no model yet: it may hold one already
        if service == "trainer" and up and not model["version"]:
            threading.Thread(target=load, args=("latest",), daemon=True).start()

    bus.watch_alive(on_alive)
    th = threading.Thread(target=worker, name="optimizer", daemon=True)
    th.start()

    def close() -> None:
        stop.set()
        th.join(timeout=5)
        mon.close()

    return close


def main(argv: list[str] | None = None) -> None:
    from shared.service import parse_config, run_service

    cfg = parse_config(argv, "The optimizer: the grasping stabilizer")
    run_service("optimizer", start, cfg)

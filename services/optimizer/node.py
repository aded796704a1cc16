"""The optimizer on the bus: the grasping stabilizer as a service.

HandState arrives on zenoh's thread and goes into a latest-value slot; a worker takes the newest
state, optimises, and publishes the command tagged with that state's step (a state that went
stale while the worker was busy is skipped, never queued). Models are fetched on announcement
and hot-swapped only once validated against the hand's dims; the old one runs until then.

``optimizer/control`` picks the algorithm (the paper's stabilizer, or the baselines MPPI and
reactive PI, so that experiments compare them through the same service and bus), the model
version and the seed. Every trial (a new ``s_keep`` capture) starts a fresh controller from that
seed: the same seed gives the same commands.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Callable

import numpy as np

from grasp_stabilizer.shared.bus import BusError, ZenohBus
from grasp_stabilizer.shared.config import Config
from grasp_stabilizer.shared.monitor import Monitor
from grasp_stabilizer.shared.msgs import (
    Command, HandState, ModelAnnouncement, ModelQuery, OptimizerControl, OptimizerQuery, OptimizerReply, OptimizerStats,
)
from grasp_stabilizer.shared.predictive_model import FoldedNetwork, ModelFormatError
from grasp_stabilizer.services.optimizer.baselines import MPPI, ReactiveGrip
from grasp_stabilizer.services.optimizer.core import GraspStabilizer

log = logging.getLogger("grasp.optimizer")
CONTROLLER = "optimizer"


def start(bus: ZenohBus, cfg: Config, stop: threading.Event) -> Callable[[], None]:
    mon = Monitor(cfg.monitor, "optimizer")
    cv = threading.Condition()
    slot: dict = {"state": None, "recv": 0.0}
    # net: the loaded model; ctrl: the controller of the current trial (rebuilt at every new
    # s_keep, or when the algorithm, model or seed changes); gen counts configuration changes
    model: dict = {"net": None, "version": "", "algorithm": "stabilizer", "seed": 0, "want": None, "error": "",
                   "ctrl": None, "keep_id": None, "gen": 0, "ctrl_gen": -1}
    counts = {"steps": 0, "skipped": 0, "refused": 0}
    # choose the device now (it may import torch, ~1 s): never on the first control step
    from grasp_stabilizer.services.optimizer.torch_objective import resolve_device

    log.info("optimizer device: %s", resolve_device(cfg.stabilizer.device))

    def load(version: str) -> None:
        def fail(why: str) -> None:
            log.warning("model %s: %s", version, why)
            with cv:
                model["error"] = f"model {version}: {why}"

        try:
            rep = bus.query("model/get", ModelQuery(version=version), timeout_s=30.0)
        except BusError as err:
            return fail(f"cannot fetch: {err}")
        if not rep.ok:
            return fail(rep.error)
        try:
            net = FoldedNetwork.load(rep.artifact, cfg, dtype=cfg.stabilizer.dtype)
        except ModelFormatError as err:
            counts["refused"] += 1
            log.error("refused model %s, keeping %s: %s", rep.version, model["version"] or "none", err)
            mon.text("events", f"optimizer: refused model {rep.version}: {err}", level="ERROR")
            return fail(f"refused: {err}")
        with cv:
            if model["want"] not in (None, "latest", version, rep.version):
                return  # asked for another model meanwhile
            model.update(net=net, version=rep.version, error="", gen=model["gen"] + 1)
        log.info("using model %s", rep.version)
        mon.text("events", f"optimizer: using model {rep.version}")

    def build() -> object | None:
        """A fresh controller for the configured algorithm (called with ``cv`` held)."""
        alg, net, seed = model["algorithm"], model["net"], model["seed"]
        if alg == "reactive":
            return ReactiveGrip(cfg)
        if net is None:
            return None
        return MPPI(net, cfg, rng=seed) if alg == "mppi" else GraspStabilizer(net, cfg, rng=seed)

    def on_control(req: OptimizerControl) -> OptimizerReply:
        with cv:
            if req.algorithm is not None:
                model["algorithm"] = req.algorithm
            if req.seed is not None:
                model["seed"] = req.seed
            model["gen"] += 1
            fetch = req.model_version is not None and req.model_version != model["version"]
            if req.model_version is not None:
                model["want"] = req.model_version
        if fetch:
            # never a nested query on zenoh's callback thread: fetch in the background, the
            # caller waits until the status names the version
            threading.Thread(target=load, args=(req.model_version,), daemon=True).start()
        return status()

    def status() -> OptimizerReply:
        return OptimizerReply(
            model_version=model["version"], algorithm=model["algorithm"], seed=model["seed"], error=model["error"],
            steps=counts["steps"], skipped=counts["skipped"], refused_models=counts["refused"],
        )

    def on_state(st: HandState) -> None:
        with cv:
            if slot["state"] is not None:
                counts["skipped"] += 1  # the worker never got to it: latest value wins
            slot["state"], slot["recv"] = st, time.perf_counter()
            cv.notify()

    def on_announce(a: ModelAnnouncement) -> None:
        threading.Thread(target=load, args=(a.version,), daemon=True).start()

    def on_status(_: OptimizerQuery) -> OptimizerReply:
        return status()

    def worker() -> None:
        while not stop.is_set():
            with cv:
                cv.wait_for(lambda: slot["state"] is not None or stop.is_set(), timeout=0.5)
                st, recv = slot["state"], slot["recv"]
                slot["state"] = None
                if st is None or st.mode != "stabilize" or st.s_keep is None or st.controller not in ("", CONTROLLER):
                    continue  # not ours to answer (another controller is active): no work, no command
                if model["keep_id"] != st.keep_id or model["ctrl_gen"] != model["gen"] or model["ctrl"] is None:
                    # a new s_keep is a new trial: a fresh controller from the seed, no memory
                    model.update(ctrl=build(), keep_id=st.keep_id, ctrl_gen=model["gen"])
                ctrl, version, alg = model["ctrl"], model["version"], model["algorithm"]
            if ctrl is None:
                continue  # no model yet: hand_io's watchdog holds the grasp
            res = ctrl.step(np.array(st.s), np.array(st.i), np.array(st.s_keep), u_sent=np.array(st.u_applied))
            u_next, opt_ms, l_opt = res.u_next, res.elapsed_ms, res.l_opt
            plan = None if res.u_seq is None else res.u_seq.copy()
            if l_opt is None:
                version = ""  # no model behind this command
            bus.publish("hand/command", Command(step=st.step, controller=CONTROLLER, u=u_next.tolist(), model_version=version))
            counts["steps"] += 1
            latency_ms = (time.perf_counter() - recv) * 1e3
            bus.publish("optimizer/stats", OptimizerStats(
                step=st.step, latency_ms=latency_ms, opt_ms=opt_ms, l_opt=l_opt, algorithm=alg,
                skipped=counts["skipped"], model_version=version,
            ))
            if mon.enabled:  # after the command went out: off the latency path
                k, t = st.step, st.hand_time_s
                if l_opt is not None:
                    mon.row("loss/L_opt", k, t, l_opt)
                mon.row("timing/opt_ms", k, t, opt_ms)
                mon.row("timing/latency_ms", k, t, latency_ms)
                if plan is not None and k % 5 == 0:
                    # the planned sequence u[t..t+T-1], one strip per muscle, x = steps ahead
                    mon.submit(lambda rr, rec, plan=plan: rec.log("optimizer/plan", rr.LineStrips2D(
                        [[[j, float(plan[j, m])] for j in range(len(plan))] for m in range(plan.shape[1])])), k, t)
                if k % 25 == 0:
                    mon.flush_rows()

    bus.subscribe("hand/state", on_state)
    bus.subscribe("model/announce", on_announce)
    bus.queryable("optimizer/status", on_status)
    bus.queryable("optimizer/control", on_control)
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
    from grasp_stabilizer.shared.service import parse_config, run_service

    cfg = parse_config(argv, "The optimizer: the grasping stabilizer")
    run_service("optimizer", start, cfg)

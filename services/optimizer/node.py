"""The optimizer on the bus: the grasping stabilizer as a service.

HandState arrives on zenoh's thread and goes into a latest-value slot; a worker takes the newest
state, optimises, and publishes the command tagged with that state's step (a state that went
stale while the worker was busy is skipped, never queued). Models are fetched on announcement
and hot-swapped only once validated against the hand's dims; the old one runs until then.

``optimizer/control`` picks the algorithm (any registered controller, :mod:`grasp_stabilizer.shared.controllers`:
the paper's stabilizer, feedforward, the baselines MPPI and reactive PI, plug-ins - so that
experiments compare them through the same service and bus), the model version and the seed. Every trial (a new ``s_keep`` capture) starts a fresh controller from that
seed: the same seed gives the same commands.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from grasp_stabilizer.shared import controllers
from grasp_stabilizer.shared.bus import BusError, ZenohBus
from grasp_stabilizer.shared.config import Config
from grasp_stabilizer.shared.monitor import FLUSH_EVERY_STEPS, Monitor
from grasp_stabilizer.shared.msgs import (
    Command, FinetuneRequest, HandState, ModelAnnouncement, ModelQuery, OptimizerControl, OptimizerQuery, OptimizerReply, OptimizerStats,
)
from grasp_stabilizer.shared.predictive_model import FoldedNetwork, ModelFormatError
from grasp_stabilizer.shared.service import WorkerNode
from grasp_stabilizer.services.optimizer.factory import Controller, make_controller, make_objective
from grasp_stabilizer.services.optimizer.prediction import PredictionTracker
from grasp_stabilizer.services.optimizer.torch_objective import resolve_device

log = logging.getLogger("grasp.optimizer")
CONTROLLER = "optimizer"


@dataclass
class OptimizerState:
    """What the node knows, all under one lock: the model, the configured algorithm and seed, and
    the controller of the current trial (rebuilt at every new ``s_keep``, or when the algorithm,
    model or seed changes: ``gen`` counts configuration changes, ``ctrl_gen`` the one it was built at)."""

    net: FoldedNetwork | None = None
    version: str = ""
    want: str | None = None  # the model asked for (optimizer/control), if any
    error: str = ""  # the last model that failed to load, and why
    algorithm: str = "stabilizer"
    seed: int = 0
    ctrl: Controller | None = None
    keep_id: int | None = None
    gen: int = 0
    ctrl_gen: int = -1
    steps: int = 0
    skipped: int = 0
    refused: int = 0
    tracker: PredictionTracker | None = None  # the model's prediction error over the current trial
    adapt_swaps: int = 0
    adapt_refused: int = 0
    adapting: bool = False  # a fine-tune is in flight (real time: beside the loop)


class OptimizerNode(WorkerNode):
    """The optimizer's wiring: a latest-value slot for hand states, a worker thread, model loading."""

    worker_name = "optimizer"

    def __init__(self, bus: ZenohBus, cfg: Config, stop: threading.Event):
        self.bus, self.cfg, self.stop = bus, cfg, stop
        self.mon = Monitor(cfg.monitor, "optimizer")
        self.cv = threading.Condition()
        self.st = OptimizerState()
        self.slot: HandState | None = None
        self.recv = 0.0
        # choose the device now (it may import torch, ~1 s): never on the first control step
        log.info("optimizer device: %s", resolve_device(cfg.stabilizer.device))
        bus.subscribe("hand/state", self.on_state)
        bus.subscribe("model/announce", self.on_announce)
        bus.queryable("optimizer/status", self.on_status)
        bus.queryable("optimizer/control", self.on_control)
        bus.watch_alive(self.on_alive)

    # --- models --------------------------------------------------------------------------------------
    def load(self, version: str) -> None:
        st, cfg = self.st, self.cfg

        def fail(why: str) -> None:
            log.warning("model %s: %s", version, why)
            with self.cv:
                st.error = f"model {version}: {why}"

        try:
            rep = self.bus.query("model/get", ModelQuery(version=version), timeout_s=30.0)
        except BusError as err:
            return fail(f"cannot fetch: {err}")
        if not rep.ok:
            return fail(rep.error)
        try:
            net = FoldedNetwork.load(rep.artifact, cfg, dtype=cfg.stabilizer.dtype)
        except ModelFormatError as err:
            with self.cv:
                st.refused += 1
            log.error("refused model %s, keeping %s: %s", rep.version, st.version or "none", err)
            self.mon.text("events", f"optimizer: refused model {rep.version}: {err}", level="ERROR")
            return fail(f"refused: {err}")
        with self.cv:
            if st.want not in (None, "latest", version, rep.version):
                return  # asked for another model meanwhile
            st.net, st.version, st.error, st.gen = net, rep.version, "", st.gen + 1
        log.info("using model %s", rep.version)
        self.mon.text("events", f"optimizer: using model {rep.version}")

    def load_in_background(self, version: str) -> None:
        # never a nested query on zenoh's callback thread
        threading.Thread(target=self.load, args=(version,), daemon=True).start()

    # --- bus callbacks --------------------------------------------------------------------------------
    def on_control(self, req: OptimizerControl) -> OptimizerReply:
        st = self.st
        with self.cv:
            if req.algorithm is not None:
                st.algorithm = req.algorithm
            if req.seed is not None:
                st.seed = req.seed
            st.gen += 1
            fetch = req.model_version is not None and req.model_version != st.version
            if req.model_version is not None:
                st.want = req.model_version
        if fetch:  # the caller waits until the status names the version
            self.load_in_background(req.model_version)  # type: ignore[arg-type]
        return self.status()

    def status(self) -> OptimizerReply:
        st = self.st
        return OptimizerReply(model_version=st.version, algorithm=st.algorithm, seed=st.seed, error=st.error,
                              steps=st.steps, skipped=st.skipped, refused_models=st.refused,
                              adapt_swaps=st.adapt_swaps, adapt_refused=st.adapt_refused)

    def on_status(self, _: OptimizerQuery) -> OptimizerReply:
        return self.status()

    def on_state(self, state: HandState) -> None:
        with self.cv:
            if self.slot is not None:
                self.st.skipped += 1  # the worker never got to it: latest value wins
            self.slot, self.recv = state, time.perf_counter()
            self.cv.notify()

    def on_announce(self, a: ModelAnnouncement) -> None:
        self.load_in_background(a.version)

    def on_alive(self, service: str, up: bool) -> None:
        # a trainer (re)appeared and we have no model yet: it may hold one already
        if service == "trainer" and up and not self.st.version:
            self.load_in_background("latest")

    # --- online adaptation ------------------------------------------------------------------------------
    def adapt(self, ctrl: Any, base: str, window: tuple[list[list[float]], list[list[float]], list[list[float]]], seed: int) -> None:
        """One fine-tune of the running model on ``window`` (the trainer validates it); swap it in
        under ``ctrl`` if it was kept and ``ctrl`` is still the trial's controller. Lockstep: called
        on the worker, the hand waits for it; real time: on its own thread, the loop goes on."""
        st, cfg = self.st, self.cfg
        s, i, u = window
        try:
            rep = self.bus.query("train/finetune", FinetuneRequest(base_version=base, s=s, i=i, u=u, seed=seed),
                                 timeout_s=cfg.adapt.timeout_s)
            if not rep.ok:
                raise BusError(rep.error)
            net = FoldedNetwork.load(rep.artifact, cfg, dtype=cfg.stabilizer.dtype) if rep.accepted else None
        except (BusError, ModelFormatError) as err:
            log.warning("fine-tune of %s failed: %s", base, err)
            with self.cv:
                st.adapt_refused += 1
                st.adapting = False
            return
        with self.cv:
            st.adapting = False
            if net is None:
                st.adapt_refused += 1
            elif st.ctrl is ctrl and st.version == base:
                ctrl.use_model(net, lambda batch: make_objective(net, ctrl.cfg, batch))
                st.net, st.version = net, rep.version
                st.adapt_swaps += 1
        verdict = f"swapped in {rep.version}" if net is not None else "refused"
        fmt = lambda x: "nan" if x is None else f"{x:.5f}"  # noqa: E731 - a diverged fine-tune has no error
        log.info("fine-tune of %s: held-out L_origin %s -> %s, %s", base, fmt(rep.base_error), fmt(rep.new_error), verdict)
        self.mon.text("events", f"optimizer: fine-tune of {base}: held-out L_origin {fmt(rep.base_error)} -> {fmt(rep.new_error)}, {verdict}")

    def maybe_adapt(self, ctrl: Any, hs: HandState) -> None:
        """Start the fine-tune that is due (controllers with ``adapts``), one at a time."""
        st = self.st
        if not getattr(ctrl, "adapts", False) or not ctrl.due():
            return
        with self.cv:
            if st.adapting or not st.version:
                return
            st.adapting = True
            base = st.version
        args = (ctrl, base, ctrl.window(), ctrl.step_index)
        if hs.lockstep:
            self.adapt(*args)  # deterministic: the swap lands at this step, the hand waits
        else:
            threading.Thread(target=self.adapt, args=args, name="finetune", daemon=True).start()

    # --- the worker -----------------------------------------------------------------------------------
    def run(self) -> None:
        st, cfg, bus, mon = self.st, self.cfg, self.bus, self.mon
        while not self.stop.is_set():
            with self.cv:
                self.cv.wait_for(lambda: self.slot is not None or self.stop.is_set(), timeout=0.5)
                hs, recv = self.slot, self.recv
                self.slot = None
                if hs is None or hs.mode != "stabilize" or hs.s_keep is None or hs.controller not in ("", CONTROLLER):
                    continue  # not ours to answer (another controller is active): no work, no command
                if st.keep_id != hs.keep_id or st.ctrl_gen != st.gen or st.ctrl is None:
                    # a new s_keep is a new trial: a fresh controller from the seed, no memory
                    st.ctrl, st.keep_id, st.ctrl_gen = make_controller(st.algorithm, cfg, st.net, st.seed), hs.keep_id, st.gen
                    st.tracker = PredictionTracker(cfg.model.horizon_T)
                ctrl, version, alg, net, tracker = st.ctrl, st.version, st.algorithm, st.net, st.tracker
            if ctrl is None:
                continue  # no model yet: hand_io's watchdog holds the grasp
            self.maybe_adapt(ctrl, hs)
            with self.cv:
                version, net = st.version, st.net  # a swap just now counts from this step
            res = ctrl.step(np.array(hs.s), np.array(hs.i), np.array(hs.s_keep), u_sent=np.array(hs.u_applied))
            u_next, opt_ms, l_opt = res.u_next, res.elapsed_ms, res.l_opt
            plan = None if res.u_seq is None else res.u_seq.copy()
            if not controllers.get(alg).needs_model:
                version = ""  # no model behind this command
            bus.publish("hand/command", Command(step=hs.step, controller=CONTROLLER, u=u_next.tolist(), model_version=version))
            st.steps += 1
            latency_ms = (time.perf_counter() - recv) * 1e3
            # after the command is out: how well the model predicted the state that just came
            errs = tracker.add(hs.step, hs.s, hs.i, hs.u_applied, net) if tracker is not None else None
            bus.publish("optimizer/stats", OptimizerStats(
                step=hs.step, latency_ms=latency_ms, opt_ms=opt_ms, l_opt=l_opt, algorithm=alg,
                skipped=st.skipped, model_version=version,
                pred_error_1=None if errs is None else errs[0], pred_error_T=None if errs is None else errs[1],
            ))
            if mon.enabled:  # after the command went out: off the latency path
                k, t = hs.step, hs.hand_time_s
                if l_opt is not None:
                    mon.row("loss/L_opt", k, t, l_opt)
                mon.row("timing/opt_ms", k, t, opt_ms)
                mon.row("timing/latency_ms", k, t, latency_ms)
                if "target_offset_l1" in res.info:  # the adaptive stabilizer's risk-aware target, off s_keep
                    mon.row("adapt/target_offset_l1", k, t, res.info["target_offset_l1"])
                if errs is not None:
                    mon.row("model/pred_error_1", k, t, errs[0])
                    mon.row("model/pred_error_T", k, t, errs[1])
                if plan is not None and k % 5 == 0:
                    # the planned sequence u[t..t+T-1], one strip per muscle, x = steps ahead
                    mon.submit(lambda rr, rec, plan=plan: rec.log("optimizer/plan", rr.LineStrips2D(
                        [[[j, float(plan[j, m])] for j in range(len(plan))] for m in range(plan.shape[1])])), k, t)
                if k % FLUSH_EVERY_STEPS == 0:
                    mon.flush_rows()


def start(bus: ZenohBus, cfg: Config, stop: threading.Event) -> Callable[[], None]:
    return OptimizerNode(bus, cfg, stop).start().close


def main(argv: list[str] | None = None) -> None:
    from grasp_stabilizer.shared.service import parse_config, run_service

    cfg = parse_config(argv, "The optimizer: the grasping stabilizer")
    run_service("optimizer", start, cfg)

"""The optimizer on the bus: the grasping stabilizer as a service.

One optimizer serves one hand or many (``optimizer.hands``): each hand speaks on its own keys
(``grasp/<hand_id>/``) and has its own controller, seed, ``s_keep``, model version and stats.
HandState arrives on zenoh's thread and goes into that hand's latest-value slot; a worker takes
every hand's newest state at once, steps them together (the fused kernel: one call per shared
model, each hand's commands exactly what it would get alone), and publishes each command tagged
with its state's step. A state that went stale while the worker was busy is skipped, never
queued; a hand that is slow or silent is simply absent from a tick, so it never delays the others. Models are fetched on announcement
and hot-swapped only once validated against the hand's dims; the old one runs until then.

``optimizer/control`` picks the algorithm (any registered controller, :mod:`grasp_stabilizer.shared.contracts.controllers`:
the paper's stabilizer, feedforward, the baselines MPPI and reactive PI, plug-ins - so that
experiments compare them through the same service and bus), the model version and the seed. Every trial (a new ``s_keep`` capture) starts a fresh controller from that
seed: the same seed gives the same commands.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from typing import Any, Callable

import numpy as np

from grasp_stabilizer.services.optimizer.api import Controller
from grasp_stabilizer.services.optimizer.engine.batch import step_batch
from grasp_stabilizer.services.optimizer.engine.prepare import prepare_engine
from grasp_stabilizer.services.optimizer.service.factory import make_controller
from grasp_stabilizer.services.optimizer.service.finetune import FineTuneLoop
from grasp_stabilizer.services.optimizer.service.forecast import GripForecaster
from grasp_stabilizer.services.optimizer.service.hands import OptimizerState, ServedHand
from grasp_stabilizer.services.optimizer.service.models import ModelSource
from grasp_stabilizer.services.optimizer.service.prediction import PredictionTracker
from grasp_stabilizer.shared.contracts import controllers
from grasp_stabilizer.shared.contracts.config import Config, ConfigError, with_overrides
from grasp_stabilizer.shared.contracts.msgs import (
    ArmPlan,
    Command,
    HandState,
    OptimizerControl,
    OptimizerReply,
    OptimizerStats,
)
from grasp_stabilizer.shared.monitor import FLUSH_EVERY_STEPS, Monitor
from grasp_stabilizer.shared.runtime.bus import ZenohBus
from grasp_stabilizer.shared.runtime.service import WorkerNode

#: gather waits only for hands heard from within this many control periods: a hand that skipped a
#: tick (its state late or lost) is still waited for, one gone quiet for longer is not
GATHER_LATELY_PERIODS = 2.0

log = logging.getLogger("grasp.optimizer")
CONTROLLER = "optimizer"


class OptimizerNode(WorkerNode):
    """The optimizer's wiring: per served hand a latest-value slot, one worker that steps every hand
    with a fresh state together (one batched computation per tick), model loading."""

    worker_name = "optimizer"

    def __init__(self, bus: ZenohBus, cfg: Config, stop: threading.Event):
        self.bus, self.cfg, self.stop = bus, cfg, stop
        self.mon = Monitor(cfg.monitor, "optimizer")
        self.cv = threading.Condition()
        self.home = bus.hand_id  # (cfg.bus.hand_id) where models come from for a hand without a trainer of its own
        ids = cfg.optimizer.hands or (self.home,)
        self.hands = {h: ServedHand(h, bus.view(h), OptimizerState(), index=k) for k, h in enumerate(ids)}
        self.multi = len(self.hands) > 1
        self.models = ModelSource(bus, cfg, self.hands, self.home, self.cv, self.mon)
        self.finetune = FineTuneLoop(bus, cfg, self.cv, self.mon, self.models.source)
        self.report_errors = 0  # steps whose figures could not be reported (logged, counted)
        # the worker's own account, over every hand: what a box's CPU goes to (optimizer/status)
        self.ticks, self.batch_steps, self.search_s = 0, 0, 0.0
        # the grip forecast for the arm's side (grip/forecast), where the hand declares its layout
        self.forecaster = GripForecaster.for_config(cfg) if cfg.optimizer.forecast else None
        # the device chosen and the kernel compiled (or loaded from the cache) now: never on the first control step
        for line in prepare_engine(cfg, len(self.hands)):
            log.info("%s", line)
        log.info("serving %s", ", ".join(self.hands))
        self._wire()

    def _wire(self) -> None:
        """Every hand's subscriptions and queryables, and the model sources' announcements."""
        for hs in self.hands.values():
            hs.bus.subscribe("hand/state", lambda m, hs=hs: self.on_state(hs, m))
            hs.bus.subscribe("arm/plan", lambda m, hs=hs: self.on_plan(hs, m))
            hs.bus.queryable("optimizer/status", lambda q, hs=hs: self.status(hs))
            hs.bus.queryable("optimizer/control", lambda r, hs=hs: self.on_control(hs, r))
        for src in {*self.hands, self.home}:
            view = self.bus.view(src)
            view.subscribe("model/announce", lambda a, src=src: self.models.load_in_background(src, a.version))
            view.watch_alive(lambda service, up, src=src: self.models.on_alive(src, service, up))

    def start(self) -> "OptimizerNode":
        super().start()
        for h, hs in self.hands.items():  # run_service declares the home hand's token
            if h != self.home:
                hs.bus.declare_alive("optimizer")
        return self

    # --- bus callbacks --------------------------------------------------------------------------------
    def on_control(self, hs: ServedHand, req: OptimizerControl) -> OptimizerReply:
        st = hs.st
        if req.settings:  # refused here, with the field named, never on the worker at the next trial
            try:
                ccfg = with_overrides(self.cfg, req.settings)
                controllers.settings_for(ccfg, req.algorithm or st.algorithm)
            except ConfigError as err:
                return self.status(hs).model_copy(update={"ok": False, "error": f"settings {req.settings}: {err}"})
        with self.cv:
            if req.algorithm is not None:
                st.algorithm = req.algorithm
            if req.seed is not None:
                st.seed = req.seed
            if req.settings is not None:
                st.settings = dict(req.settings) or None
            if req.grip_classifier is not None:
                st.grip_classifier = req.grip_classifier
            elif req.algorithm is not None or req.model_version is not None:
                st.grip_classifier = None  # calibrated for another algorithm or model: the model's own again
            st.gen += 1
            fetch = req.model_version is not None and req.model_version != st.version
            if req.model_version is not None:
                st.want = req.model_version
        if fetch:  # the caller waits until the status names the version
            self.models.load_in_background(self.models.source(hs), req.model_version, only=hs)  # type: ignore[arg-type]
        return self.status(hs)

    def status(self, hs: ServedHand) -> OptimizerReply:
        st = hs.st
        return OptimizerReply(
            model_version=st.version,
            algorithm=st.algorithm,
            seed=st.seed,
            error=st.error,
            steps=st.steps,
            skipped=st.skipped,
            refused_models=st.refused,
            adapt_swaps=st.adapt_swaps,
            step_errors=st.step_errors,
            adapt_refused=st.adapt_refused,
            hands=list(self.hands),
            ticks=self.ticks,
            batch_steps=self.batch_steps,
            search_s=self.search_s,
        )

    def on_state(self, hs: ServedHand, state: HandState) -> None:
        with self.cv:
            if hs.slot is not None:
                hs.st.skipped += 1  # the worker never got to it: latest value wins
            hs.slot, hs.recv = state, time.perf_counter()
            self.cv.notify()

    def on_plan(self, hs: ServedHand, plan: ArmPlan) -> None:
        with self.cv:
            hs.plan = plan
            self.cv.notify_all()

    def plan_rows(self, hs: ServedHand, state: HandState) -> tuple[np.ndarray | None, list[str] | None]:
        """The arm's plan from ``state``'s step on (rows, features), from the newest plan of the same
        grasp that covers the step; (None, None) without one. Under the lock."""
        p = hs.plan
        if p is None or p.episode != state.episode or p.step > state.step or state.step - p.step >= p.rows:
            return None, None
        rows = np.asarray(p.values, dtype=np.float64).reshape(p.rows, len(p.features))
        return rows[state.step - p.step :], list(p.features)

    def await_plans(self, ready: list[tuple[ServedHand, HandState, float, Controller]]) -> None:
        """Lockstep: a controller that takes the arm's plan waits (<= optimizer.plan_wait_ms) for
        the plan of its state's step, when the hand publishes plans at all; it goes out ahead of the
        reading but on another path. In real time a late plan is not waited for: the controller
        falls back (dead reckoning on the last plan)."""
        wait_s = self.cfg.optimizer.plan_wait_ms / 1e3
        want = [(hs, s) for hs, s, _, c in ready if getattr(c, "uses_plan", False) and s.lockstep and hs.plan is not None]
        if not want or wait_s <= 0:
            return
        with self.cv:
            self.cv.wait_for(
                lambda: (
                    all(hs.plan is not None and (hs.plan.step >= s.step or hs.plan.episode != s.episode) for hs, s in want)
                    or self.stop.is_set()
                ),
                timeout=wait_s,
            )

    # --- the worker -----------------------------------------------------------------------------------
    def take(self) -> list[tuple[ServedHand, HandState, float, Controller]]:
        """Under the lock: every hand's fresh state that is ours to answer, with its controller (a
        new ``s_keep`` is a new trial: a fresh controller from the seed, no memory)."""
        cfg, ready = self.cfg, []
        for hs in self.hands.values():
            state, recv, st = hs.slot, hs.recv, hs.st
            hs.slot = None
            if state is None or state.mode != "stabilize" or state.s_keep is None or state.controller not in ("", CONTROLLER):
                continue  # not ours to answer (another controller is active): no work, no command
            if st.keep_id != state.keep_id or st.ctrl_gen != st.gen or st.ctrl is None:
                ccfg = with_overrides(cfg, st.settings) if st.settings else cfg
                st.ctrl, st.keep_id, st.ctrl_gen = make_controller(st.algorithm, ccfg, st.net, st.seed), state.keep_id, st.gen
                st.tracker = PredictionTracker(cfg.model.horizon_T)
            if st.ctrl is not None:  # else no model yet: hand_io's watchdog holds the grasp
                ready.append((hs, state, recv, st.ctrl))
        return ready

    def gather(self) -> None:
        """Under the lock: serving several hands with ``optimizer.gather_ms`` set, wait from the
        oldest fresh state's arrival up to that long for the other hands' states, so that one
        batched search steps them all (hands tick at their own phases: stepped as they come, a box
        searches one hand at a time at three times the cost a hand). Only hands heard from within
        the last two control periods are waited for: a silent hand costs the others nothing."""
        wait_s = self.cfg.optimizer.gather_ms / 1e3
        if wait_s <= 0 or not self.multi:
            return
        pending = [h.recv for h in self.hands.values() if h.slot is not None]
        if not pending:
            return
        until = min(pending) + wait_s
        lately = until - wait_s - GATHER_LATELY_PERIODS / self.cfg.control.rate_hz
        self.cv.wait_for(
            lambda: all(h.slot is not None or h.recv < lately for h in self.hands.values()) or self.stop.is_set(),
            timeout=max(0.0, until - time.perf_counter()),
        )

    def run(self) -> None:
        while not self.stop.is_set():
            with self.cv:
                self.cv.wait_for(lambda: any(h.slot is not None for h in self.hands.values()) or self.stop.is_set(), timeout=0.5)
                self.gather()
                ready = self.take()
            if not ready:
                continue
            for hs, state, _, ctrl in ready:
                self.finetune.maybe_adapt(hs, ctrl, state)
            self.await_plans(ready)
            with self.cv:
                for hs, state, _, ctrl in ready:
                    if getattr(ctrl, "uses_plan", False):
                        ctrl.set_plan(*self.plan_rows(hs, state))  # type: ignore[attr-defined]
            with self.cv:  # a swap just now counts from this step
                meta = [(hs.st.version, hs.st.net, hs.st.algorithm, hs.st.tracker) for hs, *_ in ready]
            # every hand with a fresh state in one computation (the fused kernel: one call per model)
            cpu0 = time.thread_time()
            results = step_batch(
                [(ctrl, (np.array(s.s), np.array(s.i), np.array(s.s_keep), np.array(s.u_applied))) for _, s, _, ctrl in ready]
            )
            self.ticks, self.batch_steps = self.ticks + 1, self.batch_steps + len(ready)
            self.search_s += time.thread_time() - cpu0
            sent = []
            for (hs, state, recv, _), res, (version, net, alg, tracker) in zip(ready, results, meta):
                if isinstance(res, BaseException):  # refused, or its controller failed: no command, its watchdog holds
                    hs.st.step_errors += 1
                    n = hs.st.step_errors
                    if n <= 3 or n in (10, 100) or n % 1000 == 0:  # said, not a log line per step of a broken plug-in
                        log.warning(
                            "hand %s step %d: no command (%d so far): %s: %s", hs.hand_id, state.step, n, type(res).__name__, res
                        )
                    continue
                if not controllers.get(alg).needs_model:
                    version = ""  # no model behind this command
                info = res.info
                hs.bus.publish(
                    "hand/command",
                    Command(
                        step=state.step,
                        controller=CONTROLLER,
                        u=res.u_next.tolist(),
                        model_version=version,
                        made_s=time.time(),
                        # a controller that hands its reflex to hand_io says what the load cells should read
                        reflex_ref_n=info.get("reflex_ref_n"),
                        reflex_gain_mm_per_n=float(info.get("reflex_gain_mm_per_n", 0.0)),
                        reflex_mm=float(info.get("reflex_mm", 0.0)),
                    ),
                )
                hs.st.steps += 1
                sent.append((hs, state, recv, res, version, net, alg, tracker, (time.perf_counter() - recv) * 1e3))
            # every command is out: now the figures, off the latency path (a fault there is logged
            # and counted, never the end of the worker: the hands' commands must go on)
            for hs, state, _recv, res, version, net, alg, tracker, latency_ms in sent:
                try:
                    self.report(hs, state, res, version, net, alg, tracker, latency_ms, len(ready))
                except Exception:  # noqa: BLE001
                    self.report_errors += 1
                    if self.report_errors in (1, 10, 100) or self.report_errors % 1000 == 0:
                        log.exception(
                            "hand %s step %d: its figures could not be reported (%d so far)",
                            hs.hand_id,
                            state.step,
                            self.report_errors,
                        )

    def report(
        self,
        hs: ServedHand,
        state: HandState,
        res: Any,
        version: str,
        net: Any,
        alg: str,
        tracker: Any,
        latency_ms: float,
        batch: int,
    ) -> None:
        """A step's stats on the bus and in the monitor, after the command went out."""
        mon, st = self.mon, hs.st
        # the step's figures go out every stats_every_steps steps (and every step to the monitor)
        # (staggered by the hand's place: hands on the same step numbers never report on the same tick)
        stats_due = (state.step + hs.index) % self.cfg.optimizer.stats_every_steps == 0
        # how well the model predicted the state that just came (its forward pass only where it is reported)
        plan_in = getattr(hs.st.ctrl, "plan", None)  # a motion-aware controller's plan at this step
        plan_w = plan_in.window(self.cfg.model.horizon_T) if hasattr(plan_in, "window") else None
        errs = (
            tracker.add(state.step, state.s, state.i, state.u_applied, net, plan_w, score=stats_due or mon.enabled)
            if tracker is not None
            else None
        )
        if stats_due:
            hs.bus.publish(
                "optimizer/stats",
                OptimizerStats(
                    step=state.step,
                    latency_ms=latency_ms,
                    opt_ms=res.elapsed_ms,
                    l_opt=res.l_opt,
                    algorithm=alg,
                    skipped=st.skipped,
                    model_version=version,
                    batch_hands=batch,
                    pred_error_1=None if errs is None else errs[0],
                    pred_error_T=None if errs is None else errs[1],
                    plan_fallback=None if "plan_fallback" not in res.info else bool(res.info["plan_fallback"]),
                ),
            )
        if self.forecaster is not None and res.u_seq is not None and net is not None and state.s_keep is not None:
            fc = self.forecaster.forecast(
                state.step,
                state.hand_time_s,
                net,
                state.s,
                state.i,
                res.u_seq,
                state.s_keep,
                plan_w,
                hand=f"{hs.hand_id}/{state.keep_id}",  # a trial's own readings: a new s_keep starts the history again
                classifier=st.grip_classifier,
            )
            hs.bus.publish("grip/forecast", fc)
            if mon.enabled and fc.margin is not None:
                mon.row(f"{hs.hand_id}/grip/margin" if self.multi else "grip/margin", state.step, state.hand_time_s, fc.margin)
        if not mon.enabled:
            return
        k, t = state.step, state.hand_time_s
        path = (lambda p: f"{hs.hand_id}/{p}") if self.multi else (lambda p: p)  # noqa: E731 - one entity tree per hand
        if res.l_opt is not None:
            mon.row(path("loss/L_opt"), k, t, res.l_opt)
        mon.row(path("timing/opt_ms"), k, t, res.elapsed_ms)
        mon.row(path("timing/latency_ms"), k, t, latency_ms)
        if "target_offset_l1" in res.info:  # the adaptive stabilizer's risk-aware target, off s_keep
            mon.row(path("adapt/target_offset_l1"), k, t, res.info["target_offset_l1"])
        if errs is not None:
            mon.row(path("model/pred_error_1"), k, t, errs[0])
            mon.row(path("model/pred_error_T"), k, t, errs[1])
        plan = None if res.u_seq is None else res.u_seq.copy()
        if plan is not None and k % 5 == 0:
            # the planned sequence u[t..t+T-1], one strip per muscle, x = steps ahead
            mon.submit(
                lambda rr, rec, plan=plan, p=path("optimizer/plan"): rec.log(
                    p, rr.LineStrips2D([[[j, float(plan[j, m])] for j in range(len(plan))] for m in range(plan.shape[1])])
                ),
                k,
                t,
            )
        if k % FLUSH_EVERY_STEPS == 0:
            mon.flush_rows()


def start(bus: ZenohBus, cfg: Config, stop: threading.Event) -> Callable[[], None]:
    from threadpoolctl import threadpool_limits

    # one BLAS thread, as every figure of `bench optimizer` is measured: the step's products are
    # small (a pool's hand-offs cost more than they save) and an idle pool thread spins, on a
    # machine whose other cores run the hands - at a real-time priority it would hold a core
    threadpool_limits(limits=1, user_api="blas")
    return OptimizerNode(bus, cfg, stop).start().close


def main(argv: list[str] | None = None) -> None:
    from grasp_stabilizer.shared.runtime.service import parse_config, run_service

    cfg = parse_config(argv, "The optimizer: the grasping stabilizer")
    from grasp_stabilizer.shared.contracts.controllers import check_sections

    try:  # every controller's settings, checked at start (a bad one would otherwise fail at its first use)
        check_sections(cfg, validate=True)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    from grasp_stabilizer.shared.contracts.msgs import OptimizerQuery

    # probed under a hand it serves: with optimizer.hands split between processes, the home hand
    # (bus.hand_id, where models come from) may be another process's
    served = (cfg.optimizer.hands or (cfg.bus.hand_id,))[0]
    run_service(
        "optimizer",
        start,
        cfg,
        realtime_priority=cfg.control.realtime_priority,
        probe=("optimizer/status", OptimizerQuery(), served),
    )

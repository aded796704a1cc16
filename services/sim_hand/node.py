"""The simulated hand on the bus: publishes raw readings, takes targets, answers ``sim/control``.

It speaks exactly what a hardware bridge would (``hand/raw/*`` and a ``driver`` liveliness token),
plus ``sim/control`` for what only a simulation can do (re-grasp, start the task, ground truth).
Lockstep: one period per targets message naming the current step. Real time: a clock thread.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, Callable

import numpy as np

from grasp_stabilizer.services.sim_hand.arm import ListeningArm
from grasp_stabilizer.services.sim_hand.driver import SimHandDriver
from grasp_stabilizer.services.sim_hand.plan_errors import LatePlans
from grasp_stabilizer.services.sim_hand.scene import ToolError, tool_params
from grasp_stabilizer.services.sim_hand.viz import log_scene, part_of_geoms, scene_arrays
from grasp_stabilizer.shared.contracts.config import Config
from grasp_stabilizer.shared.contracts.msgs import ArmPlan, GripForecast, SimReply, SimRequest, SimTruth
from grasp_stabilizer.shared.hand.bridge import DriverServer
from grasp_stabilizer.shared.monitor import FLUSH_EVERY_STEPS, Monitor
from grasp_stabilizer.shared.runtime.bus import ZenohBus

log = logging.getLogger("grasp.sim_hand")


class SimHandNode:
    """The simulated hand: a :class:`SimHandDriver` served by the bridge kit (the very code a real
    hand's bridge runs), plus ``sim/control`` and ground truth on ``sim/truth``."""

    def __init__(self, bus: ZenohBus, cfg: Config):
        self.bus, self.cfg = bus, cfg
        self.sc = cfg.sim_hand
        self.mon = Monitor(cfg.monitor, "sim_hand")
        self.scene_every = max(1, round(cfg.control.rate_hz / 10.0))
        self._parts: tuple[Any, Any] | None = None  # (model, part of each geom) for the 3D view
        self._scene_failed = False
        self.task: str = self.sc.task
        self.pose = (0.0, 0.0)  # the last good (slide mm, rot deg): reported when a step fails
        self.release_logged = False
        self.start_at: int | None = None  # the step at which the task motion starts (start_task at_step)
        # the arm that listens to the grip forecast (a tool's arm_listens): the latest forecasts by step
        self.arm: ListeningArm | None = None
        self._forecasts: dict[int, bool | None] = {}
        self._fc_cv = threading.Condition()
        self.late: LatePlans | None = None  # the tool's plans that reach the hand late
        self.listen_misses = 0  # lockstep: strokes drawn without the forecast they waited for
        self.k = cfg.control.readings_per_step  # readings per control step (the sensors may be faster)
        self.server = DriverServer(
            bus,
            self._make(self.task, self.sc.seed, {}),
            name="sim",
            clock=self.sc.clock,
            on_published=self._publish_truth,
            before_published=self._before_reading,
            on_write_error=self._on_write_error,
            readings_per_step=self.k,
        )

    def _make(self, task: str, seed: int, tool: dict) -> SimHandDriver:
        return SimHandDriver.from_config(self.cfg, task, tool_params(task, **tool), seed)  # type: ignore[arg-type]

    def _new_arm(self, drv: SimHandDriver) -> None:
        """The arm of ``drv`` (before it is served): one that listens where its tool says so, with no forecast heard yet."""
        sim = drv.sim
        listens = sim is not None and sim.tool.arm_listens
        self.arm = ListeningArm.from_settings(self.sc.listening) if listens else None
        late = sim.tool.plan_late_ms if sim is not None else 0.0
        self.late = (
            LatePlans(late / 1e3, 1.0 / self.cfg.control.rate_hz, np.random.default_rng([sim.seed, 4]))
            if late > 0 and sim
            else None
        )
        with self._fc_cv:
            self._forecasts.clear()

    @property
    def driver(self) -> SimHandDriver:
        return self.server.driver  # type: ignore[return-value]

    def start(self) -> None:
        self.bus.queryable("sim/control", self.on_control)
        self.bus.subscribe("grip/forecast", self.on_forecast)
        self.server.start()
        self._new_arm(self.driver)

    def close(self) -> None:
        self.server.close()
        self.mon.close()

    # --- the arm's plan, the forecast it may listen to, and ground truth ------------------------------
    def on_forecast(self, fc: GripForecast) -> None:
        if self.arm is None:
            return
        with self._fc_cv:
            self._forecasts[fc.step] = fc.holds
            for old in [s for s in self._forecasts if s < fc.step - 50]:  # only the latest matter
                del self._forecasts[old]
            self._fc_cv.notify_all()

    def _listen(self, k: int) -> None:
        """Reading k is about to go out: where the period after it draws a stroke, the arm takes in
        the forecast made at step k - 1 (the last one a controller can have published). Lockstep
        waits for it up to ``sim_hand.listening.wait_ms``, so a trial's course depends on its seed
        alone (a wait that runs out is counted: ``listen_misses``); real time takes what is there."""
        arm, drv = self.arm, self.driver
        assert arm is not None
        if not drv.draws_next_period():
            return
        # (forecasts are by control step; with the sensors faster, reading k is in step k // self.k,
        # and only a control step's reading waits: the others take the latest)
        step = k // self.k
        wait_s = self.sc.listening.wait_ms / 1e3 if self.server.clock == "lockstep" and k % self.k == 0 else 0.0
        with self._fc_cv:
            if not self._fc_cv.wait_for(lambda: (step - 1) in self._forecasts, timeout=wait_s) and self._forecasts:
                self.listen_misses += 1  # forecasts come, but this one did not in time
            if k % self.k == 0 or not self._forecasts:
                holds = self._forecasts.get(step - 1)
            else:  # between control steps: the latest there is
                holds = self._forecasts[max(self._forecasts)]
        drv.scale_strokes(arm.hear(holds))

    def _before_reading(self, k: int, episode: int) -> None:
        """Just before reading k goes out: the task starts if asked for this step (the motion begins
        with the next period), the arm that listens takes in the forecast where it draws a stroke,
        and the arm's plan from this reading on goes out ahead of it - as a real arm controller
        publishes its plan before it moves."""
        drv = self.driver
        if self.start_at is not None and k >= self.start_at:
            self.start_at = None
            drv.start_task()
            self.mon.text("events", "sim_hand: task started", step=k)
        if self.arm is not None and drv.sim is not None:
            self._listen(k)
        tool = drv.sim.tool if drv.sim is not None else None
        if self.sc.plan_steps > 0 and k % self.k == 0 and not (tool is not None and tool.plan_none):
            # a plan per control step, its rows per control period (late, where the tool's arm says so)
            rows = drv.plan(self.sc.plan_steps, self.k)
            if self.late is not None:
                rows = self.late.pass_on(k // self.k, rows)
            self.bus.publish(
                "arm/plan",
                ArmPlan(
                    step=k // self.k,
                    episode=episode,
                    hand_time_s=drv.sim.time_s,  # type: ignore[union-attr]
                    period_s=1.0 / self.cfg.control.rate_hz,
                    features=list(drv.plan_features),
                    values=[float(x) for x in rows.ravel()],
                ),
            )

    def _publish_truth(self, k: int, episode: int) -> None:
        drv = self.driver
        sim = drv.sim
        assert sim is not None
        pose = sim.tool_pose()
        self.pose = (pose.slide_mm, pose.rot_deg)
        rec = sim.params.record_load
        self.bus.publish(
            "sim/truth",
            SimTruth(
                step=k,
                episode=episode,
                tool_slide_mm=pose.slide_mm,
                tool_rot_deg=pose.rot_deg,
                released_at_s=drv.released_at_s,
                phase_rad=drv.phase_rad,
                load_n=sim.load_n.tolist() if rec else [],
                tension_n=sim.truth_tension_n.tolist() if rec else [],
                load_dt_s=sim.params.load_every * float(sim.m.opt.timestep) if rec else 0.0,
                arm_path_m=sim.arm_path_m,
                stroke_scale=sim.stroke_scale,
                sample_t_s=sim.pose_samples[:, 0].tolist() if rec else [],
                slide_samples_mm=sim.pose_samples[:, 1].tolist() if rec else [],
                rot_samples_deg=sim.pose_samples[:, 2].tolist() if rec else [],
                hand_time_s=sim.time_s,
                sent_s=time.time(),
            ),
        )
        mon = self.mon
        if mon.enabled:
            t = drv.sim.time_s  # type: ignore[union-attr]
            if k % self.scene_every == 0:  # the 3D scene at <= 10 Hz: enough to watch, cheap to log
                try:
                    arrays = drv.with_physics(self._scene)
                except Exception:  # monitoring never takes the hand's loop down: say so once
                    if not self._scene_failed:
                        log.exception("sim_hand: the 3D scene could not be read; monitoring goes on without it")
                    self._scene_failed = True
                else:
                    mon.submit(lambda rr, rec: log_scene(rr, rec, arrays), k, t)
            mon.row("truth/tool_slide_mm", k, t, pose.slide_mm)
            mon.row("truth/tool_rot_deg", k, t, pose.rot_deg)
            if k % FLUSH_EVERY_STEPS == 0:
                mon.flush_rows()
            if drv.released_at_s is not None and not self.release_logged:
                self.release_logged = True
                mon.text("events", f"sim_hand: tool released at {drv.released_at_s:.1f} s", level="WARN", step=k, hand_time_s=t)

    def _scene(self, m: Any, d: Any) -> dict[str, Any]:
        """The 3D scene now (called with the physics standing still)."""
        if self._parts is None or self._parts[0] is not m:  # once per model (a re-grasp may build a new one)
            self._parts = (m, part_of_geoms(m))
        return scene_arrays(m, d, self._parts[1])

    def _on_write_error(self, step: int, err: Exception) -> None:
        # invalid targets or a diverged simulation: whoever runs a trial learns at once that it is
        # lost, and why (the last good pose, not the broken state's, which may not even be finite)
        log.error("step %d: %s", step, err)
        slide, rot = self.pose
        self.bus.publish(
            "sim/truth",
            SimTruth(
                step=step,
                episode=self.server.episode,
                tool_slide_mm=slide,
                tool_rot_deg=rot,
                error=f"{type(err).__name__}: {err}",
            ),
        )

    # --- sim/control -------------------------------------------------------------------------------
    def truth(self, ok: bool = True, error: str = "") -> SimReply:
        drv = self.driver
        return SimReply(
            ok=ok,
            error=error,
            step=self.server.step,
            task=self.task,
            episode=self.server.episode,
            tool_slide_mm=drv.tool_slide_mm,
            tool_rot_deg=drv.tool_rot_deg,
            released_at_s=drv.released_at_s,
            tool=drv.sim.tool.resolved() if drv.sim else {},
        )

    def on_control(self, req: SimRequest) -> SimReply:
        with self.server.lock:
            if req.op == "reset":
                task = req.task or self.task
                try:
                    new = self._make(task, self.sc.seed if req.seed is None else req.seed, dict(req.tool))
                    new.connect()
                except ToolError as err:
                    return self.truth(False, str(err))
                self.task, self.release_logged, self.start_at = task, False, None
                self._new_arm(new)  # before the new episode's first reading goes out
                self.server.replace(new)
                self.mon.text("events", f"sim_hand: re-grasp, task {task}, episode {self.server.episode}", step=self.server.step)
            elif req.op == "start_task" and req.at_step is not None and req.at_step > self.server.step:
                self.start_at = req.at_step  # a reading (the hand's step counter)
            elif req.op == "start_task":
                if req.at_step is not None:  # asked for a reading already gone: the motion starts late
                    log.warning(
                        "start_task for reading %d came at reading %d: the task motion starts late", req.at_step, self.server.step
                    )
                self.start_at = None
                self.driver.start_task()
                self.mon.text("events", "sim_hand: task started", step=self.server.step)
            return self.truth()


def start(bus: ZenohBus, cfg: Config, stop: threading.Event) -> Callable[[], None]:
    node = SimHandNode(bus, cfg)
    node.start()
    return node.close


def main(argv: list[str] | None = None) -> None:
    from grasp_stabilizer.shared.runtime.service import parse_config, run_service

    cfg = parse_config(argv, "The simulated (MuJoCo) hand")
    run_service("sim_hand", start, cfg)

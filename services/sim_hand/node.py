"""The simulated hand on the bus: publishes raw readings, takes targets, answers ``sim/control``.

It speaks exactly what a hardware bridge would (``hand/raw/*`` and a ``driver`` liveliness token),
plus ``sim/control`` for what only a simulation can do (re-grasp, start the task, ground truth).
Lockstep: one period per targets message naming the current step. Real time: a clock thread.
"""

from __future__ import annotations

import logging
import queue
import threading
from typing import Callable

from shared.bus import ZenohBus
from shared.config import Config
from shared.monitor import Monitor
from shared.msgs import DriverInfo, InfoQuery, SimReply, SimRequest, SimTruth, TargetsMsg
from services.hand_io.link import to_msg
from services.sim_hand.driver import SimHandDriver
from services.sim_hand.scene import ToolError, tool_params
from services.sim_hand.sim import SimParams
from services.sim_hand.viz import log_scene, scene_arrays

log = logging.getLogger("grasp.sim_hand")


def start(bus: ZenohBus, cfg: Config, stop: threading.Event) -> Callable[[], None]:
    sc = cfg.sim_hand
    mon = Monitor(cfg.monitor, "sim_hand")
    scene_every = max(1, round(cfg.control.rate_hz / 10.0))
    lock = threading.RLock()
    state = {"step": 0, "episode": 0, "task": sc.task, "driver": None}
    todo: queue.Queue = queue.Queue()

    def make(task: str, seed: int, tool: dict) -> SimHandDriver:
        drv = SimHandDriver(task, tool_params(task, **tool), seed=seed, clock=sc.clock, params=SimParams(rate_hz=cfg.control.rate_hz))  # type: ignore[arg-type]
        drv.connect()
        return drv

    def publish_reading() -> None:
        drv: SimHandDriver = state["driver"]
        bus.publish("hand/raw/sensors", to_msg(drv.read(timeout_s=5.0) if sc.clock == "lockstep" else drv._last, state["step"], state["episode"]))  # type: ignore[arg-type]
        publish_truth()

    def publish_truth() -> None:
        drv: SimHandDriver = state["driver"]
        pose = drv.sim.tool_pose()  # type: ignore[union-attr]
        k = state["step"]
        state["pose"] = (pose.slide_mm, pose.rot_deg)
        bus.publish("sim/truth", SimTruth(step=k, episode=state["episode"], tool_slide_mm=pose.slide_mm,
                                          tool_rot_deg=pose.rot_deg, released_at_s=drv.released_at_s))
        if mon.enabled:
            t = drv.sim.time_s  # type: ignore[union-attr]
            if k % scene_every == 0:  # the 3D scene at <= 10 Hz: enough to watch, cheap to log
                arrays = scene_arrays(drv.sim.m, drv.sim.d)  # type: ignore[union-attr]
                mon.submit(lambda rr, rec: log_scene(rr, rec, arrays), k, t)
            mon.row("truth/tool_slide_mm", k, t, pose.slide_mm)
            mon.row("truth/tool_rot_deg", k, t, pose.rot_deg)
            if k % 25 == 0:
                mon.flush_rows()
            if drv.released_at_s is not None and not state.get("release_logged"):
                state["release_logged"] = True
                mon.text("events", f"sim_hand: tool released at {drv.released_at_s:.1f} s", level="WARN", step=k, hand_time_s=t)

    with lock:
        state["driver"] = make(sc.task, sc.seed, {})
        state["tool"] = {}

    def on_targets(msg: TargetsMsg) -> None:
        todo.put(msg)  # never step the physics on zenoh's thread

    def on_info(_: InfoQuery) -> DriverInfo:
        with lock:
            drv: SimHandDriver = state["driver"]
            lim = drv.limits()
            return DriverInfo(
                driver="sim", min_length_m=lim.min_length_m.tolist(), max_length_m=lim.max_length_m.tolist(),
                max_tension_n=lim.max_tension_n.tolist(), n_loadcells=lim.n_loadcells, rate_hz=lim.rate_hz, clock=sc.clock,
                grasp_posture_m=drv.grasp_posture_m().tolist(), step=state["step"],
            )

    def truth(ok: bool = True, error: str = "") -> SimReply:
        drv: SimHandDriver = state["driver"]
        return SimReply(
            ok=ok, error=error, step=state["step"], task=state["task"], episode=state["episode"], tool_slide_mm=drv.tool_slide_mm,
            tool_rot_deg=drv.tool_rot_deg, released_at_s=drv.released_at_s, tool=drv.sim.tool.resolved() if drv.sim else {},
        )

    def on_control(req: SimRequest) -> SimReply:
        with lock:
            if req.op == "reset":
                task = req.task or state["task"]
                try:
                    new = make(task, sc.seed if req.seed is None else req.seed, dict(req.tool))
                except ToolError as err:
                    return truth(False, str(err))
                state["driver"].close()
                state.update(driver=new, task=task, step=state["step"] + 1, episode=state["episode"] + 1, release_logged=False)
                mon.text("events", f"sim_hand: re-grasp, task {task}, episode {state['episode']}", step=state["step"])
                publish_reading()
            elif req.op == "start_task":
                state["driver"].start_task()
                mon.text("events", "sim_hand: task started", step=state["step"])
            return truth()

    bus.subscribe("hand/raw/targets", on_targets)
    bus.queryable("hand/raw/info", on_info)
    bus.queryable("sim/control", on_control)

    def lockstep_loop() -> None:
        publish_reading()
        while not stop.is_set():
            try:
                msg = todo.get(timeout=0.5)
            except queue.Empty:
                # nobody answered: say the current reading again (a reader that joined late, or a
                # lost message, would otherwise wait forever; readers ignore a step they have seen)
                with lock:
                    publish_reading()
                continue
            with lock:
                if msg.step != state["step"]:
                    continue  # stale or duplicate: the hand already moved on
                try:
                    state["driver"].write(msg.target_length_m)
                except Exception as err:  # invalid targets or a diverged simulation: say so, stay up
                    log.error("step %d: %s", state["step"], err)
                    # whoever runs a trial learns at once that it is lost, and why (the last good
                    # pose, not the broken state's, which may not even be finite)
                    slide, rot = state.get("pose", (0.0, 0.0))
                    bus.publish("sim/truth", SimTruth(step=state["step"], episode=state["episode"], tool_slide_mm=slide,
                                                      tool_rot_deg=rot, error=f"{type(err).__name__}: {err}"))
                    continue
                state["step"] += 1
                publish_reading()

    def realtime_loop() -> None:
        while not stop.is_set():
            try:
                msg = todo.get_nowait()
                with lock:
                    state["driver"].write(msg.target_length_m)
            except queue.Empty:
                pass
            except Exception as err:
                log.error("targets refused: %s", err)
            try:
                with lock:
                    drv = state["driver"]
                raw = drv.read(timeout_s=1.0)
            except TimeoutError:
                continue
            with lock:
                state["step"] += 1
                bus.publish("hand/raw/sensors", to_msg(raw, state["step"], state["episode"]))
                publish_truth()

    worker = threading.Thread(target=lockstep_loop if sc.clock == "lockstep" else realtime_loop, name="sim-hand", daemon=True)
    worker.start()

    def close() -> None:
        stop.set()
        worker.join(timeout=5)
        state["driver"].close()
        mon.close()

    return close


def main(argv: list[str] | None = None) -> None:
    from shared.service import parse_config, run_service

    cfg = parse_config(argv, "The simulated (MuJoCo) hand")
    run_service("sim_hand", start, cfg, extra_tokens=("driver",))

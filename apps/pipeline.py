"""The whole story in one process, no network: search -> train -> tool use with and without the
stabilizer (``grasp-stabilizer pipeline``, and the tests). The services run the same cores over
Zenoh (``grasp-stabilizer demo``).

The loop keeps the paper's one-step delay explicit: at step t the hand reports ``s_t``; the
command ``u_t`` already in effect was chosen at step t-1; the controller now chooses ``u_{t+1}``
while ``u_t`` is applied from t to t+1. A dataset row t is ``(s_t, i_t, u_t)``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from grasp_stabilizer.services.search_collector.core import RandomSearch
from grasp_stabilizer.shared.contracts.config import TASK_SEARCH_MAX_RECORDINGS, Config
from grasp_stabilizer.shared.contracts.sensing import contact_state, control_state, target_length_m
from grasp_stabilizer.shared.hand.driver import SimulatedHand
from grasp_stabilizer.shared.model.dataset import Episode
from grasp_stabilizer.shared.model.evaluation import (  # noqa: F401 - EVAL_MARKS_S is re-exported for the apps
    EVAL_MARKS_S,
    KEEP_S,
    TrialSummary,
    keep_steps,
    mark_key,
    marks_within,
    one_step_delay,
    s_keep_of,
    trial_steps,
)
from grasp_stabilizer.shared.model.losses import l_eval, l_eval_ma_at

PlantFactory = Callable[[int, bool], SimulatedHand]  # (seed, with_task) -> a connected-on-demand hand


#: The tasks the synthetic plant can do (its HammerTask).
SYNTHETIC_TASKS = ("hammer",)


def synthetic_plant(cfg: Config) -> PlantFactory:
    """Factory of synthetic hands of the configured sizes (``hand``) that hammer when ``with_task``."""
    from grasp_stabilizer.services.sim_hand.synthetic import HammerTask, SyntheticHandDriver

    def make(seed: int, with_task: bool) -> SimulatedHand:
        return SyntheticHandDriver(
            task=HammerTask() if with_task else None,
            rate_hz=cfg.control.rate_hz,
            seed=seed,
            n_muscles=cfg.hand.n_muscles,
            n_loadcells=cfg.hand.n_loadcells,
        )

    return make


def mujoco_plant(cfg: Config, task: str = "hammer", tool: Any = None) -> PlantFactory:
    """Factory of MuJoCo hands (lockstep) holding ``tool`` for ``task``."""
    from grasp_stabilizer.services.sim_hand.driver import SimHandDriver

    def make(seed: int, with_task: bool) -> SimulatedHand:
        return SimHandDriver.from_config(cfg, task, tool, seed, in_process=True)  # type: ignore[arg-type, return-value]

    return make


def collect_search(
    cfg: Config,
    plant_factory: PlantFactory,
    steps: int,
    episode_steps: int,
    seed: int,
    on_step: Callable[[int], None] | None = None,
) -> list[Episode]:
    """Random search (cfg.search.mode) while holding the tool, re-grasping every ``episode_steps``.

    (choice) Re-grasping between episodes keeps the search from spending its minutes on a tool
    that has slid to the end of its travel; windows never cross episodes.
    """
    episodes: list[Episode] = []
    search = RandomSearch(cfg.search, cfg.limits, cfg.hand.n_muscles, seed=seed)
    done = 0
    ep_k = 0
    while done < steps:
        n = min(episode_steps, steps - done)
        hand = plant_factory(seed * 1000 + ep_k, False)
        hand.connect()
        l0 = hand.grasp_posture_m()
        search.u = np.zeros(cfg.hand.n_muscles)  # every episode starts at the feedforward posture
        s_rows, i_rows, u_rows = [], [], []
        try:
            loop = one_step_delay(
                hand.read,
                lambda u, l0=l0, hand=hand: hand.write(target_length_m(u, l0)),
                n,
                lambda raw, u: search.next(),
                np.zeros(cfg.hand.n_muscles),
            )
            for raw, u_cur in loop:
                s_rows.append(contact_state(raw))
                i_rows.append(control_state(raw))
                u_rows.append(u_cur)
                done += 1
                if on_step:
                    on_step(done)
        finally:
            hand.close()
        episodes.append(
            Episode(np.array(s_rows), np.array(i_rows), np.array(u_rows), {"seed": seed * 1000 + ep_k, "mode": cfg.search.mode})
        )
        ep_k += 1
    return episodes


def collect_task_search(cfg: Config, task: str, tool: Any, episodes: int, steps: int, seed: int) -> list[Episode]:
    """Variable Search while the task motion runs (MuJoCo hand, in the task range ``search.task_*``),
    the arm's plan recorded with every step (row t: the plan's first row at step t); an episode
    ends after ``steps`` or when the tool is let go, and episodes go on until ``episodes * steps``
    rows are in (at most ``TASK_SEARCH_MAX_RECORDINGS * episodes``). The in-process twin of the
    collector's ``during_task`` recordings (``SystemClient.collect_during_task``)."""
    from grasp_stabilizer.services.sim_hand.driver import SimHandDriver

    lim = cfg.limits.model_copy(update={"u_min": cfg.search.task_u_min, "u_max": cfg.search.task_u_max})
    out: list[Episode] = []
    for e in range(TASK_SEARCH_MAX_RECORDINGS * episodes):
        if sum(len(ep.s) for ep in out) >= episodes * steps:
            break
        ep_seed = seed * 1000 + 500 + e
        hand = SimHandDriver.from_config(cfg, task, tool, ep_seed, in_process=True)  # type: ignore[arg-type]
        hand.connect()
        l0 = hand.grasp_posture_m()
        search = RandomSearch(cfg.search, lim, cfg.hand.n_muscles, seed=ep_seed)
        for _ in range(10):  # settle, as the collector's re-grasp does
            hand.write(l0)
            hand.read()
        hand.start_task()
        s_rows, i_rows, u_rows, plan_rows, u = [], [], [], [], np.zeros(cfg.hand.n_muscles)
        for _ in range(steps):
            raw = hand.read()
            if hand.released_at_s is not None:
                break
            s_rows.append(contact_state(raw))
            i_rows.append(control_state(raw))
            u_rows.append(u)
            plan_rows.append(hand.plan(1)[0])
            u_next = search.next()
            hand.write(target_length_m(u, l0))
            u = u_next
        hand.close()
        out.append(
            Episode(
                np.array(s_rows),
                np.array(i_rows),
                np.array(u_rows),
                {"seed": ep_seed, "during_task": True, "plan_features": list(hand.plan_features)},
                plan=np.array(plan_rows),
            )
        )
    return out


Controller = Callable[[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]], NDArray[np.float64]]


@dataclass
class TrialResult:
    """One tool-use trial: L_eval per step and ground truth."""

    l_eval: NDArray[np.float64]
    u: NDArray[np.float64]
    tool_slide_mm: float
    tool_rot_deg: float
    released_at_s: float | None = None
    step_ms: list[float] = field(default_factory=list)
    loop_s: float = 0.0  # wall time of the task's steps (not the grasp): for the real-time factor
    loop_cpu_s: float = 0.0  # this thread's CPU time over the same steps: what the steps cost on one core

    def l_eval_ma_at(self, seconds: float, rate_hz: float) -> float:
        return l_eval_ma_at(self.l_eval, seconds, rate_hz)


def capture_s_keep(hand: SimulatedHand, cfg: Config, seconds: float = KEEP_S) -> NDArray[np.float64]:
    """``s_keep``: the contact state right after the feedforward grasp, averaged over ``seconds``
    of holding ``l_target_0`` (as hand-IO captures it on the bus)."""
    l0 = hand.grasp_posture_m()
    rows = []
    for _ in range(keep_steps(seconds, cfg.control.rate_hz)):
        hand.write(l0)
        rows.append(contact_state(hand.read()))
    return s_keep_of(rows)


def run_trial(
    cfg: Config, hand: SimulatedHand, seconds: float, controller: Controller | None, u_hold: NDArray[np.float64] | None = None
) -> TrialResult:
    """Grasp, capture ``s_keep``, run the task for ``seconds`` under ``controller`` (None: hold
    ``u_hold``, the feedforward grasp u = 0 by default)."""
    hand.connect()
    l0 = hand.grasp_posture_m()
    s_keep = capture_s_keep(hand, cfg)
    hand.start_task()
    le, us, ms = [], [], []

    def choose(raw: Any, u_cur: NDArray[np.float64]) -> NDArray[np.float64]:
        if controller is None:
            return u_cur
        t0 = time.perf_counter()
        u_next = controller(contact_state(raw), control_state(raw), s_keep, u_cur)
        ms.append((time.perf_counter() - t0) * 1e3)
        return u_next

    u0 = np.zeros(cfg.hand.n_muscles) if u_hold is None else np.asarray(u_hold, dtype=np.float64)
    t_loop, cpu_loop = time.perf_counter(), time.thread_time()
    try:
        for raw, u_cur in one_step_delay(
            hand.read, lambda u: hand.write(target_length_m(u, l0)), trial_steps(seconds, cfg.control.rate_hz), choose, u0
        ):
            le.append(l_eval(contact_state(raw), s_keep, cfg.stabilizer.c_loss))
            us.append(u_cur)
        # CPU clock read first here and last at the start, so that the CPU interval lies inside
        # the wall one (read the other way round, cpu_share came out above 1 by microseconds)
        loop_cpu_s = time.thread_time() - cpu_loop
        loop_s = time.perf_counter() - t_loop
    finally:
        hand.close()
    return TrialResult(
        np.array(le), np.array(us), hand.tool_slide_mm, hand.tool_rot_deg, hand.released_at_s, ms, loop_s, loop_cpu_s
    )


def stabilizer_controller(stab: Any) -> Controller:
    """Adapter from :class:`grasp_stabilizer.services.optimizer.engine.core.GraspStabilizer` to a :data:`Controller`."""

    def control(s_t, i_t, s_keep, u_sent):  # type: ignore[no-untyped-def]
        return stab.step(s_t, i_t, s_keep, u_sent=u_sent).u_next

    return control


def log_conditions(table: dict[str, dict[str, Any]], marks: list[float], log: Callable[[str], None]) -> None:
    """Print a condition table (L_eval at the marks, slide, turn, and optimiser time when known)."""
    with_opt = any("opt_median_ms" in row for row in table.values())
    with_effort = any("mean_tension_n" in row for row in table.values())
    log(
        "condition    "
        + "  ".join(f"L_eval@{int(s)}s" for s in marks)
        + "  slide_mm  rot_deg"
        + ("  opt_ms" if with_opt else "")
        + ("  tension_N  pred_err_T" if with_effort else "")
    )
    for name, row in table.items():
        vals = "  ".join(f"{row[mark_key(s)]:10.3f}" for s in marks)
        opt = row.get("opt_median_ms")
        tail = ("  -" if opt is None else f"  {opt:.2f}") if with_opt else ""
        if with_effort:
            t, pe = row.get("mean_tension_n"), row.get("pred_error_T")
            tail += f"  {'-' if t is None else f'{t:9.0f}'}  {'-' if pe is None else f'{pe:10.4f}'}"
        log(f"{name:<12} {vals}  {row['tool_slide_mm']:8.2f}  {row['tool_rot_deg']:7.1f}{tail}")


def run_pipeline(
    cfg: Config,
    plant_factory: PlantFactory | None = None,
    search_steps: int | None = None,
    episode_steps: int = 180,
    eval_seconds: float = 60.0,
    seed: int = 0,
    log: Callable[[str], None] = print,
    train_progress: Callable[[int, int, float, float], None] | None = None,
) -> dict[str, Any]:
    """Search -> train -> a hammering trial with and without the stabilizer; returns the figures."""
    from grasp_stabilizer.services.optimizer.engine.core import GraspStabilizer
    from grasp_stabilizer.services.trainer.core import train_model
    from grasp_stabilizer.shared.model.predictive_model import ModelHeader
    from grasp_stabilizer.shared.model.torch_model import fold

    plant_factory = plant_factory or synthetic_plant(cfg)
    steps = search_steps or cfg.search.steps
    t0 = time.perf_counter()
    episodes = collect_search(cfg, plant_factory, steps, episode_steps, seed)
    t_search = time.perf_counter() - t0
    log(f"search: {steps} steps of {cfg.search.mode} search in {len(episodes)} episodes ({t_search:.1f} s)")
    result = train_model(episodes, cfg, progress=train_progress)
    log(
        f"train: {cfg.train.epochs} epochs on {result.n_train} windows in {result.seconds:.1f} s ({result.device}); "
        f"test L_origin {result.test_loss[-1]:.4f} vs {result.hold_test_loss:.4f} for 'no change'"
    )
    header = ModelHeader.from_config(cfg, train_loss=result.train_loss[-1], test_loss=result.test_loss[-1])
    net = fold(result.model, header, cfg.stabilizer.dtype)  # type: ignore[arg-type]
    trials: dict[str, TrialResult] = {}
    trials["none"] = run_trial(cfg, plant_factory(10_000 + seed, True), eval_seconds, None)
    stab = GraspStabilizer(net, cfg, rng=seed)
    trials["stabilizer"] = run_trial(cfg, plant_factory(10_000 + seed, True), eval_seconds, stabilizer_controller(stab))
    rate = cfg.control.rate_hz
    marks = list(marks_within(eval_seconds))
    table = {
        name: TrialSummary.of(
            tr.l_eval,
            eval_seconds,
            rate,
            tool_slide_mm=tr.tool_slide_mm,
            tool_rot_deg=tr.tool_rot_deg,
            released_at_s=tr.released_at_s,
            extra={"opt_median_ms": float(np.median(tr.step_ms)) if tr.step_ms else None},
        ).row(eval_seconds)
        for name, tr in trials.items()
    }
    log_conditions(table, marks, log)
    return {
        "search_steps": steps,
        "train_seconds": result.seconds,
        "train_loss": result.train_loss,
        "test_loss": result.test_loss,
        "hold_test_loss": result.hold_test_loss,
        "conditions": table,
        "trials": trials,
        "model": result.model,
    }

"""A trial seen from the bus: what its subscribers record while it runs (:class:`TrialRecording`),
and the figures of a trial (:class:`TrialFigures`; :class:`HandTrialFigures` for a hand without a
simulator). :class:`grasp_stabilizer.apps.system.client.SystemClient` runs the trials."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from grasp_stabilizer.shared.contracts.msgs import (
    ArmPlan,
    Command,
    GripForecast,
    HandState,
    OptimizerStats,
    ReflexRecord,
    SimTruth,
)
from grasp_stabilizer.shared.contracts.units import tension_model_to_n
from grasp_stabilizer.shared.model.evaluation import spread
from grasp_stabilizer.shared.model.losses import l_eval, l_eval_ma_at


class TrialFailed(RuntimeError):
    """A trial could not run to its end (a service died, the simulation diverged, it stalled)."""


class _LEvalSeries:
    """What a trial's L_eval series answers: its 2 s average at a mark."""

    l_eval: np.ndarray

    def l_eval_ma_at(self, seconds: float, rate_hz: float) -> float:
        return l_eval_ma_at(self.l_eval, seconds, rate_hz)


def summed_tension_n(states: list[HandState], n_muscles: int) -> np.ndarray:
    """The summed muscle tension of each state, N (the grip effort)."""
    return np.array([float(np.sum(tension_model_to_n(np.array(r.s[:n_muscles])))) for r in states])


@dataclass
class TrialFigures(_LEvalSeries):
    """A trial seen from the bus: L_eval per step, the commands, ground truth."""

    l_eval: np.ndarray
    u: np.ndarray
    steps: list[int]
    truth: dict[str, Any]
    command_steps_ok: bool
    model_versions: set[str]
    tool_slide_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))  # ground truth per step of the trial
    tool_rot_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    opt_ms: list[float] = field(default_factory=list)  # the optimiser's time per step, when it commanded
    phase_rad: list[float | None] = field(default_factory=list)  # the task motion's phase per step (ground truth)
    tension_n: np.ndarray = field(default_factory=lambda: np.zeros(0))  # summed muscle tension per step, N
    pred_error: list[tuple[int, float, float]] = field(default_factory=list)  # (step, 1 step ahead, T ahead): the model's error
    version_per_step: list[str] = field(default_factory=list)  # the model behind each step's command (online adaptation swaps it)
    commands: list[list[float] | None] = field(
        default_factory=list
    )  # the controller's command answering each step (None: none came)
    effort_tension_n: np.ndarray = field(
        default_factory=lambda: np.zeros(0)
    )  # summed tension per step over all controlled steps (pre-roll included), N
    load_n: np.ndarray = field(
        default_factory=lambda: np.zeros(0)
    )  # the tool's load on the hand over the trial, every load_dt_s (ground truth)
    load_tension_n: np.ndarray = field(
        default_factory=lambda: np.zeros(0)
    )  # the summed tension at the same samples (no sensor noise)
    load_dt_s: float = 0.0
    plan_steps: int = 0  # steps answered by a controller that takes the arm's plan ...
    plan_fallbacks: int = 0  # ... of which without a fresh plan
    channel_tension_n: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # per step and channel, N
    arm_amplitude_m: np.ndarray = field(
        default_factory=lambda: np.zeros(0)
    )  # the arm's planned stroke amplitude for each step's period (0: at rest), NaN where no plan came
    forecast_holds: list[bool | None] = field(
        default_factory=list
    )  # the grip forecast made at each step: whether it said the grip holds (None: no or an uncalibrated forecast)
    stroke_scale: np.ndarray = field(
        default_factory=lambda: np.zeros(0)
    )  # the arm's stroke scale at each step (1: as planned; below: slowed, uniformly or by listening)
    forecast_p_slip: list[float | None] = field(
        default_factory=list
    )  # the forecast's classifier's chance that the grip will not hold (None: no classifier)
    forecast_features: list[list[float] | None] = field(
        default_factory=list
    )  # the classifier's inputs at each step (None: no forecast), what a calibration fits on
    timing: "StepTiming | None" = None  # per step: the state's age, the command's, the held steps (the wall clock)
    reflex: list[ReflexRecord] = field(default_factory=list)  # the reflex squeezes that went out during the trial
    truths: list[SimTruth] = field(default_factory=list)  # every reading's ground truth over the trial, in order


@dataclass
class StepTiming:
    """A trial's timing per step, on the wall clock: how old each state was when the command
    answering it was made, how old each command was when the hand first ran on it, and the steps
    at which the hand held its last command because none came in time."""

    state_age_ms: list[float | None]
    cmd_age_ms: list[float | None]
    held: list[bool]
    steps: list[int] = field(default_factory=list)  # the step of each entry of held (and cmd_age_ms)

    def summary(self) -> dict[str, Any]:
        stats = spread
        return {
            "state_age_ms": stats(self.state_age_ms),
            "cmd_age_ms": stats(self.cmd_age_ms),
            "held_steps": [self.steps[k] if self.steps else k for k, h in enumerate(self.held) if h],
            "held_share": float(np.mean(self.held)) if self.held else 0.0,
        }


@dataclass
class HandTrialFigures(_LEvalSeries):
    """A stabilized run on a hand without a simulator: what the hand state alone tells."""

    l_eval: np.ndarray
    u: np.ndarray
    steps: list[int]
    tension_n: np.ndarray  # summed muscle tension per step, N
    counters: dict[str, int]
    model_versions: set[str]


@dataclass
class GroundTruth:
    """The simulator's ground truth over a trial's steps."""

    truth: dict[str, Any]  # at the trial's last step
    slide_mm: np.ndarray
    rot_deg: np.ndarray
    phase_rad: list[float | None]
    load_n: np.ndarray
    load_tension_n: np.ndarray
    load_dt_s: float
    stroke_scale: np.ndarray = field(default_factory=lambda: np.zeros(0))


def reading_of(st: HandState) -> int:
    """The driver reading a state ends on (its step where the sensors read at the control rate)."""
    return st.step if st.reading is None else st.reading


class TrialRecording:
    """What a simulated trial's subscribers record, by step: the controlled states, every command,
    the optimizer's stats, the arm's planned amplitude and the ground truth; the first failure the
    simulation reports. Done once ``wanted`` controlled states are in. ``own``: this client answers
    every state itself with u = 0 (feedforward, so the lockstep hand runs at full speed)."""

    def __init__(self, bus: Any, n_muscles: int, wanted: int, own: bool, until_step: int | None = None):
        """``until_step``: done at the first controlled state of that step or later (real time: the
        hand does not wait, so the count of states in a window of steps may fall short of ``wanted``)."""
        self.bus, self.n_muscles, self.wanted, self.own = bus, n_muscles, wanted, own
        self.until_step = until_step
        self.reflex: list[ReflexRecord] = []
        self.rows: list[HandState] = []
        self.cmds: list[Command] = []
        self.stats: dict[int, OptimizerStats] = {}
        self.amplitude: dict[int, float] = {}
        self.forecast: dict[int, bool | None] = {}
        self.p_slip: dict[int, float | None] = {}
        self.features: dict[int, list[float]] = {}
        self.truths: dict[int, SimTruth] = {}
        self.failure: list[str] = []
        self.done = threading.Event()
        self.cv = threading.Condition()

    def subscribe(self) -> list[Any]:
        """The trial's subscribers (undeclare each when the trial ends)."""
        return [
            self.bus.subscribe("hand/state", self.on_state),
            self.bus.subscribe("hand/command", self.on_cmd),
            self.bus.subscribe("sim/truth", self.on_truth),
            self.bus.subscribe("optimizer/stats", self.on_stats),
            self.bus.subscribe("arm/plan", self.on_plan),
            self.bus.subscribe("grip/forecast", self.on_forecast),
            self.bus.subscribe("hand/reflex", self.on_reflex),
        ]

    def on_reflex(self, r: ReflexRecord) -> None:
        with self.cv:
            self.reflex.append(r)

    def on_state(self, st: HandState) -> None:
        if st.mode != "stabilize" or self.done.is_set():
            return
        with self.cv:
            self.rows.append(st)
            self.cv.notify_all()
        if self.own:
            self.bus.publish("hand/command", Command(step=st.step, controller="feedforward", u=[0.0] * self.n_muscles))
        if (self.until_step is None and len(self.rows) >= self.wanted) or (
            self.until_step is not None and st.step >= self.until_step
        ):
            self.done.set()

    def on_cmd(self, c: Command) -> None:
        # kept after the last state too: the command answering the last-but-one state reaches
        # this subscriber on its own path, and may come after the state it caused
        with self.cv:
            self.cmds.append(c)
            self.cv.notify_all()

    def on_stats(self, s: OptimizerStats) -> None:
        # by step, kept after the last state too (they come on their own path, after the
        # command): the trial's figures are then those of its steps, whenever each arrived
        with self.cv:
            self.stats[s.step] = s
            self.cv.notify_all()

    def on_plan(self, p: ArmPlan) -> None:
        # row 0 is the period from this reading to the next: work (amplitude > 0) or rest
        if "amplitude_m" in p.features and p.values:
            with self.cv:
                self.amplitude[p.step] = float(p.values[p.features.index("amplitude_m")])

    def on_forecast(self, f: GripForecast) -> None:
        with self.cv:  # by step, like the stats: it comes after its command, on its own path
            self.forecast[f.step] = f.holds
            self.p_slip[f.step] = f.p_slip
            self.features[f.step] = list(f.features)
            self.cv.notify_all()

    def on_truth(self, t: SimTruth) -> None:
        with self.cv:
            self.truths[t.step] = t
            if t.error and not self.failure:
                self.failure.append(f"simulation failed at step {t.step}: {t.error}")
            self.cv.notify_all()

    def wait_truth(self, last: int) -> None:
        """Until the ground truth of reading ``last`` is in; :class:`TrialFailed` if it does not come,
        or the simulation failed."""
        with self.cv:
            if not self.cv.wait_for(lambda: last in self.truths, timeout=10.0):
                raise TrialFailed(f"no ground truth for step {last}")
            if self.failure:
                raise TrialFailed(self.failure[0])

    def wait_answers(
        self, rows: list[HandState], controlled: list[HandState], controller: str, last: int, stats_every: int = 1
    ) -> tuple[list[Command], list[OptimizerStats]]:
        """``controller``'s commands of the trial (before step ``last``), and the optimizer's stats
        of the controlled steps. ``stats_every``: the optimizer's ``stats_every_steps`` (it reports
        one step in that many, at a phase of its own per hand: the wait is for the last report due,
        not for a report of every step)."""
        answered = {r.step for r in rows[1:-1]}
        with self.cv:  # every controlled step's command, or as many as come within a few seconds
            self.cv.wait_for(lambda: answered <= {c.step for c in self.cmds if c.controller == controller}, timeout=5.0)
            mine = [c for c in self.cmds if c.controller == controller and c.step < last]  # the trial's, not the hold's
            if controller == "optimizer":  # and the stats the optimizer sent after each of them
                steps = {c.step for c in mine}
                if stats_every <= 1 or not steps:
                    self.cv.wait_for(lambda: steps <= set(self.stats), timeout=5.0)
                else:  # a report of one of the last stats_every steps answered is the last one due
                    due = max(steps) - stats_every
                    self.cv.wait_for(lambda: any(k > due for k in self.stats), timeout=5.0)
                if self.forecast:  # an optimizer that forecasts sends one after each step's stats
                    self.cv.wait_for(lambda: steps <= set(self.forecast), timeout=5.0)
            first_controlled = controlled[0].step if controlled else last
            ours = [self.stats[k] for k in sorted(self.stats) if first_controlled <= k < last]
        return mine, ours

    def ground_truth(self, rows: list[HandState], last: int) -> GroundTruth:
        """The ground truth of every step of ``rows``; :class:`TrialFailed` where a step has none."""
        truths = self.truths
        truth = truths[last].model_dump()
        at = [reading_of(r) for r in rows]
        missing = [k for k in at if k not in truths]
        if missing:
            raise TrialFailed(f"no ground truth for {len(missing)} steps (first reading {missing[0]})")
        slide = np.array([truths[k].tool_slide_mm for k in at])
        rot = np.array([truths[k].tool_rot_deg for k in at])
        phase = [truths[k].phase_rad for k in at]
        # the load samples of the trial's periods: reading k's truth holds the period ending at k
        # (with the sensors faster than the control rate, every reading between two states)
        periods = [truths[k] for k in sorted(truths) if at[0] < k <= at[-1]] if len(rows) > 1 else []
        load = np.concatenate([t.load_n for t in periods]) if periods else np.zeros(0)
        load_t = np.concatenate([t.tension_n for t in periods]) if periods else np.zeros(0)
        scale = np.array([truths[k].stroke_scale for k in at])
        return GroundTruth(truth, slide, rot, phase, load, load_t, truths[last].load_dt_s, scale)

    def figures(
        self,
        rows: list[HandState],
        controlled: list[HandState],
        mine: list[Command],
        ours: list[OptimizerStats],
        gt: GroundTruth,
        s_keep: np.ndarray,
        c_loss: float,
    ) -> TrialFigures:
        """The trial's figures: ``rows`` from the task motion's start, ``controlled`` all the
        controller's steps (its effort), ``mine`` its commands, ``ours`` the optimizer's stats."""
        n = self.n_muscles
        opt_ms: list[float] = [x.opt_ms for x in ours]
        plan_use = [sum(x.plan_fallback is not None for x in ours), sum(bool(x.plan_fallback) for x in ours)]
        pred: list[tuple[int, float, float]] = [  # (step, error 1 step ahead, T steps ahead)
            (x.step, x.pred_error_1, x.pred_error_T) for x in ours if x.pred_error_1 is not None and x.pred_error_T is not None
        ]
        le = np.array([l_eval(np.array(r.s), s_keep, c_loss) for r in rows])
        by_step = {c.step for c in mine}
        ok = all(r.step in by_step for r in rows[1:-1])  # every step answered by a command naming it
        versions = {c.model_version for c in mine}
        by_version = {c.step: c.model_version for c in mine}
        tension = summed_tension_n(rows, n)
        by_u = {c.step: list(c.u) for c in mine}
        made = {c.step: c.made_s for c in mine}
        timing = StepTiming(
            [
                None if made.get(r.step) is None or r.sent_s is None else (made[r.step] - r.sent_s) * 1e3  # type: ignore[operator]
                for r in rows
            ],
            [r.cmd_age_ms for r in rows[1:]],
            [r.held for r in rows[1:]],
            [r.step for r in rows[1:]],
        )
        first_t, last_k = (rows[0].sent_s or 0.0), reading_of(rows[-1])
        with self.cv:
            reflex = [x for x in self.reflex if x.at_s >= first_t and x.reading <= last_k]
            truths = [self.truths[k] for k in sorted(self.truths) if reading_of(rows[0]) <= k <= last_k]
        return TrialFigures(
            le,
            np.array([r.u_applied for r in rows]),
            [r.step for r in rows],
            gt.truth,
            ok,
            versions,
            gt.slide_mm,
            gt.rot_deg,
            opt_ms if not self.own else [],
            gt.phase_rad,
            tension,
            [p for p in pred if p[0] >= rows[0].step],
            [by_version.get(r.step, "") for r in rows],
            [by_u.get(r.step) for r in rows],
            summed_tension_n(controlled, n),
            gt.load_n,
            gt.load_tension_n,
            gt.load_dt_s,
            plan_use[0],
            plan_use[1],
            np.array([tension_model_to_n(np.array(r.s[:n])) for r in rows]),
            np.array([self.amplitude.get(r.step, np.nan) for r in rows]),
            [self.forecast.get(r.step) for r in rows],
            gt.stroke_scale,
            [self.p_slip.get(r.step) for r in rows],
            [self.features.get(r.step) for r in rows],
            timing,
            reflex,
            truths,
        )

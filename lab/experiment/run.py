"""Running an experiment over the bus: the services launched, models made or taken from the cache, every trial of every condition."""

from __future__ import annotations

import os
import platform
import queue
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from grasp_stabilizer.lab.experiment import calibration
from grasp_stabilizer.lab.experiment.cache import ModelCache, cache_key
from grasp_stabilizer.lab.experiment.figures import failed_row, frontier_of, summarize, trial_row
from grasp_stabilizer.lab.experiment.fitting import fit_baselines, shaped_t_min
from grasp_stabilizer.lab.experiment.jobs import Job
from grasp_stabilizer.lab.experiment.plan import MOTION_FIELDS, Plan, TaskRun, split_arm
from grasp_stabilizer.lab.experiment.side_runs import run_long, run_training
from grasp_stabilizer.lab.experiment.study import SCRIPTED, SHAPED
from grasp_stabilizer.lab.seeds import describe as describe_seeds
from grasp_stabilizer.lab.seeds import trial_seeds
from grasp_stabilizer.lab.yardstick import commanded_coupling, forecast_hits, reflex_latency, stroke_coupling
from grasp_stabilizer.services.sim_hand import tasks as sim_tasks
from grasp_stabilizer.shared.contracts import controllers
from grasp_stabilizer.shared.contracts.config import Config, with_overrides
from grasp_stabilizer.shared.model.evaluation import (
    EVAL_MARKS_S,
    mark_key,
    trial_steps,
)
from grasp_stabilizer.shared.model.losses import moving_average

#: what a deal's lane puts in the offers' queue when it ends (with its deal's token)
_LANE_ENDED = object()


# --- running it over the bus ------------------------------------------------------------------------
@dataclass
class Harness:
    """What a running experiment needs: the processes, the client, the cache, where to log.

    ``lanes``: one client per simulated hand of the launch (``client`` is the first). Searches
    and training run on the first; trials are dealt to every lane at once. A lockstep trial's
    course depends on its seed alone (the optimizer serves each hand on its own, and its batched
    path equals the unbatched one), so lanes change the wall time, not a figure.
    """

    launch: Any
    client: Any
    cfg: Config
    cache: ModelCache
    log: Callable[[str], None] = print
    fresh: bool = False
    before_trial: Callable[["Harness", str, str, int], None] | None = None  # (self, run name, condition, trial): a test hook
    made: set[str] = field(default_factory=set)  # cache keys made by this run
    pre_roll_s: float = 0.0  # control from the grasp this long before the task motion
    lanes: list[Any] = field(default_factory=list)  # one client per hand; [client] when empty
    #: set when the run ends (done, failed, Ctrl-C): lanes take no more trials, nothing is restarted
    closing: threading.Event = field(default_factory=threading.Event)
    _revive_lock: threading.Lock = field(default_factory=threading.Lock)
    #: the grip forecast's classifiers calibrated on tracked trials (:mod:`.calibration`), per (tool,
    #: controller condition, model), for the conditions whose arm listens and their controller without it
    calibrated: dict[tuple[str, str, str, str], Any] = field(default_factory=dict)
    listening: set[tuple[str, str]] = field(default_factory=set)  # (tool, controller condition) to calibrate
    run_seed: int = 0  # the run's --seed (where its calibration seeds lie)
    _calibration_lock: threading.Lock = field(default_factory=threading.Lock)
    #: a saved run (``--settings-from``) whose fitted settings and firm curve this run takes instead of
    #: choosing its own: the real-time trials of a lockstep page, at the very settings it chose
    reference: dict[str, Any] | None = None
    _offered: queue.Queue[Any] = field(default_factory=queue.Queue)  # lanes come free mid-deal (offer_lane)
    _spawn: Any = None  # the thread services are restarted on (revive)

    def __post_init__(self) -> None:
        self.lanes = self.lanes or [self.client]

    def revive(self) -> None:
        """Restart whatever service died (a failed trial must not take the next ones with it)."""
        from grasp_stabilizer.apps.system.client import lane_services

        with self._revive_lock:  # lanes: one restart, the others wait for it
            dead = self.launch.dead()
            if not dead or self.closing.is_set():  # (while the run stops, its services go: not a death)
                return
            self.log(f"restarting {', '.join(dead)} (exited)")
            for k, lane in enumerate(self.lanes):
                # process "sim_hand@hand1" is hand1's sim_hand: its token is on that lane's keys
                h = lane.cfg.bus.hand_id
                mine = tuple(n.split("@")[0] for n in dead if (k == 0 and "@" not in n) or n.endswith("@" + h))
                try:
                    lane.wait_gone(mine, timeout_s=15.0)  # so that "up" below is the new process
                except TimeoutError:
                    pass
            # spawned on one long-lived thread, never on the lane's or the model maker's: a service
            # stops with the thread that started it (launch's PR_SET_PDEATHSIG is per thread), and a
            # lane's thread ends with its deal
            self._spawner().submit(self.launch.revive).result()
            for k, lane in enumerate(self.lanes):
                lane.wait_up(lane_services(k), timeout_s=60.0)

    def _spawner(self) -> Any:
        """The one thread that restarts services for the whole run (it lives until the process ends)."""
        if self._spawn is None:
            from concurrent.futures import ThreadPoolExecutor

            self._spawn = ThreadPoolExecutor(max_workers=1, thread_name_prefix="spawner")
        return self._spawn

    @staticmethod
    def _model_run(run: TaskRun) -> TaskRun:
        """The run a tool's models are made for: its motion fields (bouts, jitter) left out."""
        if not any(k in MOTION_FIELDS for k in run.tool):
            return run
        # (name, task, tool, seconds): the tool's own name when it changes the tool too (a held-out
        # draw), the task's when only the motion changed; the task is the task either way
        return TaskRun(
            run.task if not {k for k in run.tool if k not in MOTION_FIELDS} else run.name,
            run.task,
            {k: v for k, v in run.tool.items() if k not in MOTION_FIELDS},
            run.seconds,
        )

    def models_cached(self, plan: Plan, run: TaskRun, modes: Iterable[str], search_seed: int, train_seed: int = 0) -> bool:
        """Whether :meth:`model` finds every one of ``modes`` in the cache (a lookup: nothing is
        made or asked): then making them takes no lane from the trials."""
        run = self._model_run(run)
        for mode in modes:
            for m in ("plan", mode) if mode == "plan-blind" else (mode,):
                k = cache_key(
                    self.cfg,
                    run.task,
                    run.tool,
                    m,
                    search_seed,
                    plan.search_episodes,
                    plan.episode_steps,
                    train_seed,
                    plan.epochs,
                )
                if (self.fresh and k not in self.made) or self.cache.get(k) is None:
                    return False
        return True

    def model(self, plan: Plan, run: TaskRun, mode: str, search_seed: int, train_seed: int = 0) -> dict[str, Any]:
        """Search data and a trained model for ``run``'s tool (from the cache when it has them).
        Models are per tool, not per motion schedule: a tool's motion fields (bouts, jitter) are
        left out of the search and the cache key, so the tool used in bouts or at an irregular
        tempo runs over the very models of the tool (a user trains once per tool)."""
        run = self._model_run(run)
        from grasp_stabilizer.shared.contracts.msgs import ModelQuery

        if mode == "plan-blind":  # the motion-aware model's very data, trained without the plan: the ablation
            base = self.model(plan, run, "plan", search_seed, train_seed)
            k = cache_key(
                self.cfg, run.task, run.tool, mode, search_seed, plan.search_episodes, plan.episode_steps, train_seed, plan.epochs
            )
            hit = self.cache.get(k) if (not self.fresh or k in self.made) else None
            if hit is None:
                t0 = time.perf_counter()
                version = self.client.train(base["datasets"], epochs=plan.epochs, seed=train_seed, plan_features=[])
                # its own curves, from its own artifact: never the plan model's (the data are shared, the model is not)
                hit = {
                    **base,
                    **self._curves(version),
                    "model_version": version,
                    "mode": mode,
                    "train_s": time.perf_counter() - t0,
                    "search_s": 0.0,
                }
                self.cache.put(k, hit)
                self.made.add(k)
                self.log(f"{run.name}: {mode} model {version} on the plan model's data, without the plan")
            return hit
        k = cache_key(
            self.cfg, run.task, run.tool, mode, search_seed, plan.search_episodes, plan.episode_steps, train_seed, plan.epochs
        )
        # --fresh ignores what earlier runs made, not what this run made a moment ago
        hit = self.cache.get(k) if (not self.fresh or k in self.made) else None
        if hit is not None:
            try:
                rep = self.client.bus.query("model/get", ModelQuery(version=hit["model_version"]), timeout_s=30.0)
                if rep.ok:
                    self.log(f"{run.name}: {mode} model {hit['model_version']} from the cache ({k})")
                    return hit
            except Exception:  # noqa: BLE001 - a stale cache entry: make it again
                pass
        t0 = time.perf_counter()
        self.revive()
        ids = []
        # "task": the static Variable Search mixed with search during the task motion (the adaptive model)
        static_mode = "variable" if mode in ("task", "plan") else mode
        for e in range(plan.search_episodes):
            sim_seed = search_seed * 1000 + e
            self.client.control(op="set_mode", mode="hold")
            self.client.reset(seed=sim_seed, task=run.task, tool=run.tool)
            ids.append(self.client.collect(plan.episode_steps, mode=static_mode, seed=sim_seed, tool=run.name))
        if mode in ("task", "plan"):
            n_task = 2 if plan.quick else self.cfg.search.task_episodes
            tool = dict(run.tool)
            if mode == "plan" and not tool.get("bout_work_s"):  # the plan model's search runs in bouts
                tool.update(bout_work_s=self.cfg.search.plan_bouts_s[0], bout_rest_s=self.cfg.search.plan_bouts_s[1])
            ids += self.client.collect_during_task(n_task, plan.episode_steps, search_seed, run.task, tool, run.name)
        t_search = time.perf_counter() - t0
        from grasp_stabilizer.services.sim_hand.sim import HandSim

        version = self.client.train(
            ids, epochs=plan.epochs, seed=train_seed, plan_features=list(HandSim.PLAN_FEATURES) if mode == "plan" else []
        )
        curves = self._curves(version)
        t_train = time.perf_counter() - t0 - t_search
        entry = {
            "model_version": version,
            "datasets": ids,
            "mode": mode,
            "task": run.task,
            "tool": run.tool,
            "search_seed": search_seed,
            "train_seed": train_seed,
            **curves,
            "search_s": t_search,
            "train_s": t_train,
        }
        self.cache.put(k, entry)
        self.made.add(k)
        searched = (
            f"variable search {plan.search_episodes} x {plan.episode_steps} steps + {len(ids) - plan.search_episodes} "
            f"episodes during the task motion" + (" (in bouts, the arm's plan recorded)" if mode == "plan" else "")
            if mode in ("task", "plan")
            else f"{mode} search {plan.search_episodes} x {plan.episode_steps} steps"
        )
        self.log(
            f"{run.name}: {searched} in {t_search:.1f} s, "
            f"model {version} in {t_train:.1f} s (test L_origin {curves['test_loss'][-1] if curves['test_loss'] else float('nan'):.4f})"
        )
        return entry

    def _curves(self, version: str) -> dict[str, Any]:
        """A trained model's curves, from its artifact itself (progress messages may be coalesced on the way)."""
        from grasp_stabilizer.shared.contracts.msgs import ModelQuery
        from grasp_stabilizer.shared.model.predictive_model import read_artifact

        rep = self.client.bus.query("model/get", ModelQuery(version=version), timeout_s=30.0)
        header, _ = read_artifact(rep.artifact)
        return {"train_loss": header.train_curve, "test_loss": header.test_curve, "hold_test_loss": header.hold_test_loss}

    def trial(
        self,
        run: TaskRun,
        condition: str,
        trial_seed: int,
        models: dict[str, Any],
        client: Any = None,
        settings: dict[str, Any] | None = None,
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """One trial of ``condition`` on the hand of ``client`` (default: the first): (the JSON
        row, the time series for the plots). ``settings``: overrides of the condition's settings
        (a baseline's, fitted on tuning seeds: :mod:`.fitting`)."""
        from grasp_stabilizer.apps.system import TrialFailed

        client = client or self.client

        ctrl_condition, arm = split_arm(condition)
        algorithm, which, own = controllers.condition(ctrl_condition)
        settings = {**own, **(settings or {})}
        tool = {**run.tool, **arm}
        classifier = None
        rate = self.cfg.control.rate_hz
        try:
            self.revive()
            # every condition runs through the optimizer service, its registered controller over
            # the model its condition names (if any)
            version = None
            if which is not None:
                entry = models.get(which)
                if isinstance(entry, Exception) or entry is None:
                    raise TrialFailed(f"no {which} model: {entry}")
                version = entry["model_version"]
                if (run.name, ctrl_condition) in self.listening:
                    classifier = self.calibrate(run, ctrl_condition, version, client, settings)
            client.configure_optimizer(
                algorithm=algorithm, model_version=version, seed=trial_seed % 2**31, settings=settings, grip_classifier=classifier
            )
            steps = trial_steps(run.seconds, rate)
            tr = client.trial(
                steps, "optimizer", seed=trial_seed, task=run.task, tool=tool, pre_roll_steps=round(self.pre_roll_s * rate)
            )
        except Exception as err:  # noqa: BLE001 - reported in the JSON, the next trial runs
            return failed_row(trial_seed, f"{type(err).__name__}: {err}"), {}
        rule = sim_tasks.get(run.task).holding
        row = trial_row(
            trial_seed,
            tr.l_eval,
            tr.u,
            tr.truth,
            tr.opt_ms if controllers.get(algorithm).timed else [],
            run.seconds,
            rate,
            phase_rad=tr.phase_rad,
            phase_mark_rad=sim_tasks.get(run.task).phase_mark,
            tension_n=tr.tension_n,
            pred_error=tr.pred_error if which is not None else None,
            effort_tension_n=tr.effort_tension_n,
            coupling=commanded_coupling(tr.u, tr.load_n, tr.load_dt_s, 1.0 / rate, self.stroke_s(run)),
            tension_coupling=(
                stroke_coupling(tr.load_tension_n, tr.load_n, tr.load_dt_s, self.stroke_s(run)) if len(tr.load_n) else None
            ),
            slide_mm=tr.tool_slide_mm,
            turn_deg=tr.tool_rot_deg,
            channel_tension_n=tr.channel_tension_n,
            arm_amplitude_m=tr.arm_amplitude_m,
            rule=rule,
        )
        # how often the grip forecast (grip/forecast) was right, stroke by stroke (None without one)
        released = tr.truth.get("released_at_s")
        row["forecast"] = forecast_hits(
            tr.forecast_holds,
            tr.phase_rad,
            tr.tool_slide_mm,
            tr.tool_rot_deg,
            self.cfg.model.horizon_T,
            rule.slide_mm,
            rule.turn_deg,
            released_index=None if released is None else int(released * rate),
            amplitude_m=tr.arm_amplitude_m,
            p_slip=tr.forecast_p_slip,
        )
        # the task's work, as the task defines it from the arm's path (for an arm that slows)
        row["arm_path_m"] = float(tr.truth.get("arm_path_m", 0.0))
        row["work_m"] = sim_tasks.get(run.task).work_m(row["arm_path_m"])
        row["stroke_scale_mean"] = float(np.mean(tr.stroke_scale)) if len(tr.stroke_scale) else None
        # on the wall clock: the states' and commands' ages, the held steps, the reflex's latency
        row["timing"] = tr.timing.summary() if tr.timing is not None else None
        row["reflex"] = reflex_latency(tr.truths, tr.reflex)
        ma = moving_average(tr.l_eval, max(1, round(2.0 * rate)))
        series = {"l_eval_ma": [round(float(x), 5) for x in ma], "tool_slide_mm": [round(float(x), 3) for x in tr.tool_slide_mm]}
        return row, series

    def calibrate(self, run: TaskRun, ctrl_condition: str, version: str, client: Any, settings: dict[str, Any]) -> Any:
        """The grip forecast's classifier for ``ctrl_condition`` over model ``version`` on ``run``'s
        tool, from tracked trials of it on calibration seeds (:mod:`.calibration`; once per run:
        the other lanes wait for it); None where they gave none."""
        key = (run.name, ctrl_condition, version, repr(sorted(settings.items())))
        with self._calibration_lock:
            if key in self.calibrated:
                return self.calibrated[key]
            algorithm = controllers.condition(ctrl_condition)[0]
            rule = sim_tasks.get(run.task).holding
            rate = self.cfg.control.rate_hz
            T = self.cfg.model.horizon_T
            labelled = []
            scales = calibration.arm_scales(self.cfg.sim_hand.listening.min_scale)
            for seed, scale in zip(calibration.calibration_seeds(self.run_seed, len(scales)), scales):
                client.configure_optimizer(algorithm=algorithm, model_version=version, seed=seed % 2**31, settings=settings)
                tr = client.trial(
                    trial_steps(run.seconds, rate),
                    "optimizer",
                    seed=seed,
                    task=run.task,
                    tool={**run.tool, "arm_scale": scale},
                    pre_roll_steps=round(self.pre_roll_s * rate),
                )
                released = tr.truth.get("released_at_s")
                labelled.append(
                    calibration.labelled_steps(
                        tr.forecast_features,
                        tr.tool_slide_mm,
                        tr.tool_rot_deg,
                        T,
                        rule,
                        released_index=None if released is None else int(released * rate),
                    )
                )
            clf = calibration.fit(labelled, T, rule)
            self.calibrated[key] = clf
            if clf is None:
                self.log(f"{run.name}: {ctrl_condition}: the calibration trials gave no labelled step; the model's own forecast")
            else:
                acc = "-" if clf.test_accuracy is None else f"{clf.test_accuracy:.2f}"
                held = "-" if clf.test_held is None else f"{clf.test_held:.2f}"
                self.log(
                    f"{run.name}: {ctrl_condition}: the grip forecast calibrated on {len(labelled)} tracked trials "
                    f"({clf.train_windows} steps, {clf.train_held:.0%} held); right on {acc} of the last trial's steps ({held} held)"
                )
            return clf

    def reference_of(self, run: TaskRun) -> dict[str, Any] | None:
        """``run``'s tool in the reference run (``--settings-from``), or None (no reference given);
        an error where the reference has not run that tool."""
        if not self.reference:
            return None
        exps = self.reference.get("experiments", {})
        if run.name not in exps:
            raise ValueError(f"--settings-from: the reference run has no {run.name!r} (it has {', '.join(exps) or 'no tool'})")
        return exps[run.name]

    @staticmethod
    def stroke_s(run: TaskRun) -> float:
        """One stroke of ``run``'s motion, s: its tool's nominal cycle at its speed (the plan's)."""
        from grasp_stabilizer.services.sim_hand.scene import tool_params

        tp = tool_params(run.task, **run.tool)  # type: ignore[arg-type]
        return float(tp.period_s / tp.speed)

    def run_task(self, plan: Plan, run: TaskRun) -> dict[str, Any]:
        """Every trial of every condition on one tool.

        With several lanes, the tool's models are made on the first (its search, then training:
        about one core) while the conditions that need no model - the firm curve first, then the
        others - run on the rest; then every lane runs the conditions over the models."""
        from grasp_stabilizer.services.sim_hand.scene import tool_params

        t0 = time.perf_counter()
        tp = tool_params(run.task, **run.tool)  # type: ignore[arg-type]
        conds = run.conditions or plan.conditions
        models: dict[str, Any] = {}
        self.run_seed = plan.seed
        # a condition whose arm listens gets its forecast calibrated on tracked trials, and so does
        # its controller without that arm (the same forecast, for a fair record)
        self.listening |= {(run.name, split_arm(c)[0]) for c in conds if split_arm(c)[1].get("arm_listens")}

        modes = sorted({controllers.condition(split_arm(c)[0])[1] for c in conds} - {None})  # type: ignore[type-var]

        def make_models() -> None:
            for mode in modes:
                if self.closing.is_set():
                    return
                try:
                    models[mode] = self.model(plan, run, mode, search_seed=plan.seed)
                except Exception as err:  # noqa: BLE001 - the trials that need it report it
                    self.log(f"[red]{run.name}: {mode} model failed: {err}[/red]")
                    models[mode] = err

        needs_model = {c for c in conds if controllers.condition(split_arm(c)[0])[1] is not None}
        maker = None
        made = threading.Event()
        while not self._offered.empty():  # an offer from an earlier tool's maker that no deal took
            self._offered.get_nowait()

        def make_then_join() -> None:
            try:
                make_models()
            finally:
                made.set()
                self.offer_lane(self.lanes[0])  # a deal running now takes the first lane in as well

        def free_lanes() -> list[Any]:
            """The lanes the trials may take now: all but the first while it makes the models."""
            return self.lanes if made.is_set() else self.lanes[1:]

        if (
            len(self.lanes) > 1
            and needs_model
            and len(needs_model) < len(conds)
            and not self.models_cached(plan, run, modes, plan.seed)  # from the cache in a moment: no lane sits out
        ):
            maker = threading.Thread(target=make_then_join, name="models", daemon=True)
            maker.start()
        else:
            make_models()
            made.set()
        conditions: dict[str, list[dict[str, Any]]] = {}
        series: dict[str, list[dict[str, Any]]] = {}
        rule = sim_tasks.get(run.task).holding
        # the baselines' settings first, fitted on tuning seeds (never on the trials that report them),
        # or those a reference run fitted (its firm curve then gives T_min too)
        ref = self.reference_of(run)
        tuning = dict(ref.get("tuning") or {}, taken_from=self.reference.get("command", "")) if ref else None  # type: ignore[union-attr]
        if tuning is None:
            tuning = fit_baselines(self, plan, run, conds, models, free_lanes)
        fitted = tuning.get("fitted", {})
        curve = controllers.frontier() + ":"
        on_curve = lambda c: c.startswith(curve) and "@" not in c  # noqa: E731 - a level with another arm is no point of the curve
        self.run_trials(plan, run, tuple(c for c in conds if on_curve(c)), models, conditions, series, lanes=free_lanes())
        if plan.refine_frontier:
            # the firm curve at 1 mm, then the half level below the lightest that holds: T_min to
            # 0.5 mm for 7 levels' trials instead of 11 (the curve falls with the level)
            tl = frontier_of(summarize(conditions, run.seconds, rule), rule)["t_min_level_mm"]
            extra = f"{curve}{tl - 0.5:g}" if tl is not None and tl >= 0.5 and f"{curve}{tl - 0.5:g}" not in conditions else None
            if extra:
                self.log(f"{run.name}: the lightest whole-mm squeeze that holds is {tl:g} mm; measuring {extra}")
                self.run_trials(plan, run, (extra,), models, conditions, series, lanes=free_lanes())
        rest = tuple(c for c in conds if not on_curve(c))
        if maker is None:  # one lane, or nothing to overlap: trial-major over every condition
            self.run_trials(plan, run, rest, models, conditions, series, fitted=fitted)
        else:
            free = tuple(c for c in rest if c not in needs_model)
            self.run_trials(plan, run, free, models, conditions, series, lanes=free_lanes(), fitted=fitted)
            maker.join()
            self.run_trials(plan, run, tuple(c for c in rest if c in needs_model), models, conditions, series, fitted=fitted)
        conditions = {c: conditions[c] for c in [*conds, *[c for c in conditions if c not in conds]] if c in conditions}
        series = {c: series[c] for c in conditions}
        models_out = {
            m: (
                {"error": str(e)}
                if isinstance(e, Exception)
                else {k: e[k] for k in ("model_version", "datasets", "search_s", "train_s")}
                | {"final_test_loss": e["test_loss"][-1] if e["test_loss"] else None}
            )
            for m, e in models.items()
        }
        summary = summarize(conditions, run.seconds, rule)
        if ref:
            # T_min from the reference's firm curve (and T_min_shaped from its firm-shaped), the ratios this run's
            firm = {c: v for c, v in ref["summary"].items() if c.startswith(curve) and c not in summary}
            frontier = frontier_of({**firm, **summary}, rule)
            frontier["t_min_from"] = "reference"
            theirs = ref["summary"].get(SHAPED)
            frontier.update(
                shaped_t_min(summary if SHAPED in summary or theirs is None else {**summary, SHAPED: theirs}, frontier)
            )
        else:
            frontier = frontier_of(summary, rule)
            frontier.update(shaped_t_min(summary, frontier))
        return {
            "task": {"name": run.task, "seconds": run.seconds, "rate_hz": self.cfg.control.rate_hz},
            "tool": tp.resolved(),
            "tool_overrides": run.tool,
            "conditions": conditions,
            "summary": summary,
            "frontier": frontier,
            "tuning": tuning or None,
            "holding_rule": rule.describe(),
            "models": models_out,
            "series": series,
            # the level scheduled was fitted to (also under tuning.fitted), for pages that read it here
            "scheduled_level_mm": (fitted.get(SCRIPTED) or {}).get("controllers.scheduled.level_mm")
            if SCRIPTED in conditions
            else None,
            "wall_s": time.perf_counter() - t0,
        }

    def run_trials(
        self,
        plan: Plan,
        run: TaskRun,
        conds: tuple[str, ...],
        models: dict[str, Any],
        conditions: dict[str, list[dict[str, Any]]],
        series: dict[str, list[dict[str, Any]]],
        lanes: list[Any] | None = None,
        fitted: dict[str, dict[str, Any]] | None = None,
    ) -> None:
        """Every trial of ``conds`` on one tool, trial-major (each trial seed runs every condition),
        dealt to ``lanes`` (default: all) in that order; the rows go in trial order whichever lane
        ran them. ``fitted``: per condition, the settings fitted on tuning seeds."""
        for c in conds:
            conditions.setdefault(c, [])
            series.setdefault(c, [])
        seeds = trial_seeds(plan.seed_range, plan.trials, plan.seed)
        jobs = [
            # a baseline with another arm runs at the settings fitted for it with the task's arm
            Job((j, cond), cond, seeds[j], j, plan.trials, (fitted or {}).get(split_arm(cond)[0]))
            for j in range(plan.trials)
            for cond in conds
        ]
        done = self.deal(run, jobs, models, lanes)
        for job in jobs:
            row, ser = done[job.key]
            conditions[job.condition].append(row)
            series[job.condition].append(ser)

    def offer_lane(self, client: Any) -> None:
        """Offer a lane that just came free to the deal running now (if any takes it, it runs
        jobs from that deal's queue; a later deal asks for its lanes itself)."""
        self._offered.put(client)

    def _run_lanes(self, lanes: list[Any], lane: Callable[[Any], None], todo: queue.Queue[Job], token: object) -> None:
        """``lane`` on a thread per lane until every one has ended; a lane offered meanwhile (the
        first, done making a tool's models) starts too while jobs are left in ``todo``."""
        threads = [threading.Thread(target=lane, args=(c,), name=f"lane-{k}", daemon=True) for k, c in enumerate(lanes)]
        for t in threads:
            t.start()
        running = len(threads)
        while running:
            got = self._offered.get()
            if isinstance(got, tuple) and got and got[0] is _LANE_ENDED:
                running -= got[1] is token  # (an earlier, interrupted deal's lane ending: not ours)
            elif all(got is not c for c in lanes) and not todo.empty():
                lanes.append(got)
                threads.append(threading.Thread(target=lane, args=(got,), name=f"lane-{len(lanes) - 1}", daemon=True))
                threads[-1].start()
                running += 1
        for t in threads:
            t.join()

    def deal(
        self, run: TaskRun, jobs: list[Job], models: dict[str, Any], lanes: list[Any] | Callable[[], list[Any]] | None = None
    ) -> dict[Any, Any]:
        """Run ``jobs`` on ``lanes`` (default: all; a callable: asked now, the lanes free at this
        deal's start), each lane taking the next job when it is free;
        ``{job.key: (row, series)}``. A trial's failure is its row; a fault of the harness itself
        stops every lane and is raised."""
        done: dict[Any, tuple[dict[str, Any], dict[str, Any]]] = {}
        todo: queue.Queue[Job] = queue.Queue()
        for job in jobs:
            todo.put(job)
        failed: list[BaseException] = []

        token = object()  # this deal's: its lanes say so when they end (in the offers' queue)

        def lane(client: Any) -> None:
            try:
                while not (failed or self.closing.is_set()):
                    try:
                        job = todo.get_nowait()
                    except queue.Empty:
                        return
                    try:
                        if self.before_trial:
                            self.before_trial(self, run.name, job.condition, job.index)
                        t1 = time.perf_counter()
                        row, ser = self.trial(run, job.condition, job.seed, models, client, settings=job.settings)
                        done[job.key] = (row, ser)
                        self._log_trial(job, run, row, time.perf_counter() - t1)
                    except BaseException as err:  # noqa: BLE001 - the other lanes stop, the run raises it
                        failed.append(err)
                        return
            finally:
                self._offered.put((_LANE_ENDED, token))

        lanes = list(((lanes() if callable(lanes) else lanes) or self.lanes)[: max(1, len(jobs))])
        if not jobs:
            return done
        try:
            if len(self.lanes) == 1:  # one lane in the run: nothing can join, the deal runs here
                lane(lanes[0])
                while self._offered.get() != (_LANE_ENDED, token):  # its end-of-lane token
                    pass
            else:
                self._run_lanes(lanes, lane, todo, token)
        except BaseException:  # Ctrl-C: the lanes finish the trial they are in, take no more
            self.closing.set()
            raise
        if failed:
            raise failed[0]
        if self.closing.is_set():
            raise KeyboardInterrupt("the experiment is stopping")
        return done

    def _log_trial(self, job: Job, run: TaskRun, row: dict[str, Any], wall_s: float) -> None:
        j, cond = job.index, job.condition + (f" {job.tag}" if job.tag else "")
        if row["error"]:
            self.log(f"{run.name} trial {j + 1}/{job.of} {cond:<19} [red]failed: {row['error']}[/red]")
            return
        last = max((m for m in EVAL_MARKS_S if m <= run.seconds), default=0.0)
        rel = "" if row["released_at_s"] is None else f"  released at {row['released_at_s']:.1f} s"
        self.log(
            f"{run.name} trial {j + 1}/{job.of} {cond:<19} L_eval@{int(last)}s "
            f"{row[mark_key(last)]:6.3f}  slide {row['tool_slide_mm']:7.2f} mm  turn {row['tool_rot_deg']:5.1f} deg  "
            f"tension {row['mean_tension_n']:5.0f} N{rel}  ({wall_s:.1f} s)"
        )


def machine() -> dict[str, Any]:
    """What the figures were measured on."""
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        mem_gib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError, AttributeError):
        mem_gib = None
    versions = {}
    for mod in ("torch", "mujoco", "zenoh", "numpy"):
        try:
            from importlib.metadata import version as _v

            versions[mod] = _v({"zenoh": "eclipse-zenoh"}.get(mod, mod))
        except Exception:  # noqa: BLE001
            versions[mod] = None
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "memory_gib": round(mem_gib, 1) if mem_gib else None,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "versions": versions,
        "date": time.strftime("%Y-%m-%d %H:%M %Z"),
    }


def run_experiment(
    plan: Plan,
    cfg: Config,
    cache_dir: str | Path,
    log: Callable[[str], None] = print,
    topology: str = "peer",
    fresh: bool = False,
    record: str | Path | None = None,
    before_trial: Callable[[Harness, str, str, int], None] | None = None,
    command: str = "",
    checkpoint: Callable[[dict[str, Any]], None] | None = None,
    hands: int = 1,
    clock: str = "lockstep",
    reference: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Start the services, run ``plan``, stop them; the results object.

    ``hands``: simulated hands to deal the trials to (each its own sim_hand and hand_io, one
    optimizer serving them all); one trial keeps about one core busy in lockstep. ``clock``:
    ``lockstep`` (deterministic: the hand waits for each command) or ``realtime`` (the hand on the
    machine's clock, nothing waits: as deployed). ``reference``: a saved run whose fitted settings
    and firm curve this one takes (:attr:`Harness.reference`)."""
    from grasp_stabilizer.apps.system import launch
    from grasp_stabilizer.apps.system.client import hand_clients
    from grasp_stabilizer.apps.system.launch import hand_ids
    from grasp_stabilizer.shared.monitor import merge_parts, new_recording_id

    t0 = time.perf_counter()
    # stack_hands off: a trial dealt to one of several hands gets the products it gets alone, so its
    # course depends on its seed alone, never on how many hands the run used (docs/scaling.md)
    if clock not in ("lockstep", "realtime"):
        raise ValueError(f"clock must be lockstep or realtime, got {clock!r}")
    over: dict[str, Any] = {"data_dir": str(cache_dir), "sim_hand.clock": clock, "stabilizer.stack_hands": False}
    if record:
        over.update({"monitor.sink": "file", "monitor.path": str(record), "monitor.recording_id": new_recording_id()})
    cfg = with_overrides(cfg, over)
    if record and hands > 1:
        # a recording holds one hand's entity tree (a second hand's hand_io would log onto the same paths)
        log(f"--record: the trials run on one hand, not {hands}")
        hands = 1
    log(plan.describe())
    results: dict[str, Any] = {
        "experiment": plan.experiment,
        "plan": {**asdict(plan), "runs": [asdict(r) for r in plan.runs]},
        "command": command,
        "machine": machine(),
        "hands": hands,
        "clock": clock,
        "sensor_rate_hz": cfg.control.sensor_hz,
        "reference": None if reference is None else reference.get("command", ""),
        # which simulated hand, and its sizes (the results of one hand are never merged with another's)
        "sim_hand": {"name": cfg.sim_hand.hand, "n_muscles": cfg.hand.n_muscles, "n_loadcells": cfg.hand.n_loadcells},
        "experiments": {},
        "training": None,
        # every trial of this run is on these seeds: evaluation seeds, on which no setting was chosen
        # (or, with --tuning, tuning seeds: a run that chooses a setting)
        "seeds": describe_seeds(plan.seed_range, trial_seeds(plan.seed_range, plan.trials, plan.seed)),
    }
    ids = hand_ids(cfg.bus.hand_id, hands)
    with launch(cfg, topology=topology, log_dir=Path(cache_dir) / "logs", hands=ids if hands > 1 else ()) as sysp:
        lanes = list(hand_clients(sysp, ids).values())
        client = lanes[0]
        h: Harness | None = None
        try:
            h = Harness(
                sysp,
                client,
                cfg,
                ModelCache(cache_dir),
                log=log,
                fresh=fresh,
                before_trial=before_trial,
                pre_roll_s=plan.pre_roll_s,
                lanes=lanes,
                reference=reference,
            )
            log(f"services up in {time.perf_counter() - t0:.1f} s")
            for run in plan.runs:
                results["experiments"][run.name] = h.run_task(plan, run)
                if checkpoint:  # what is done so far, in case the run is cut short
                    checkpoint({**results, "wall_s": time.perf_counter() - t0, "partial": True})
            if plan.training:
                results["training"] = run_training(h, plan)
            if plan.long_s:
                results["long_run"] = run_long(h, plan)
            if plan.experiment == "heldout":
                from grasp_stabilizer.lab.experiment.heldout import RANGES, heldout_summary

                results["heldout"] = {
                    "ranges": RANGES.describe(),
                    "seeds": describe_seeds("heldout", list(plan.draw_seeds)),
                    "summary": heldout_summary(results["experiments"], tuple(c for c in plan.conditions if ":" not in c)),
                }
            results["restarts"] = dict(sysp.restarts)
        finally:
            if h is not None:
                h.closing.set()  # before the clients go: no lane takes a trial, nothing is restarted
            for c in lanes:
                c.close()
    results["wall_s"] = time.perf_counter() - t0
    if record:
        merge_parts(record)
    if plan.experiment != "all" and len(plan.runs) == 1:
        # one task: its figures at the top level too (the shape `sim run` users expect)
        results.update({k: results["experiments"][plan.runs[0].name][k] for k in ("task", "tool", "conditions", "summary")})
    return results

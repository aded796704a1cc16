"""Beyond the firm curve: work in bouts, the arm's plan, the tool's load on the hand, the measures
(holding, effort, T_min, the tension-load coupling), and the controllers that use the plan."""

from __future__ import annotations

import numpy as np
import pytest

from grasp_stabilizer.lab.experiment import ExperimentError, frontier_of, make_plan, summarize
from grasp_stabilizer.lab.yardstick import interpolated_t_min
from grasp_stabilizer.services.optimizer.controllers.anticipatory import AnticipatoryStabilizer, PlanInput
from grasp_stabilizer.services.optimizer.service.factory import make_controller
from grasp_stabilizer.services.sim_hand import tasks
from grasp_stabilizer.services.sim_hand.scene import ToolError, tool_params
from grasp_stabilizer.services.sim_hand.sim import HandSim, SimParams
from grasp_stabilizer.shared.contracts import controllers
from grasp_stabilizer.shared.contracts.config import build_config, with_overrides
from grasp_stabilizer.shared.model.evaluation import HoldingRule, effort_figures_n


def _started(tool, seed=0, params=None, settle_steps=3):  # type: ignore[no-untyped-def]
    sim = HandSim("hammer", tool, seed=seed, params=params)
    sim.grasp()
    for _ in range(settle_steps):
        sim.step(sim.l_target_0_m)
    sim.start_task()
    return sim


# --- the motion: bouts, jitter, plan -----------------------------------------------------------------
def test_bouts_alternate_work_and_rest_each_drawn_within_20_percent():
    sim = _started(tool_params("hammer", bout_work_s=4.0, bout_rest_s=3.0))
    windows = sim._bout_windows(sim.task_started_at_s + 60.0)
    work = np.array([b - a for a, b in windows])
    rest = np.array([a2 - b1 for (_, b1), (a2, _) in zip(windows, windows[1:])])
    assert np.all((work >= 4.0 * 0.8 - 1e-9) & (work <= 4.0 * 1.2 + 1e-9)) and np.ptp(work) > 0.1
    assert np.all((rest >= 3.0 * 0.8 - 1e-9) & (rest <= 3.0 * 1.2 + 1e-9)) and np.ptp(rest) > 0.1
    # the arm stands still at rest, moves at full amplitude mid-bout
    a, b = windows[1]
    env = sim.envelope(np.array([b + 0.5 * rest[1], 0.5 * (a + b)]))
    assert env[0] == 0.0 and env[1] == 1.0


def test_a_tool_needs_both_bout_times_or_neither():
    with pytest.raises(ToolError, match="bouts need both"):
        tool_params("hammer", bout_work_s=10.0)


def test_the_motion_jitter_has_its_own_stream_the_sensor_noise_does_not_depend_on_it():
    a = _started(tool_params("hammer"), seed=3)
    b = _started(tool_params("hammer", tempo_jitter=0.3, amplitude_jitter=0.0, bout_work_s=2.0, bout_rest_s=2.0), seed=3)
    for _ in range(20):
        a.step(a.l_target_0_m)
        b.step(b.l_target_0_m)
    # the same number of noise draws from the same seed: the sensor noise stream is where it was
    assert a.rng.bit_generator.state == b.rng.bit_generator.state
    assert a._cycles != b._cycles


def test_the_plan_carries_the_motion_that_comes_as_far_as_it_is_drawn():
    sim = _started(tool_params("hammer", bout_work_s=3.0, bout_rest_s=2.0), seed=1)
    plans, realised = [], []
    for _ in range(40):
        plans.append(sim.plan(2))
        t = sim.d.time + sim.m.opt.timestep * np.arange(sim.n_sub)
        arm, _ = sim._motion_for_period()  # the positions the physics is about to follow
        _, amp = sim._phase_amp(t)
        realised.append([amp.mean(), np.linalg.norm(arm - sim._arm_home, axis=1).mean()])
        sim.step(sim.l_target_0_m)
    plans, realised = np.array(plans), np.array(realised)
    # the row for the period about to run is exactly what the arm does in it
    assert np.allclose(plans[:, 0], realised, atol=1e-12)
    # ... the next one too (its cycle is drawn one ahead; a sample right on a cycle boundary may
    # fall on its other side, the physics clock being a sum of steps), and the plan sees the rest coming
    assert np.allclose(plans[:-1, 1], realised[1:], atol=1e-4)
    assert (plans[:, 0, 0] == 0).any() and (plans[:, 0, 0] > 0).any()
    assert plans.shape[2] == len(HandSim.PLAN_FEATURES)


def test_no_plan_before_the_task_starts():
    sim = HandSim("hammer", seed=0)
    sim.grasp()
    assert not sim.plan(5).any()


# --- the load and the coupling -------------------------------------------------------------------
def test_the_load_of_a_tool_hanging_in_the_grip_is_its_weight():
    sim = HandSim("hammer", seed=0, params=SimParams(record_load=True))
    sim.grasp()
    sim.d.mocap_pos[sim._arm_mocap][2] += 0.05  # lift the hand: the head leaves the plate
    for _ in range(10):
        sim.step(sim.l_target_0_m)
    f = sim.hand_force_on_tool_n()
    g = sim.tool.mass_kg * 9.81
    assert f[2] == pytest.approx(g, rel=1e-3) and np.hypot(f[0], f[1]) < 1e-3 * g
    assert sim.load_n.shape == (sim.n_sub // sim.params.load_every,) and np.allclose(sim.load_n, g, rtol=1e-3)
    assert np.all(sim.truth_tension_n > 0)


# --- holding, effort, the firm curve ----------------------------------------------------------------
def _rows(slide, turn, tension, released=None):  # type: ignore[no-untyped-def]
    return {
        "error": None,
        "released_at_s": released,
        "tool_slide_mm": -slide,
        "tool_slide_abs_mm": slide,
        "tool_rot_deg": turn,
        "mean_tension_n": tension,
        "rms_tension_n": tension,
        "peak_tension_n": tension,
        "slide_p95_mm": slide,
        "turn_p95_deg": turn,
        "task_tension_n": tension,
    }


def test_t_min_on_a_scripted_plant_with_a_known_answer():
    """A plant whose slide falls 1 mm and turn 10 deg per mm of squeeze, at 20 N per mm: the
    lightest sampled squeeze that holds (p95 slide <= 1 mm, p95 turn <= 15 deg) is 2.0 mm, at
    140 N; the mean slide (3 - level - 0.01) crosses 1 mm at 1.99 mm, 139.8 N."""
    conds = {}
    for lv in np.arange(0, 5.01, 0.5):
        conds[f"firm:{lv:g}"] = [_rows(max(0.0, 3.0 - lv - 0.01 * j), max(0.0, 30 - 10 * lv), 100 + 20 * lv) for j in range(3)]
    conds["other"] = [_rows(0.2, 3.0, 119.0)] * 3
    conds["dropper"] = [_rows(0.1, 1.0, 90.0), _rows(0.1, 1.0, 90.0), _rows(50.0, 90.0, 60.0, released=12.0)]
    rule = HoldingRule()
    summary = summarize(conds, 60.0, rule)
    fr = frontier_of(summary, rule)
    assert fr["t_min_level_mm"] == 2.0 and fr["t_min_sampled_n"] == pytest.approx(140.0)
    assert fr["t_min_below_level_mm"] == 1.5 and fr["t_min_n"] == pytest.approx(139.8)
    assert [p["level_mm"] for p in fr["points"]] == [0.5 * k for k in range(11)]
    assert fr["tension_ratio"]["other"] == pytest.approx(119.0 / 139.8)
    assert fr["tension_ratio_ci"]["other"] == pytest.approx((119.0 / 139.8, 119.0 / 139.8))
    assert summary["other"]["holds"] and not summary["firm:1.5"]["holds"]
    # a drop is counted apart, its pose is not averaged with the held trials', and it does not hold
    d = summary["dropper"]
    assert d["dropped"] == 1 and d["held_full"] == 2 and d["tool_slide_abs_mm"]["mean"] == pytest.approx(0.1) and not d["holds"]
    # where no squeeze holds there is no T_min and no ratio
    none = frontier_of(summarize({"firm:0": [_rows(5.0, 40.0, 100.0)]}, 60.0, rule), rule)
    assert none["t_min_n"] is None and none["tension_ratio"]["firm:0"] is None


def test_a_task_may_declare_its_own_holding_rule():
    broom = tasks.get("broom").holding
    assert broom.slide_mm is None and broom.why and broom.holds(5, 5, 40.0, 60.0) and not broom.holds(4, 5, 0.0, 0.0)
    assert tasks.get("hammer").holding == HoldingRule()
    kept_only = {k: b for k, b in (("slide_p95_mm", broom.slide_mm), ("turn_p95_deg", broom.turn_deg)) if b is not None}
    pts = [{"level_mm": 1.0, "mean_tension_n": 150.0, "slide_p95_mm": 9.0, "turn_p95_deg": 50.0, "kept": 5, "trials": 5}]
    assert interpolated_t_min(pts, kept_only)["t_min_n"] == 150.0


def test_effort_is_mean_and_rms():
    mean, rms = effort_figures_n([3.0, 4.0])
    assert mean == 3.5 and rms == pytest.approx(np.sqrt(12.5))
    assert effort_figures_n([]) == (None, None)


# --- conditions with a parameter, the frontier plan -----------------------------------------------------
def test_a_condition_may_carry_its_controllers_parameter():
    assert controllers.condition("firm:2.5") == ("firm", None, {"controllers.firm.squeeze_mm": 2.5})
    assert controllers.condition("anticipatory") == ("anticipatory", "plan", {})
    with pytest.raises(ValueError, match="takes no parameter"):
        controllers.condition("stabilizer:3")
    with pytest.raises(ValueError, match="not a number"):
        controllers.condition("firm:x")
    with pytest.raises(KeyError):
        controllers.condition("nope:1")


def test_the_frontier_plan_sweeps_0_to_5_mm_and_names_its_task():
    plan = make_plan("frontier", trials=2, task="hammer", tool={"bout_work_s": 10.0, "bout_rest_s": 10.0})
    assert plan.conditions == tuple(f"firm:{0.5 * k:g}" for k in range(11))
    assert [r.task for r in plan.runs] == ["hammer"] and plan.runs[0].tool["bout_work_s"] == 10.0
    with pytest.raises(ExperimentError, match="needs a task"):
        make_plan("frontier")
    with pytest.raises(ExperimentError, match="only for"):
        make_plan("hammer", task="broom")
    with pytest.raises(ExperimentError, match="not a number"):
        make_plan("hammer", conditions="firm:abc")
    p = make_plan("all")
    assert "firm:3" in p.conditions and "firm" not in p.conditions and p.refine_frontier
    bouts = next(r for r in p.runs if r.name == "hammer-bouts")
    assert "anticipatory-noplan" in bouts.conditions and "mppi" not in bouts.conditions and "firm:0" in bouts.conditions


# --- the controllers that use the plan ---------------------------------------------------------------
@pytest.fixture(scope="module")
def plan_net():
    import torch

    from grasp_stabilizer.shared.model.predictive_model import ModelHeader
    from grasp_stabilizer.shared.model.torch_model import PredictiveModel, fold

    cfg = with_overrides(build_config(), {"model.plan_features": list(HandSim.PLAN_FEATURES)})
    torch.manual_seed(0)
    model = PredictiveModel.from_config(cfg)
    model.eval()
    return cfg, fold(model, ModelHeader.from_config(cfg), "float32")


def test_without_a_plan_the_controller_falls_back_and_stays_inside_the_limits(plan_net):
    cfg, net = plan_net
    assert net.header.plan_dim == 2 and net.A_si.shape[0] == 13 + 8 + 2 * 10
    ctrl = make_controller("anticipatory", cfg, net, seed=0)
    assert isinstance(ctrl, AnticipatoryStabilizer)
    rng = np.random.default_rng(1)
    s_keep = rng.uniform(0, 1, 13)
    good = np.tile([0.08, 0.05], (20, 1))
    for k, plan in enumerate([good, None, None, np.full((20, 2), np.nan), np.ones((20, 3)), good]):
        feats = HandSim.PLAN_FEATURES if k != 4 else ("a", "b", "c")
        ctrl.set_plan(plan, feats)
        res = ctrl.step(s_keep + rng.normal(0, 0.1, 13), rng.normal(0, 0.1, 8), s_keep)
        assert np.all(res.u_next >= cfg.limits.u_min) and np.all(res.u_next <= cfg.limits.u_max)
        assert res.info["plan_fallback"] == int(plan is None or k in (3, 4))
    assert ctrl.plan.refused == 2 and ctrl.plan.used_fallback == 4


def test_the_search_changes_the_grip_no_faster_than_its_slew_limit_and_the_reflex_comes_on_top(plan_net):
    cfg, net = plan_net
    cfg = with_overrides(
        cfg, {"controllers.anticipatory.slew_mm_per_s": 0.5}
    )  # tighter than the default, for an untrained net's small moves
    per_step = 0.5 / cfg.control.rate_hz / 10.0  # model units (mm/10)
    rng = np.random.default_rng(2)
    s_keep = rng.uniform(0, 1, 13)

    def run(c):  # type: ignore[no-untyped-def]
        ctrl = make_controller("anticipatory", c, net, seed=0)
        ctrl.set_plan(np.tile([0.08, 0.05], (20, 1)), HandSim.PLAN_FEATURES)
        m = c.hand.n_muscles
        u, searched, reflex = np.zeros(m), [], []
        for k in range(25):
            s_t = s_keep + rng.normal(0, 0.3, 13)
            if k % 3 == 2:
                s_t[m:] = -10.0  # the load cells fall far short of any prediction: the reflex fires
            res = ctrl.step(s_t, rng.normal(0, 0.1, 8), s_keep, u)
            u = res.u_next
            searched.append(ctrl._u_search if ctrl._u_search is not None else u)  # before the reflex's squeeze
            reflex.append(ctrl.reflex)
        return np.array(searched), np.array(reflex)

    limited, reflex = run(cfg)
    assert np.max(np.abs(np.diff(limited, axis=0))) <= per_step + 1e-9
    assert np.max(reflex) > per_step  # the reflex fired, by more than the slew limit allows a step
    free, _ = run(
        with_overrides(cfg, {"controllers.anticipatory.slew_mm_per_s": 0.0, "controllers.anticipatory.reflex_gain": 0.0})
    )
    assert np.max(np.abs(np.diff(free, axis=0))) > 2 * per_step  # the limit is what held it


def test_the_fallback_plan_is_the_last_one_shifted_by_its_age():
    p = PlanInput(("a", "b"))
    assert not p.window(3).any()  # no plan ever: no motion
    rows = np.arange(10.0).reshape(5, 2)
    p.set(rows)
    p.set(None)
    p.set(None)
    assert np.array_equal(p.window(4), rows[[2, 3, 4, 4]])


def test_without_a_plan_it_never_relaxes_as_if_at_rest(plan_net):
    """No plan ever, or the last one run out: the motion is unknown, so the work level is 1 (the
    margin kept), not 0 (the relax that let the hammer slide under ``@plan:missing``); a plan that
    says rest still relaxes."""
    cfg, net = plan_net
    ctrl = make_controller("anticipatory", cfg, net, seed=0)
    assert not ctrl.plan.known and ctrl.work_level() == 1.0
    rest = np.zeros((3, 2))
    ctrl.set_plan(np.tile([0.08, 0.05], (20, 1)), HandSim.PLAN_FEATURES)
    assert ctrl.plan.known and ctrl.work_level() == 1.0
    ctrl.set_plan(np.vstack([rest, np.zeros((17, 2))]), HandSim.PLAN_FEATURES)
    assert ctrl.work_level() == 0.0  # a plan of rest: rest
    short = np.tile([0.08, 0.05], (2, 1))
    ctrl.set_plan(short, HandSim.PLAN_FEATURES)
    for _ in range(2):
        ctrl.set_plan(None)
    assert not ctrl.plan.known and ctrl.work_level() == 1.0  # past its end: a guess, not rest


def test_the_plan_enters_the_constant_term_only(plan_net):
    """A plan changes the prediction, and the fused search runs a motion-aware model unchanged."""
    cfg, net = plan_net
    rng = np.random.default_rng(0)
    s, i, u = rng.uniform(0, 1, 13), rng.normal(0, 0.1, 8), rng.normal(0, 0.1, (10, 4))
    a = net.predict(s, i, u, plan=np.zeros((10, 2)))
    b = net.predict(s, i, u, plan=np.tile([0.08, 0.06], (10, 1)))
    assert a.shape == (10, 13) and not np.allclose(a, b)
    with pytest.raises(ValueError, match="needs the arm's plan"):
        net.predict(s, i, u)
    ctrl = make_controller("anticipatory", cfg, net, seed=0)
    assert ctrl.fused is not None or cfg.stabilizer.cpu_kernel == "numpy"


def test_scheduled_squeezes_from_the_lead_time_and_relaxes_at_rest():
    cfg = with_overrides(build_config(), {"controllers.scheduled.level_mm": 3.0, "controllers.scheduled.lead_s": 0.6})
    ctrl = make_controller("scheduled", cfg, None)
    rest = np.zeros((20, 2))
    soon = rest.copy()
    soon[4, 0] = 0.05  # the arm moves 4 periods (0.8 s) ahead: the command chosen now acts from the next one
    later = rest.copy()
    later[6, 0] = 0.05
    out = []
    for plan in (rest, soon, later, None):
        ctrl.set_plan(plan)
        out.append(ctrl.step(None, None, None).u_next[0])
    assert out == pytest.approx([0.0, -0.3, 0.0, -0.3])  # -0.3 model units = 3 mm tighter; no plan: as if working


def test_a_motion_aware_model_predicts_held_out_bouts_better_than_the_same_model_without_the_plan():
    """The same data (static search + search during hammering in bouts), the same training, with
    and without the plan as input: on bouts it never saw (other seeds), the plan lowers the
    prediction error."""
    from grasp_stabilizer.apps.pipeline import collect_search, collect_task_search, mujoco_plant
    from grasp_stabilizer.services.trainer.core import train_model
    from grasp_stabilizer.shared.model.predictive_model import ModelHeader
    from grasp_stabilizer.shared.model.torch_model import fold

    cfg = with_overrides(build_config(), {"train.epochs": 60})
    pcfg = with_overrides(cfg, {"model.plan_features": list(HandSim.PLAN_FEATURES)})
    tool = tool_params("hammer", bout_work_s=4.0, bout_rest_s=3.0)
    data = collect_search(cfg, mujoco_plant(cfg, "hammer", tool_params("hammer")), 300, 150, seed=0) + collect_task_search(
        cfg, "hammer", tool, 3, 150, seed=0
    )
    held = collect_task_search(cfg, "hammer", tool, 2, 150, seed=7)
    T = cfg.model.horizon_T
    err = {}
    for name, c in (("plan", pcfg), ("blind", cfg)):
        net = fold(train_model(data, c).model, ModelHeader.from_config(c))
        e = [
            np.mean(
                (
                    net.predict(ep.s[t], ep.i[t], ep.u[t : t + T], plan=ep.plan[t : t + T] if name == "plan" else None)
                    - ep.s[t + 1 : t + T + 1]
                )
                ** 2
            )
            for ep in held
            for t in range(len(ep) - T)
        ]
        err[name] = float(np.mean(e))
    assert err["plan"] < 0.95 * err["blind"], err


def test_batching_is_a_capability_a_controller_declares():
    from grasp_stabilizer.services.optimizer.api import Controller
    from grasp_stabilizer.services.optimizer.controllers.adaptive import AdaptiveStabilizer
    from grasp_stabilizer.services.optimizer.controllers.mppi import MPPI
    from grasp_stabilizer.services.optimizer.engine.core import GraspStabilizer

    class OwnStep(GraspStabilizer):
        def step(self, *a, **kw):  # type: ignore[no-untyped-def]
            return super().step(*a, **kw)

    class OwnStepBatched(OwnStep):
        batchable = True

    assert GraspStabilizer.batchable and AdaptiveStabilizer.batchable and AnticipatoryStabilizer.batchable
    assert not OwnStep.batchable and OwnStepBatched.batchable and not getattr(MPPI, "batchable", False)
    assert issubclass(AnticipatoryStabilizer, Controller) and issubclass(MPPI, Controller)

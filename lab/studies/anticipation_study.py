"""Where does each controller lie against the firm curve? One process, MuJoCo hand, no bus.

    python -m grasp_stabilizer.lab.studies.anticipation_study [--task hammer] [--bouts 10,10] [--seeds 2] [--levels 0,1,2,3,4,5]

Trains a motion-aware model (the arm's plan as input) and the same model without the plan on the
same data (900 steps of static Variable Search + search during the task motion in bouts), then
runs, from the same seeds: the firm curve (a constant squeeze per level), ``scheduled`` at a level,
``anticipatory`` and its ablations. Effort is the mean summed tension over all the time a
controller is in charge, the pre-roll included. This is the loop used to settle the anticipatory
stabilizer's settings on the default hammer and broom (docs/anticipation.md); the results page's
figures come from ``grasp-stabilizer experiment``, over the services.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from grasp_stabilizer.apps.pipeline import capture_s_keep, collect_search, collect_task_search, mujoco_plant
from grasp_stabilizer.lab import seeds
from grasp_stabilizer.lab.yardstick import stroke_coupling
from grasp_stabilizer.services.optimizer.service.factory import make_controller
from grasp_stabilizer.services.sim_hand.driver import SimHandDriver
from grasp_stabilizer.services.sim_hand.scene import physics_digest, tool_params
from grasp_stabilizer.services.sim_hand.sim import HandSim, SimParams
from grasp_stabilizer.services.trainer.core import train_model
from grasp_stabilizer.shared.contracts.config import Config, build_config, with_overrides
from grasp_stabilizer.shared.contracts.sensing import contact_state, control_state, target_length_m
from grasp_stabilizer.shared.model.evaluation import one_step_delay
from grasp_stabilizer.shared.model.predictive_model import FoldedNetwork, ModelHeader
from grasp_stabilizer.shared.model.torch_model import save_model


def trial(cfg: Config, task: str, tool, seed: int, ctrl, seconds: float, pre_roll_s: float = 3.0) -> dict[str, float]:  # type: ignore[no-untyped-def]
    rate = cfg.control.rate_hz
    hand = SimHandDriver(task, tool, seed=seed, clock="lockstep", params=SimParams(rate_hz=rate, record_load=True))
    hand.connect()
    l0 = hand.grasp_posture_m()
    s_keep = capture_s_keep(hand, cfg)
    pre = round(pre_roll_s * rate)
    T = cfg.model.horizon_T
    k = 0
    tension = []
    load, load_tension = [], []  # the tool's load on the hand and the summed tension, every 12.5 ms, during the motion
    ctrl.reset()

    def choose(raw, u_cur):  # type: ignore[no-untyped-def]
        nonlocal k
        if k == pre:
            hand.start_task()
        if k > pre:
            load.append(hand.sim.load_n.copy())
            load_tension.append(hand.sim.truth_tension_n.copy())
        k += 1
        if getattr(ctrl, "uses_plan", False):
            ctrl.set_plan(hand.plan(2 * T), HandSim.PLAN_FEATURES)
        return ctrl.step(contact_state(raw), control_state(raw), s_keep, u_cur).u_next

    for raw, _ in one_step_delay(
        hand.read,
        lambda u: hand.write(target_length_m(u, l0)),
        pre + round(seconds * rate) + 1,
        choose,
        np.zeros(cfg.hand.n_muscles),
    ):
        tension.append(float(np.sum(raw.muscle_tension_n)))
    out = {
        "tension_n": float(np.mean(tension)),
        "slide_mm": abs(hand.tool_slide_mm),
        "turn_deg": hand.tool_rot_deg,
        "kept": float(hand.released_at_s is None),
    }
    dt = hand.sim.params.load_every * hand.sim.m.opt.timestep
    c = stroke_coupling(np.concatenate(load_tension), np.concatenate(load), dt, tool.period_s / tool.speed)
    out.update(
        lead_s=c["lead_s"] if c["lead_s"] is not None else float("nan"),
        corr=c["corr"] if c["corr"] is not None else float("nan"),
    )
    hand.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="hammer")
    ap.add_argument("--bouts", default="10,10", help="WORK,REST seconds of the trials ('' for continuous work).")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument(
        "--first-seed",
        type=int,
        default=seeds.TUNING.start,
        help="The first trial seed: a tuning seed (grasp_stabilizer.lab.seeds); evaluation seeds are refused.",
    )
    ap.add_argument("--levels", default="0,1,2,3,4,5")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--scheduled", type=float, default=3.0, help="scheduled's level, mm.")
    ap.add_argument("--set", action="append", default=[], help="A config override KEY=VALUE for the anticipatory conditions.")
    ap.add_argument("--epochs", type=int, default=300)
    ap.add_argument("--only", default="", help="Comma-separated subset of conditions.")
    ap.add_argument("--cache", default="runs/anticipation-study", help="Where the two models are kept between runs.")
    a = ap.parse_args()
    try:
        trial_seeds = seeds.tuning_seeds(a.seeds, a.first_seed)  # a study chooses settings: tuning seeds only
    except seeds.SeedRangeError as err:
        ap.error(str(err))
    cfg = build_config(overrides={"train.epochs": a.epochs})
    over = {}
    for kv in a.set:
        k, v = kv.split("=", 1)
        over[k] = float(v)
    bw = [float(x) for x in a.bouts.split(",")] if a.bouts else [0.0, 0.0]
    tool = tool_params(a.task, bout_work_s=bw[0], bout_rest_s=bw[1])
    t0 = time.time()
    pcfg = with_overrides(cfg, {"model.plan_features": list(HandSim.PLAN_FEATURES)})
    cache = Path(a.cache) / f"{a.task}-{physics_digest()}-{a.epochs}-ts2"  # ts2: the task search filled to its rows
    nets = {}
    if not all((cache / f"{n}.safetensors").exists() for n in ("plan", "task")):
        static = collect_search(cfg, mujoco_plant(cfg, a.task, tool_params(a.task)), 900, 180, seed=0)
        during = collect_task_search(cfg, a.task, tool_params(a.task, bout_work_s=6.0, bout_rest_s=4.0), 5, 180, seed=0)
        for name, c in (("plan", pcfg), ("task", cfg)):
            res = train_model(static + during, c)
            save_model(cache / f"{name}.safetensors", res.model, ModelHeader.from_config(c))  # type: ignore[arg-type]
            print(f"model {name}: test L_origin {res.test_loss[-1]:.5f} (hold {res.hold_test_loss:.5f})", flush=True)
    for name in ("plan", "task"):
        nets[name] = FoldedNetwork.load(cache / f"{name}.safetensors", dtype=cfg.stabilizer.dtype)
    print(f"data and models in {time.time() - t0:.0f} s ({cache})", flush=True)
    acfg = with_overrides(cfg, over) if over else cfg
    conds: dict[str, object] = {}
    for lv in [float(x) for x in a.levels.split(",")]:
        conds[f"firm:{lv:g}"] = lambda lv=lv: make_controller(
            "firm", with_overrides(cfg, {"controllers.firm.squeeze_mm": lv}), None
        )
    conds[f"scheduled:{a.scheduled:g}"] = lambda: make_controller(
        "scheduled", with_overrides(cfg, {"controllers.scheduled.level_mm": a.scheduled}), None
    )
    for name, alg, net in (
        ("anticipatory", "anticipatory", "plan"),
        ("anticipatory-noplan", "anticipatory", "task"),
        ("anticipatory-noreflex", "anticipatory-noreflex", "plan"),
        ("anticipatory-noeffort", "anticipatory-noeffort", "plan"),
    ):
        conds[name] = lambda alg=alg, net=net: make_controller(alg, acfg, nets[net], 0)
    only = [c for c in a.only.split(",") if c]
    rows = {}
    for name, make in conds.items():
        if only and name not in only:
            continue
        rs = [trial(cfg, a.task, tool, s, make(), a.seconds) for s in trial_seeds]  # type: ignore[operator]
        m = {k: float(np.mean([r[k] for r in rs])) for k in rs[0]}
        rows[name] = m
        print(
            f"{name:<24} tension {m['tension_n']:6.1f} N  slide {m['slide_mm']:6.2f} mm  turn {m['turn_deg']:5.1f} deg  kept {m['kept']:.2f}"
            f"  lead on the load {m['lead_s']:+.3f} s (corr {m['corr']:.2f})",
            flush=True,
        )
    print(json.dumps(rows))


if __name__ == "__main__":
    main()

"""What rate does the anticipatory stabilizer's reflex need? One process, MuJoCo hand, no bus.

    python -m grasp_stabilizer.lab.studies.reflex_rate [--task broom] [--bouts ''] [--seeds 4] [--rates 5,25]

The model steps at its own 5 Hz in every run; only the reflex's loop rate changes. At R Hz the hand
reports every 1/R s; every (R/5)-th reading the search runs on the 5 Hz state (the tensions and
lengths of the newest reading, the load cells averaged over the model's period, as the 5 Hz hand
averages them) and predicts the summed load cells of the next period; at every reading the reflex
compares the load cells with that prediction and squeezes by the shortfall at once, acting from
the next reading. Its steady gain and its time constant are the 5 Hz reflex's
(``controllers.anticipatory.reflex_gain`` / ``reflex_decay`` per 200 ms), so the runs differ only in how soon
it acts: 200 ms at 5 Hz, 40 ms at 25 Hz (people correct an unexpected slip in 60-90 ms). Uses
the models ``lab/studies/anticipation_study.py`` trained (run it first for the task).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from grasp_stabilizer.apps.pipeline import capture_s_keep
from grasp_stabilizer.lab import seeds
from grasp_stabilizer.services.optimizer.service.factory import make_controller
from grasp_stabilizer.services.sim_hand.driver import SimHandDriver
from grasp_stabilizer.services.sim_hand.scene import physics_digest, tool_params
from grasp_stabilizer.services.sim_hand.sim import SimParams
from grasp_stabilizer.shared.contracts.config import build_config, with_overrides
from grasp_stabilizer.shared.contracts.sensing import contact_state, control_state, target_length_m
from grasp_stabilizer.shared.contracts.units import length_mm_to_model
from grasp_stabilizer.shared.model.predictive_model import FoldedNetwork


def trial(task: str, tool, seed: int, net, rate_hz: float, seconds: float = 60.0, pre_roll_s: float = 3.0) -> dict[str, float]:  # type: ignore[no-untyped-def]
    base = build_config()
    model_hz = base.control.rate_hz
    k = int(round(rate_hz / model_hz))  # readings per model step
    ac = base.anticipation
    # the reflex runs here, not in the controller; the same steady gain and time constant per tick
    decay = ac.reflex_decay ** (1.0 / k)
    gain = ac.reflex_gain * (1 - decay) / (1 - ac.reflex_decay)
    ctrl = make_controller("anticipatory", with_overrides(base, {"controllers.anticipatory.reflex_gain": 0.0}), net, 0)
    hand = SimHandDriver(task, tool, seed=seed, clock="lockstep", params=SimParams(rate_hz=model_hz))
    hand.connect()
    l0 = hand.grasp_posture_m()
    s_keep = capture_s_keep(hand, base)
    hand.sim.params = SimParams(rate_hz=rate_hz)  # from here the hand reports every 1/R s
    hand.sim.period_s = 1.0 / rate_hz
    hand.sim.n_sub = max(1, round(hand.sim.period_s / hand.sim.m.opt.timestep))
    m = base.hand.n_muscles
    T = base.model.horizon_T
    pre, total = round(pre_roll_s * rate_hz), round((pre_roll_s + seconds) * rate_hz)
    # the paper's one-step delay at both rates: the command written at reading t acts from t to t+1;
    # the model's command chosen at a model step takes effect at the next one (as at 5 Hz), and the
    # reflex computed at a reading acts from the next reading
    u_model_cur, u_model_next, reflex, reflex_prev, c_pred = np.zeros(m), np.zeros(m), 0.0, 0.0, None
    cells: list[np.ndarray] = []
    tension = []
    reflex_max = float(length_mm_to_model(ac.reflex_max_mm))
    for tick in range(total):
        if tick == pre:
            hand.start_task()
        raw = hand.read()
        s_now = contact_state(raw)
        cells.append(s_now[m:])
        tension.append(float(np.sum(raw.muscle_tension_n)))
        if c_pred is not None:
            reflex = min(reflex_max, decay * reflex + gain * max(0.0, c_pred - float(np.sum(s_now[m:]))))
        if tick % k == 0:  # the model's step on the 5 Hz state
            u_model_cur = u_model_next
            s5 = np.concatenate([s_now[:m], np.mean(cells[-k:], axis=0)])
            ctrl.set_plan(hand.plan(T * k).reshape(T, k, -1).mean(axis=1), ctrl.plan.features)  # per model period
            res = ctrl.step(s5, control_state(raw), s_keep, u_model_cur)
            c_pred = float(np.sum(ctrl.net.predict(s5, ctrl._ctx, res.u_seq)[0][m:]))
            u_model_next = res.u_next
        hand.write(target_length_m(np.clip(u_model_cur - reflex_prev, base.limits.u_min, base.limits.u_max), l0))
        reflex_prev = reflex
    out = {
        "tension_n": float(np.mean(tension)),
        "slide_mm": abs(hand.tool_slide_mm),
        "turn_deg": hand.tool_rot_deg,
        "kept": float(hand.released_at_s is None),
    }
    hand.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="broom")
    ap.add_argument("--bouts", default="", help="WORK,REST seconds ('' for continuous work).")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument(
        "--first-seed",
        type=int,
        default=seeds.TUNING.start,
        help="The first trial seed: a tuning seed (grasp_stabilizer.lab.seeds); evaluation seeds are refused.",
    )
    ap.add_argument("--rates", default="5,25")
    ap.add_argument("--cache", default="runs/anticipation-study")
    a = ap.parse_args()
    try:
        trial_seeds = seeds.tuning_seeds(a.seeds, a.first_seed)  # a study chooses settings: tuning seeds only
    except seeds.SeedRangeError as err:
        ap.error(str(err))
    cache = Path(a.cache) / f"{a.task}-{physics_digest()}-300-ts2"  # the study's models (lab/studies/anticipation_study.py)
    net = FoldedNetwork.load(cache / "plan.safetensors", dtype="float32")
    bw = [float(x) for x in a.bouts.split(",")] if a.bouts else [0.0, 0.0]
    tool = tool_params(a.task, bout_work_s=bw[0], bout_rest_s=bw[1])
    for r in [float(x) for x in a.rates.split(",")]:
        rows = [trial(a.task, tool, s, net, r) for s in trial_seeds]
        mean = {key: float(np.mean([x[key] for x in rows])) for key in rows[0]}
        print(
            f"reflex at {r:g} Hz: tension {mean['tension_n']:6.1f} N  slide {mean['slide_mm']:6.2f} mm  "
            f"turn {mean['turn_deg']:5.1f} deg  kept {mean['kept']:.2f}",
            flush=True,
        )


if __name__ == "__main__":
    main()

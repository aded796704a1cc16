"""When must a hammer grip be firm? A constant squeeze of every muscle, applied at the hammering's
start or some seconds after it, in the MuJoCo hand, in one process (no bus).

    python -m grasp_stabilizer.lab.studies.grip_timing [--squeeze-mm 3] [--delays 0,5,15] [--seeds 2]

It prints, per delay, the hammer's slide and turn in the palm and L_eval at the end (mean over
seeds). docs/results.md quotes its output: the same squeeze holds the worse the later it comes
(the first strokes do damage that stays), which is why a feedback controller that starts
squeezing once it sees trouble stays behind a grip that was firm from the start.
"""

from __future__ import annotations

import argparse

import numpy as np

from grasp_stabilizer.apps.pipeline import capture_s_keep
from grasp_stabilizer.lab import seeds
from grasp_stabilizer.services.sim_hand.driver import SimHandDriver
from grasp_stabilizer.services.sim_hand.scene import tool_params
from grasp_stabilizer.services.sim_hand.sim import SimParams
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.contracts.sensing import contact_state, target_length_m
from grasp_stabilizer.shared.contracts.units import length_mm_to_model
from grasp_stabilizer.shared.model.evaluation import one_step_delay
from grasp_stabilizer.shared.model.losses import l_eval, moving_average


def trial(squeeze_mm: float, delay_s: float, seed: int, seconds: float = 60.0, pre_roll_s: float = 3.0) -> dict[str, float]:
    cfg = build_config()
    rate = cfg.control.rate_hz
    hand = SimHandDriver("hammer", tool_params("hammer"), seed=seed, clock="lockstep", params=SimParams(rate_hz=rate))
    hand.connect()
    l0 = hand.grasp_posture_m()
    s_keep = capture_s_keep(hand, cfg)
    pre, start = round(pre_roll_s * rate), round((pre_roll_s + delay_s) * rate)
    squeeze = np.full(cfg.hand.n_muscles, float(length_mm_to_model(-squeeze_mm)))  # negative u: shorter, tighter
    le = []
    k = 0

    def choose(raw, u_cur):  # type: ignore[no-untyped-def]
        nonlocal k
        k += 1
        if k == pre:
            hand.start_task()
        return squeeze if k >= start else np.zeros(cfg.hand.n_muscles)

    for raw, _ in one_step_delay(
        hand.read, lambda u: hand.write(target_length_m(u, l0)), pre + round(seconds * rate), choose, np.zeros(cfg.hand.n_muscles)
    ):
        le.append(l_eval(contact_state(raw), s_keep, cfg.stabilizer.c_loss))
    out = {
        "slide_mm": hand.tool_slide_mm,
        "turn_deg": hand.tool_rot_deg,
        "l_eval_end": float(moving_average(np.array(le), round(2 * rate))[-1]),
    }
    hand.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--squeeze-mm", type=float, default=3.0)
    ap.add_argument("--delays", default="0,5,15", help="Seconds after the hammering starts at which the squeeze begins.")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument(
        "--first-seed",
        type=int,
        default=seeds.TUNING.start,
        help="The first trial seed: a tuning seed (grasp_stabilizer.lab.seeds); evaluation seeds are refused.",
    )
    a = ap.parse_args()
    try:
        trial_seeds = seeds.tuning_seeds(a.seeds, a.first_seed)  # a study chooses settings: tuning seeds only
    except seeds.SeedRangeError as err:
        ap.error(str(err))
    print(f"squeeze {a.squeeze_mm:g} mm on every muscle, 3 s pre-roll, 60 s of hammering; mean over {a.seeds} seeds")
    print("squeeze from     slide mm  turn deg  L_eval at the end")
    for d in [float(x) for x in a.delays.split(",")]:
        rows = [trial(a.squeeze_mm, d, s) for s in trial_seeds]
        m = {k: float(np.mean([abs(r[k]) for r in rows])) for k in rows[0]}
        print(f"{d:5.1f} s in     {m['slide_mm']:8.2f}  {m['turn_deg']:8.1f}  {m['l_eval_end']:8.2f}")
    rows = [trial(0.0, 0.0, s) for s in trial_seeds]
    m = {k: float(np.mean([abs(r[k]) for r in rows])) for k in rows[0]}
    print(f"never (u = 0)  {m['slide_mm']:8.2f}  {m['turn_deg']:8.1f}  {m['l_eval_end']:8.2f}")


if __name__ == "__main__":
    main()

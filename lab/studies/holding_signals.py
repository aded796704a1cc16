"""Do the load cells see the tool move? The holding quantities against the simulation's ground truth.

    python -m grasp_stabilizer.lab.studies.holding_signals [--hands flexible,myohand]
        [--tools hammer,hammer-heavy,hammer-slick,vacuum,broom] [--levels 0,2.5,5] [--seeds 2]
        [--seconds 30] [--json out.json]

Per hand and tool it holds constant squeezes (``--levels``, mm tighter than the grasp on every
channel: the firm curve's) and records, every control period of the task, the holding quantities of
shared/contracts/holding.py (from the load cells alone, as a real hand has them) and the tool's pose
in the palm (ground truth: the slide along the handle, the rotation's components across it). It
prints, per tool, the Pearson correlation of each quantity's change since the grasp with the slide
and with the turn, and how well all five together predict them: a least-squares fit on the first
half of the seeds, its r on the second half (so no figure is a fit to itself).

A study that informs a setting runs on tuning seeds (grasp_stabilizer.lab.seeds); evaluation seeds
are refused.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np

from grasp_stabilizer.lab import seeds
from grasp_stabilizer.lab.experiment.study import VARIANTS
from grasp_stabilizer.services.sim_hand import hands
from grasp_stabilizer.services.sim_hand.driver import SimHandDriver
from grasp_stabilizer.services.sim_hand.scene import tool_params
from grasp_stabilizer.shared.contracts import holding
from grasp_stabilizer.shared.contracts.config import Config, load_config
from grasp_stabilizer.shared.contracts.sensing import target_length_m
from grasp_stabilizer.shared.contracts.units import length_mm_to_model

#: the ground truth each quantity is set against
TRUTH = ("slide_mm", "rot_x_deg", "rot_z_deg", "turn_deg")


def hand_config(hand: str) -> Config:
    """The config ``--hand hand`` gives (its preset: sizes and load-cell layout)."""
    return load_config(None, [f"{k}={json.dumps(v)}" for k, v in hands.preset(hand).items()])


def _rotvec_deg(R: np.ndarray) -> np.ndarray:
    """The rotation vector of ``R``, deg (axis times angle)."""
    angle = np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    if angle < 1e-9:
        return np.zeros(3)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2.0 * np.sin(angle))
    return np.degrees(angle) * w


def record(cfg: Config, tool_name: str, level_mm: float, seed: int, seconds: float, pre_roll_s: float = 3.0) -> dict[str, Any]:
    """One trial at a constant squeeze: per period, the holding quantities and the tool's pose."""
    task, over = VARIANTS.get(tool_name, (tool_name, {}))
    layout = holding.HoldingLayout.from_config(cfg.hand)
    if layout is None:
        raise SystemExit(f"hand {cfg.sim_hand.hand} declares no load-cell layout (hand.loadcell_pos_mm)")
    rate = cfg.control.rate_hz
    hand = SimHandDriver.from_config(cfg, task, tool_params(task, **over), seed, in_process=True)
    hand.connect()
    l0 = hand.grasp_posture_m()
    sim = hand._sim()  # the lab reads the simulation's ground truth, which no controller sees
    u = np.full(cfg.hand.n_muscles, float(length_mm_to_model(-level_mm)))  # negative u: tighter
    q, truth = [], []
    try:
        for k in range(round((pre_roll_s + seconds) * rate)):
            if k == round(pre_roll_s * rate):
                hand.start_task()
            raw = hand.read()
            hand.write(target_length_m(u, l0))
            if k < round(pre_roll_s * rate) or hand.released_at_s is not None:
                continue
            p, R = sim._relative_pose()
            p0, R0 = sim._rel0 if sim._rel0 is not None else (p, R)
            rv = _rotvec_deg(R @ R0.T)
            q.append(layout.quantities(raw.loadcell_n))
            truth.append([sim.tool_pose().slide_mm, rv[0], rv[2], float(np.linalg.norm(rv))])
    finally:
        hand.close()
    return {"q": np.array(q).reshape(-1, len(holding.NAMES)), "truth": np.array(truth).reshape(-1, len(TRUTH))}


def _r(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) < 3 or np.std(a) < 1e-12 or np.std(b) < 1e-12:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def analyse(trials: list[dict[str, Any]], fit_on: list[int], lag: int = 5) -> dict[str, Any]:
    """Correlations of each quantity's change since the task's start with the ground truth, and
    the linear fit of all of them (fitted on the trials ``fit_on``, r on the others, of the values
    and of their changes over ``lag`` periods)."""
    dq = [t["q"] - t["q"][:1] for t in trials if len(t["q"])]
    tr = [t["truth"] for t in trials if len(t["q"])]
    Q, Y = np.concatenate(dq), np.concatenate(tr)
    out: dict[str, Any] = {"steps": int(len(Q))}
    out["r"] = {n: {t: round(_r(Q[:, i], Y[:, j]), 3) for j, t in enumerate(TRUTH)} for i, n in enumerate(holding.NAMES)}
    fit = [k for k in fit_on if k < len(dq)]
    test = [k for k in range(len(dq)) if k not in fit]
    if fit and test:
        Xf = np.column_stack([np.concatenate([dq[k] for k in fit]), np.ones(sum(len(dq[k]) for k in fit))])
        Xt = np.column_stack([np.concatenate([dq[k] for k in test]), np.ones(sum(len(dq[k]) for k in test))])
        out["fit_r"], out["fit_r_1s"] = {}, {}
        for j, t in enumerate(TRUTH):
            yf = np.concatenate([tr[k][:, j] for k in fit])
            coef, *_ = np.linalg.lstsq(Xf, yf, rcond=None)
            pred = Xt @ coef
            yt = np.concatenate([tr[k][:, j] for k in test])
            out["fit_r"][t] = round(_r(pred, yt), 3)
            # the sceptic's figure: both drift over a trial, so also the changes over one second
            # (within each test trial), which a common trend cannot carry
            cuts = np.cumsum([0] + [len(dq[k]) for k in test])
            dp = np.concatenate([np.diff(pred[a:b][::lag]) for a, b in zip(cuts[:-1], cuts[1:])])
            dy = np.concatenate([np.diff(yt[a:b][::lag]) for a, b in zip(cuts[:-1], cuts[1:])])
            out["fit_r_1s"][t] = round(_r(dp, dy), 3)
    out["truth_range"] = {t: [round(float(Y[:, j].min()), 2), round(float(Y[:, j].max()), 2)] for j, t in enumerate(TRUTH)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hands", default="flexible,myohand")
    ap.add_argument("--tools", default="hammer,hammer-heavy,hammer-slick,vacuum,broom")
    ap.add_argument("--levels", default="0,2.5,5", help="Constant squeezes, mm tighter than the grasp (the firm curve's).")
    ap.add_argument("--seeds", type=int, default=2, help="Seeds per level: the first half fits, the second tests.")
    ap.add_argument("--first-seed", type=int, default=seeds.TUNING.start, help="A tuning seed; evaluation seeds are refused.")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--json", default=None, help="Write the figures here too.")
    a = ap.parse_args()
    try:
        trial_seeds = seeds.tuning_seeds(a.seeds, a.first_seed)
    except seeds.SeedRangeError as err:
        ap.error(str(err))
    levels = [float(x) for x in a.levels.split(",")]
    results: dict[str, Any] = {"seeds": trial_seeds, "levels_mm": levels, "seconds": a.seconds, "hands": {}}
    for hand in a.hands.split(","):
        cfg = hand_config(hand)
        results["hands"][hand] = {}
        for tool in a.tools.split(","):
            trials = [record(cfg, tool, lv, s, a.seconds) for lv in levels for s in trial_seeds]
            half = max(1, len(trial_seeds) // 2)
            fit_on = [i * len(trial_seeds) + k for i in range(len(levels)) for k in range(half)]
            res = analyse(trials, fit_on, lag=round(cfg.control.rate_hz))
            results["hands"][hand][tool] = res
            best = {t: max(holding.NAMES, key=lambda n: abs(np.nan_to_num(res["r"][n][t]))) for t in TRUTH}
            line = "  ".join(
                f"{t}: {best[t]} r={res['r'][best[t]][t]:+.2f} fit r={res.get('fit_r', {}).get(t, float('nan')):+.2f} (1 s: {res.get('fit_r_1s', {}).get(t, float('nan')):+.2f})"
                for t in TRUTH
            )
            print(f"{hand:9s} {tool:13s} {res['steps']:5d} steps  {line}", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()

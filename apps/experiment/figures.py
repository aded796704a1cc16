"""The figures of one trial, a condition's summary over its trials, and the firm curve."""

from __future__ import annotations

from typing import Any

import numpy as np

from grasp_stabilizer.shared.evaluation import (
    COUPLING_DETREND_S,
    EVAL_MARKS_S,
    HoldingRule,
    effort_figures_n,
    l_eval_marks,
    l_eval_phase,
    mark_key,
    t_min,
    tension_figures_n,
)


# --- figures of one trial ---------------------------------------------------------------------------
def trial_row(
    seed: int,
    l_eval: np.ndarray,
    u: np.ndarray,
    truth: dict[str, Any],
    opt_ms: list[float],
    seconds: float,
    rate_hz: float,
    phase_rad: list[float | None] | None = None,
    phase_mark_rad: float = 0.0,
    tension_n: np.ndarray | None = None,
    pred_error: list[tuple[int, float, float]] | None = None,
    effort_tension_n: np.ndarray | None = None,
    coupling: dict[str, float | None] | None = None,
) -> dict[str, Any]:
    """The per-trial object of the JSON. ``smoothness`` is mean |u[t+1] - u[t]| over steps and
    muscles in mm per step; ``l_eval_ma_<k>s`` is None where the trial was shorter than k s;
    ``l_eval_phase`` is L_eval at the task's phase mark averaged over the cycles of the last 30 s
    (None without a complete cycle); ``mean_tension_n`` / ``peak_tension_n`` the summed muscle
    tension over all the time the controller was in charge, the pre-roll included, and its peak;
    ``rms_tension_n`` its RMS; ``tool_slide_abs_mm`` |slide|; ``load_lag_s`` / ``load_corr`` how
    the tension follows the tool's load (:func:`~grasp_stabilizer.shared.evaluation.load_coupling`;
    None without load samples); ``pred_error`` / ``pred_error_T`` the model's mean error predicting
    the states that came, 1 and T steps ahead (None without a model, or for a controller without one)."""
    row: dict[str, Any] = {"seed": seed, **l_eval_marks(l_eval, seconds, rate_hz)}
    row["tool_slide_mm"] = float(truth["tool_slide_mm"])
    row["tool_rot_deg"] = float(truth["tool_rot_deg"])
    row["released_at_s"] = truth.get("released_at_s")
    # u is in model units (mm/10 from l_target_0): x10 for mm
    row["smoothness"] = float(np.mean(np.abs(np.diff(u, axis=0)))) * 10.0 if len(u) > 1 else 0.0
    row["opt_median_ms"] = float(np.median(opt_ms)) if opt_ms else None
    row["opt_p99_ms"] = float(np.percentile(opt_ms, 99)) if opt_ms else None
    row["l_eval_phase"] = l_eval_phase(l_eval, phase_rad, phase_mark_rad, rate_hz) if phase_rad else None
    row["tool_slide_abs_mm"] = abs(row["tool_slide_mm"])
    effort = effort_tension_n if effort_tension_n is not None and len(effort_tension_n) else tension_n
    row["mean_tension_n"], row["rms_tension_n"] = effort_figures_n(effort if effort is not None else [])
    row["peak_tension_n"] = tension_figures_n(effort if effort is not None else [])[1]
    row["load_lag_s"] = (coupling or {}).get("lag_s")
    row["load_corr"] = (coupling or {}).get("corr")
    row["load_detrend_s"] = COUPLING_DETREND_S  # the coupling's series taken about their moving mean over this (0: plain means)
    row["pred_error"] = float(np.mean([p[1] for p in pred_error])) if pred_error else None
    row["pred_error_T"] = float(np.mean([p[2] for p in pred_error])) if pred_error else None
    row["error"] = None
    return row


def failed_row(seed: int, error: str) -> dict[str, Any]:
    row: dict[str, Any] = {"seed": seed, **{mark_key(s): None for s in EVAL_MARKS_S}}
    row.update(
        tool_slide_mm=None,
        tool_rot_deg=None,
        released_at_s=None,
        smoothness=None,
        l_eval_phase=None,
        mean_tension_n=None,
        rms_tension_n=None,
        peak_tension_n=None,
        tool_slide_abs_mm=None,
        load_lag_s=None,
        load_corr=None,
        load_detrend_s=None,
        pred_error=None,
        pred_error_T=None,
        opt_median_ms=None,
        opt_p99_ms=None,
        error=error,
    )
    return row


#: figures averaged over the trials that kept the tool only: a released tool's pose means nothing
HELD_ONLY = ("tool_slide_mm", "tool_slide_abs_mm", "tool_rot_deg", "l_eval_phase")
SUMMARY_FIGURES = [mark_key(m) for m in EVAL_MARKS_S] + [
    "tool_slide_mm",
    "tool_slide_abs_mm",
    "tool_rot_deg",
    "smoothness",
    "l_eval_phase",
    "mean_tension_n",
    "rms_tension_n",
    "peak_tension_n",
    "load_lag_s",
    "load_corr",
    "pred_error",
    "pred_error_T",
    "opt_median_ms",
    "opt_p99_ms",
]


def summarize(
    conditions: dict[str, list[dict[str, Any]]], seconds: float, rule: HoldingRule | None = None
) -> dict[str, dict[str, Any]]:
    """Per condition: mean and standard deviation of each figure over the trials that ran (the
    tool's pose over the trials that kept it), how many kept the tool for the whole run, how many
    dropped it, and whether it holds under the task's ``rule``."""
    rule = rule or HoldingRule()
    out: dict[str, dict[str, Any]] = {}
    for name, rows in conditions.items():
        ok = [r for r in rows if r["error"] is None]
        kept = [r for r in ok if r["released_at_s"] is None]
        s: dict[str, Any] = {
            "trials": len(rows),
            "failed": len(rows) - len(ok),
            "held_full": len(kept),
            "dropped": len(ok) - len(kept),
        }
        for k in SUMMARY_FIGURES:
            vals = [r.get(k) for r in (kept if k in HELD_ONLY else ok) if r.get(k) is not None]
            s[k] = {"mean": float(np.mean(vals)), "std": float(np.std(vals)), "n": len(vals)} if vals else None
        s["released_at_s"] = [r["released_at_s"] for r in ok if r["released_at_s"] is not None]
        mean = lambda k: None if s[k] is None else s[k]["mean"]  # noqa: E731
        s["holds"] = rule.holds(len(kept), len(rows), mean("tool_slide_abs_mm"), mean("tool_rot_deg"))
        out[name] = s
    return out


def frontier_of(summary: dict[str, dict[str, Any]], rule: HoldingRule) -> dict[str, Any]:
    """The firm curve in ``summary`` (its ``firm:<mm>`` conditions): the points, T_min, and every
    condition's ``tension_ratio`` = mean tension / T_min (None where T_min is None)."""
    from grasp_stabilizer.shared import controllers

    points = []
    curve = controllers.frontier()
    for cond, s in summary.items():
        base, _, level = cond.partition(":")
        if base != curve or not level:
            continue
        mean = lambda k: None if s[k] is None else s[k]["mean"]  # noqa: E731
        points.append(
            {
                "level_mm": float(level),
                "mean_tension_n": mean("mean_tension_n"),
                "rms_tension_n": mean("rms_tension_n"),
                "tool_slide_mm": mean("tool_slide_abs_mm"),
                "tool_rot_deg": mean("tool_rot_deg"),
                "kept": s["held_full"],
                "trials": s["trials"],
                "holds": s["holds"],
                "condition": cond,
            }
        )
    points.sort(key=lambda p: p["level_mm"])
    tn, tl = t_min(points, rule)
    ratios = {
        c: (None if tn is None or s["mean_tension_n"] is None else s["mean_tension_n"]["mean"] / tn) for c, s in summary.items()
    }
    return {"points": points, "t_min_n": tn, "t_min_level_mm": tl, "rule": rule.describe(), "tension_ratio": ratios}


# --- reading a saved results object -----------------------------------------------------------------
def kept_only(res: dict[str, Any]) -> bool:
    """Whether the tool's task holds by keeping alone (its own rule in its task file, e.g. the broom's)."""
    from grasp_stabilizer.services.sim_hand import tasks as sim_tasks

    try:
        rule = sim_tasks.get(res["task"]["name"]).holding
    except KeyError:  # a plug-in's task this process does not know: the rule the results name
        return str(res.get("holding_rule", "")).startswith("kept")
    return rule.slide_mm is None and rule.turn_deg is None


def series_of(res: dict[str, Any], cond: str, key: str) -> list[list[float]]:
    return [s[key] for s, row in zip(res["series"][cond], res["conditions"][cond]) if row["error"] is None and s.get(key)]


def mean_of(res: dict[str, Any] | None, cond: str, key: str) -> float | None:
    if res is None or cond not in res["summary"] or res["summary"][cond].get(key) is None:
        return None
    return float(res["summary"][cond][key]["mean"])


def long_run_figures(long_run: dict[str, Any]) -> dict[str, dict[str, float | None]]:
    """Per condition: mean prediction error T ahead over the first and the last 60 s, mean L_eval
    over the 60-120 s window and the last 60 s (drift), the final slide."""
    out: dict[str, dict[str, float | None]] = {}
    T_s = long_run["seconds"]
    rate = long_run["rate_hz"]
    for cond, r in long_run["conditions"].items():
        if r.get("error"):
            continue
        pe = np.array(r["pred_error_T"], dtype=float).reshape(-1, 2)
        le = np.array(r["l_eval_ma"], dtype=float)
        win = lambda a, lo, hi: (
            float(np.mean(a[(pe[:, 0] >= lo) & (pe[:, 0] < hi), 1]))
            if len(pe) and np.any((pe[:, 0] >= lo) & (pe[:, 0] < hi))
            else None
        )  # noqa: E731
        out[cond] = {
            "pred_error_first_60s": win(pe, 0, 60),
            "pred_error_last_60s": win(pe, T_s - 60, T_s + 1),
            "l_eval_60_120s": float(np.mean(le[int(60 * rate) : int(120 * rate)])) if len(le) > 120 * rate else None,
            "l_eval_last_60s": float(np.mean(le[-int(60 * rate) :])) if len(le) else None,
            "swaps": r["swaps"],
            "tool_slide_mm": r["tool_slide_mm"],
        }
    return out

"""The figures of one trial, a condition's summary over its trials, and the firm curve."""

from __future__ import annotations

from typing import Any

import numpy as np

from grasp_stabilizer.lab.yardstick import (
    bootstrap_mean_ci,
    excursion,
    interpolated_t_min,
    verdict,
    wilson_ci,
)
from grasp_stabilizer.shared.model.evaluation import (
    EVAL_MARKS_S,
    HoldingRule,
    effort_figures_n,
    l_eval_marks,
    l_eval_phase,
    mark_key,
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
    coupling: dict[str, Any] | None = None,
    tension_coupling: dict[str, Any] | None = None,
    slide_mm: np.ndarray | None = None,
    turn_deg: np.ndarray | None = None,
    channel_tension_n: np.ndarray | None = None,
    arm_amplitude_m: np.ndarray | None = None,
    rule: HoldingRule | None = None,
) -> dict[str, Any]:
    """The per-trial object of the JSON. ``smoothness`` is mean |u[t+1] - u[t]| over steps and
    muscles in mm per step; ``l_eval_ma_<k>s`` is None where the trial was shorter than k s;
    ``l_eval_phase`` is L_eval at the task's phase mark averaged over the cycles of the last 30 s
    (None without a complete cycle); ``mean_tension_n`` the summed muscle tension over all the time
    the controller was in charge, the pre-roll included (the effort figure before the yardstick,
    kept for comparison); ``rms_tension_n`` / ``peak_tension_n`` the RMS and peak of the tension
    over the task window; ``tool_slide_abs_mm`` |slide| at the end; ``pred_error`` /
    ``pred_error_T`` the model's mean error predicting the states that came, 1 and T steps ahead
    (None without a model, or for a controller without one).

    The yardstick's figures (docs/method.md, "The yardstick"), from the per-step series when given:
    ``slide_p95_mm`` / ``slide_max_mm`` / ``turn_p95_deg`` / ``turn_max_deg`` (|slide| and |turn|
    over the task, from the motion's start: the pre-roll is not in the series), ``outside_s``
    (seconds with either over the ``rule``'s bound), ``slide_end_mm`` / ``turn_end_deg`` (the end
    pose); effort over the task window only: ``task_tension_n`` (mean summed tension),
    ``work_tension_n`` / ``rest_tension_n`` (while the arm's plan moves it, and while it rests;
    None where the trial has none), ``channel_tension_n`` (per channel, N); ``coupling``: how the
    commanded squeeze follows the tool's load within each stroke
    (:func:`~grasp_stabilizer.lab.yardstick.commanded_coupling`; None without load samples),
    and ``tension_coupling`` the same of the measured tension, the tendons' passive response included."""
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
    # the old effort figure, kept beside the new one for comparison: every controlled step, the pre-roll included
    effort = effort_tension_n if effort_tension_n is not None and len(effort_tension_n) else tension_n
    row["mean_tension_n"] = effort_figures_n(effort if effort is not None else [])[0]
    # RMS and peak over the task window, as the effort is counted now
    row["rms_tension_n"] = effort_figures_n(tension_n if tension_n is not None else [])[1]
    row["peak_tension_n"] = tension_figures_n(tension_n if tension_n is not None else [])[1]
    row.update(yardstick_figures(slide_mm, turn_deg, tension_n, channel_tension_n, arm_amplitude_m, rate_hz, rule))
    row["coupling"] = coupling
    row["tension_coupling"] = tension_coupling
    row["pred_error"] = float(np.mean([p[1] for p in pred_error])) if pred_error else None
    row["pred_error_T"] = float(np.mean([p[2] for p in pred_error])) if pred_error else None
    row["forecast"] = None  # the grip forecast's stroke hit rate, where the harness has it (lab/yardstick.forecast_hits)
    row["error"] = None
    return row


#: the yardstick's per-trial figures (None in a failed row)
YARDSTICK_FIGURES = (
    "slide_p95_mm",
    "slide_max_mm",
    "turn_p95_deg",
    "turn_max_deg",
    "outside_s",
    "slide_end_mm",
    "turn_end_deg",
    "task_tension_n",
    "work_tension_n",
    "rest_tension_n",
)


def yardstick_figures(
    slide_mm: np.ndarray | None,
    turn_deg: np.ndarray | None,
    tension_n: np.ndarray | None,
    channel_tension_n: np.ndarray | None,
    arm_amplitude_m: np.ndarray | None,
    rate_hz: float,
    rule: HoldingRule | None,
) -> dict[str, Any]:
    """The excursions and the task-window effort of one trial (see :func:`trial_row`)."""
    rule = rule or HoldingRule()
    out: dict[str, Any] = {k: None for k in YARDSTICK_FIGURES}
    out["channel_tension_n"] = None
    dt = 1.0 / rate_hz
    if slide_mm is not None and len(slide_mm):
        sl = excursion(slide_mm, dt)
        out.update(slide_p95_mm=sl["p95"], slide_max_mm=sl["max"], slide_end_mm=sl["end"])
    if turn_deg is not None and len(turn_deg):
        tu = excursion(turn_deg, dt)
        out.update(turn_p95_deg=tu["p95"], turn_max_deg=tu["max"], turn_end_deg=tu["end"])
    if slide_mm is not None and turn_deg is not None and len(slide_mm) and len(slide_mm) == len(turn_deg):
        out_mask = np.zeros(len(slide_mm), dtype=bool)
        if rule.slide_mm is not None:
            out_mask |= np.abs(slide_mm) > rule.slide_mm
        if rule.turn_deg is not None:
            out_mask |= np.abs(turn_deg) > rule.turn_deg
        out["outside_s"] = float(np.count_nonzero(out_mask) * dt)
    if tension_n is not None and len(tension_n):
        t = np.asarray(tension_n, dtype=np.float64)
        out["task_tension_n"] = float(t.mean())
        if arm_amplitude_m is not None and len(arm_amplitude_m) == len(t):
            amp = np.asarray(arm_amplitude_m, dtype=np.float64)
            work, rest = amp > 0, amp == 0  # NaN (no plan came for the step) is neither
            out["work_tension_n"] = float(t[work].mean()) if work.any() else None
            out["rest_tension_n"] = float(t[rest].mean()) if rest.any() else None
    if channel_tension_n is not None and np.ndim(channel_tension_n) == 2 and len(channel_tension_n):
        out["channel_tension_n"] = [float(x) for x in np.asarray(channel_tension_n).mean(axis=0)]
    return out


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
        pred_error=None,
        pred_error_T=None,
        opt_median_ms=None,
        opt_p99_ms=None,
        channel_tension_n=None,
        coupling=None,
        tension_coupling=None,
        forecast=None,
        arm_path_m=None,
        work_m=None,
        stroke_scale_mean=None,
        error=error,
    )
    row.update({k: None for k in YARDSTICK_FIGURES})
    return row


#: figures averaged over the trials that kept the tool only: a released tool's pose means nothing
HELD_ONLY = (
    "tool_slide_mm",
    "tool_slide_abs_mm",
    "tool_rot_deg",
    "l_eval_phase",
    "slide_p95_mm",
    "slide_max_mm",
    "turn_p95_deg",
    "turn_max_deg",
    "slide_end_mm",
    "turn_end_deg",
    "outside_s",
)
SUMMARY_FIGURES = (
    [mark_key(m) for m in EVAL_MARKS_S]
    + list(YARDSTICK_FIGURES)
    + [
        "tool_slide_mm",
        "tool_slide_abs_mm",
        "tool_rot_deg",
        "smoothness",
        "l_eval_phase",
        "mean_tension_n",
        "rms_tension_n",
        "peak_tension_n",
        "pred_error",
        "pred_error_T",
        "opt_median_ms",
        "opt_p99_ms",
    ]
)


#: figures whose mean gets a bootstrap interval in a condition's summary
CI_FIGURES = (
    "slide_p95_mm",
    "turn_p95_deg",
    "slide_end_mm",
    "turn_end_deg",
    "task_tension_n",
    "work_tension_n",
    "rest_tension_n",
)
#: a condition's holding verdicts (:func:`holding_verdict`)
VERDICTS = ("holds", "drops", "slides", "turns", "not shown")


def effort_key(s: dict[str, Any]) -> str:
    """The effort figure of a trial row or a condition's summary: the task window's mean tension,
    or (results from before it) the old figure over every controlled step, the pre-roll included."""
    return "task_tension_n" if s.get("task_tension_n") is not None else "mean_tension_n"


def _coupling_summary(cps: list[dict[str, Any] | None]) -> dict[str, Any] | None:
    """Over the trials that have a coupling: how many, how many coupled, and the medians of the
    coupled ones' lead, gain and correlation."""
    cps = [c for c in cps if c]
    if not cps:
        return None
    coupled = [c for c in cps if c["coupled"]]
    med = lambda k: float(np.median([c[k] for c in coupled])) if coupled else None  # noqa: E731
    return {"trials": len(cps), "coupled": len(coupled), **{k: med(k) for k in ("lead_s", "gain", "corr")}}


def holding_verdict(s: dict[str, Any], rule: HoldingRule) -> str:
    """Whether a condition holds the tool, read from its intervals (docs/method.md):

    * ``"drops"``: a trial dropped the tool (one observed drop disproves "kept in every trial");
    * ``"slides"`` / ``"turns"``: the whole interval of the mean p95 |slide| (|turn|) is over the bound;
    * ``"holds"``: every trial ran and kept the tool, and every bounded figure's interval is at or under its bound;
    * ``"not shown"``: anything else - an interval across a bound, too few trials for one, a failed trial."""
    ran = s["trials"] - s["failed"]
    if ran == 0:
        return "not shown"
    if s["dropped"]:
        return "drops"
    ci = s.get("ci") or {}
    checks = []
    if rule.slide_mm is not None:
        checks.append(("slides", verdict(ci.get("slide_p95_mm"), rule.slide_mm)))
    if rule.turn_deg is not None:
        checks.append(("turns", verdict(ci.get("turn_p95_deg"), rule.turn_deg)))
    for name, v in checks:
        if v == "above":
            return name
    if s["failed"] == 0 and all(v == "below" for _, v in checks):
        return "holds"
    return "not shown"


def summarize(
    conditions: dict[str, list[dict[str, Any]]], seconds: float, rule: HoldingRule | None = None
) -> dict[str, dict[str, Any]]:
    """Per condition: mean and standard deviation of each figure over the trials that ran (the
    tool's pose over the trials that kept it), how many kept the tool for the whole run, how many
    dropped it; 95 % intervals (``ci``: a bootstrap of each :data:`CI_FIGURES` mean, Wilson for
    the share kept); the grip-load coupling over the trials; the holding ``verdict`` under the
    task's ``rule`` on the p95 figures (``holds`` is ``verdict == "holds"``), and
    ``holds_end_pose``, the same rule on the end pose with no interval (the old yardstick)."""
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
        s["ci"] = {
            k: bootstrap_mean_ci([r[k] for r in (kept if k in HELD_ONLY else ok) if r.get(k) is not None]) for k in CI_FIGURES
        }
        s["ci"]["kept"] = wilson_ci(len(kept), len(ok))
        chans = [r["channel_tension_n"] for r in ok if r.get("channel_tension_n")]
        s["channel_tension_n"] = [float(x) for x in np.mean(chans, axis=0)] if chans else None
        s["coupling"] = _coupling_summary([r.get("coupling") for r in ok])
        s["tension_coupling"] = _coupling_summary([r.get("tension_coupling") for r in ok])
        # each trial by the rule on its own figures, beside the verdict on the means' intervals
        passing = [r for r in kept if rule.holds(1, 1, r.get("slide_p95_mm"), r.get("turn_p95_deg"))]
        s["trials_holding"] = len(passing)
        s["ci"]["trials_holding"] = wilson_ci(len(passing), len(ok))
        s["verdict"] = holding_verdict(s, rule)
        s["holds"] = s["verdict"] == "holds"
        mean = lambda k: None if s[k] is None else s[k]["mean"]  # noqa: E731
        s["holds_end_pose"] = rule.holds(len(kept), len(rows), mean("tool_slide_abs_mm"), mean("tool_rot_deg"))
        out[name] = s
    return out


def frontier_of(summary: dict[str, dict[str, Any]], rule: HoldingRule) -> dict[str, Any]:
    """The firm curve in ``summary`` (its ``firm:<mm>`` conditions): the points (a level meets the
    rule on the means of its trials' p95 figures), T_min interpolated where the curve crosses the
    rule (:func:`~grasp_stabilizer.lab.yardstick.interpolated_t_min`) with the sampled level
    beside it, and every condition's ``tension_ratio`` = mean task tension / T_min with its
    bootstrap interval (``tension_ratio_ci``; T_min taken as known). None where T_min is None."""
    from grasp_stabilizer.shared.contracts import controllers

    points = []
    curve = controllers.frontier()
    for cond, s in summary.items():
        base, _, level = cond.partition(":")
        if base != curve or not level:
            continue
        mean = lambda k: None if s.get(k) is None else s[k]["mean"]  # noqa: E731
        p = {
            "level_mm": float(level),
            "mean_tension_n": mean(effort_key(s)),
            "rms_tension_n": mean("rms_tension_n"),
            "tool_slide_mm": mean("tool_slide_abs_mm"),
            "tool_rot_deg": mean("tool_rot_deg"),
            "slide_p95_mm": mean("slide_p95_mm"),
            "turn_p95_deg": mean("turn_p95_deg"),
            "kept": s["held_full"],
            "trials": s["trials"],
            "condition": cond,
        }
        p["holds"] = rule.holds(p["kept"], p["trials"], p["slide_p95_mm"], p["turn_p95_deg"])
        points.append(p)
    points.sort(key=lambda p: p["level_mm"])
    bounds = {k: b for k, b in (("slide_p95_mm", rule.slide_mm), ("turn_p95_deg", rule.turn_deg)) if b is not None}
    tm = interpolated_t_min(points, bounds)
    tn = tm["t_min_n"]
    ratios: dict[str, float | None] = {}
    ratio_ci: dict[str, tuple[float, float] | None] = {}
    for c, s in summary.items():
        k = effort_key(s)
        if tn is None or s.get(k) is None:
            ratios[c], ratio_ci[c] = None, None
            continue
        ratios[c] = s[k]["mean"] / tn
        ci = (s.get("ci") or {}).get(k)
        ratio_ci[c] = None if ci is None else (ci[0] / tn, ci[1] / tn)
    return {
        "points": points,
        **tm,
        "rule": rule.describe(),
        "tension_ratio": ratios,
        "tension_ratio_ci": ratio_ci,
    }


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

"""This study's claims, each checked against a results object: the paper's, and the project's
goals for the conditions it proposes (``adaptive``, then ``anticipatory``; docs/anticipation.md).

A claim is a statement about named conditions and tools, so this is the one module of the results
page that names them: the tables and plots (:mod:`.report`) take conditions, tools and each task's
holding rule from the registries and the results alone. A study of other conditions writes its
own claims and page sections here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from grasp_stabilizer.lab.experiment.figures import effort_key, kept_only, long_run_figures, mean_of, series_of
from grasp_stabilizer.lab.experiment.study import SCRIPTED
from grasp_stabilizer.lab.yardstick import bootstrap_mean_ci, verdict
from grasp_stabilizer.shared.contracts import controllers

Claim = tuple[str, "bool | None", str]  # (the claim, whether it holds here (None: cannot tell), the figures)

#: The conditions of the README's headline table, in its column order (those the results hold).
HEADLINE_CONDITIONS = ("none", "stabilizer", "adaptive", "reactive", "scheduled", "anticipatory")


def paired_diff_ci(res: dict[str, Any], a: str, b: str, key: str) -> tuple[float, tuple[float, float] | None] | None:
    """Mean of ``a`` minus ``b`` in ``key`` over the trial seeds both ran (every seed runs every
    condition: a paired comparison), with its bootstrap interval; None without a common trial."""
    ra = {r["seed"]: r.get(key) for r in res["conditions"].get(a, []) if r["error"] is None}
    rb = {r["seed"]: r.get(key) for r in res["conditions"].get(b, []) if r["error"] is None}
    d = [ra[s] - rb[s] for s in ra if s in rb and ra[s] is not None and rb[s] is not None]
    if not d:
        return None
    return float(np.mean(d)), bootstrap_mean_ci(d)


def _below(ci: tuple[float, float] | None, bound: float) -> bool | None:
    """True where the whole interval is at or under ``bound``, False where it is over, None between."""
    v = verdict(ci, bound)
    return True if v == "below" else False if v == "above" else None


def anticipation_goals(results: dict[str, Any]) -> list[tuple[str, bool | None, str]]:
    """The anticipatory stabilizer's goals (docs/anticipation.md) on every tool and variant, by the
    yardstick: reached (yes) or missed (no) only where the intervals say so, else not shown (-)."""
    out: list[tuple[str, bool | None, str]] = []
    for name, res in results["experiments"].items():
        sm, fr = res["summary"], res.get("frontier") or {}
        a = sm.get("anticipatory")
        if a is None or not fr.get("points"):
            continue
        rule_kept_only = kept_only(res)
        m = lambda s, k: None if s is None or s.get(k) is None else s[k]["mean"]  # noqa: E731
        tn = fr.get("t_min_n")
        bouts = bool(res["tool_overrides"].get("bout_work_s"))
        verdict_a = a.get("verdict", "not shown")
        if tn is not None:
            cap = 0.85 if bouts else 1.0
            ratio, rci = fr["tension_ratio"].get("anticipatory"), (fr.get("tension_ratio_ci") or {}).get("anticipatory")
            under = _below(rci, cap)
            ok = (
                False
                if verdict_a in ("drops", "slides", "turns") or under is False
                else (True if verdict_a == "holds" and under else None)
            )
            rtxt = "-" if ratio is None else f"{ratio:.2f}" + (f" [{rci[0]:.2f}, {rci[1]:.2f}]" if rci else "")
            out.append(
                (
                    f"{name}: holds by the rule at tension_ratio <= {cap:g}",
                    ok,
                    f"{verdict_a}; ratio {rtxt} against T_min {tn:.1f} N; p95 |slide| {_fmt_ci(m(a, 'slide_p95_mm'), None, '.2f')} mm, "
                    f"p95 |turn| {_fmt_ci(m(a, 'turn_p95_deg'), None, '.1f')} deg; kept {a['held_full']}/{a['trials']}",
                )
            )
            sch = sm.get(SCRIPTED)
            if bouts and sch is not None and sch["holds"] and a["holds"]:
                key = effort_key(a)
                d = paired_diff_ci(res, "anticipatory", SCRIPTED, key)
                if d is not None:
                    mean_d, dci = d
                    out.append(
                        (
                            f"{name}: less tension than {SCRIPTED} (both hold; paired by seed)",
                            None if dci is None else (True if dci[1] < 0 else False if dci[0] >= 0 else None),
                            f"{mean_d:+.1f} N" + (f" [{dci[0]:+.1f}, {dci[1]:+.1f}]" if dci else ""),
                        )
                    )
        else:
            pts = [p for p in fr["points"] if p.get("slide_p95_mm") is not None and p.get("turn_p95_deg") is not None]
            ci = a.get("ci") or {}
            if pts and not rule_kept_only:
                least_sl, least_tu = min(p["slide_p95_mm"] for p in pts), min(p["turn_p95_deg"] for p in pts)
                sl_ci, tu_ci = ci.get("slide_p95_mm"), ci.get("turn_p95_deg")
                both = [
                    None if c is None else (True if c[1] < least else False if c[0] >= least else None)
                    for c, least in ((sl_ci, least_sl), (tu_ci, least_tu))
                ]
                ok = False if False in both or verdict_a == "drops" else (True if all(both) else None)
                out.append(
                    (
                        f"{name}: no squeeze holds; p95 slide and turn below every level of the firm curve",
                        ok,
                        f"p95 |slide| {_fmt_ci(m(a, 'slide_p95_mm'), sl_ci, '.2f')} mm, p95 |turn| "
                        f"{_fmt_ci(m(a, 'turn_p95_deg'), tu_ci, '.1f')} deg; the curve's least: {least_sl:.2f} mm, {least_tu:.1f} deg",
                    )
                )
        if rule_kept_only:
            kci = (a.get("ci") or {}).get("kept")
            out.append(
                (
                    f"{name}: anticipatory keeps the tool every trial",
                    a["held_full"] == a["trials"] - a["failed"] and not a["failed"],
                    f"{a['held_full']}/{a['trials']}" + (f" [{kci[0]:.2f}, {kci[1]:.2f}]" if kci else ""),
                )
            )
        c = a.get("coupling")
        if not rule_kept_only and not bouts and c:
            lead = c.get("lead_s")
            ok = None
            if c["coupled"] == c["trials"] and lead is not None:
                ok = lead >= 0.0
            elif c["coupled"] == 0:
                ok = False
            out.append(
                (
                    f"{name}: the commanded grip moves with the load within the stroke, ahead of it or with it (lead >= 0)",
                    ok,
                    "no trial's grip moved with the load"
                    if not c["coupled"]
                    else f"median lead {lead:+.2f} s, gain {c['gain']:.2f}, r {c['corr']:.2f} in {c['coupled']}/{c['trials']} trials",
                )
            )
    return out


def _fmt_ci(v: float | None, ci: tuple[float, float] | None, f: str) -> str:
    if v is None:
        return "-"
    return f"{v:{f}}" + (f" [{ci[0]:{f}}, {ci[1]:{f}}]" if ci else "")


# --- the page ----------------------------------------------------------------------------------------


def adaptive_goals(results: dict[str, Any]) -> list[tuple[str, bool | None, str]]:
    """The project's own goals for ``adaptive`` (beyond the paper), each checked against these figures."""
    out: list[tuple[str, bool | None, str]] = []
    for name, res in results["experiments"].items():
        sm = res["summary"]
        if "adaptive" not in sm:
            continue
        ph = {c: mean_of(res, c, "l_eval_phase") for c in sm}
        a = ph.get("adaptive")
        if a is not None:
            others = {c: v for c, v in ph.items() if c != "adaptive" and v is not None}
            best_other = min(others, key=lambda c: others[c]) if others else None
            out.append(
                (
                    f"{name}: adaptive has the lowest mean L_eval at phase",
                    bool(best_other is None or a < others[best_other]),
                    f"{a:.2f}; best other {best_other} {others[best_other]:.2f}" if best_other else f"{a:.2f}",
                )
            )
        # the mean of each trial's p95 |slide| (|turn|) over the task: never the absolute value of a signed mean
        for key, what in (("slide_p95_mm", "p95 |slide|"), ("turn_p95_deg", "p95 |turn|")):
            va = mean_of(res, "adaptive", key)
            rivals = {c: mean_of(res, c, key) for c in ("none", "stabilizer", "reactive", "mppi") if c in sm}
            rivals = {c: v for c, v in rivals.items() if v is not None}
            if va is not None and rivals:
                ok = all(va <= v for v in rivals.values())
                out.append(
                    (
                        f"{name}: adaptive's mean {what} at most none's, stabilizer's, reactive's, mppi's",
                        ok,
                        f"{va:.2f} vs " + ", ".join(f"{c} {v:.2f}" for c, v in rivals.items()),
                    )
                )
        ek = effort_key(sm["adaptive"])
        ta, tf = mean_of(res, "adaptive", ek), mean_of(res, controllers.frontier(), ek)
        if ta is not None and tf is not None:
            out.append((f"{name}: adaptive's mean tension below firm's", ta < tf, f"{ta:.0f} N vs {tf:.0f} N"))
        if kept_only(res):
            out.append(
                (
                    f"{name}: adaptive keeps the tool in every trial",
                    sm["adaptive"]["held_full"] == sm["adaptive"]["trials"],
                    f"{sm['adaptive']['held_full']}/{sm['adaptive']['trials']}",
                )
            )
    lr = results.get("long_run")
    if lr and not lr.get("error"):
        f = long_run_figures(lr)
        a, z = f.get("adaptive"), f.get("adaptive-frozen")
        if a and z and a["pred_error_last_60s"] is not None and z["pred_error_last_60s"] is not None:
            out.append(
                (
                    "long hammer run: the adapted model's prediction error over the last 60 s below the frozen model's",
                    a["pred_error_last_60s"] < z["pred_error_last_60s"],
                    f"{a['pred_error_last_60s']:.4f} vs {z['pred_error_last_60s']:.4f}",
                )
            )
        if a and a["l_eval_60_120s"] is not None and a["l_eval_last_60s"] is not None:
            out.append(
                (
                    "long hammer run: adaptive's L_eval does not drift upward (last 60 s at most the 60-120 s window)",
                    a["l_eval_last_60s"] <= a["l_eval_60_120s"],
                    f"{a['l_eval_last_60s']:.2f} vs {a['l_eval_60_120s']:.2f}",
                )
            )
    return out


def paper_claims(results: dict[str, Any]) -> list[tuple[str, bool | None, str]]:
    """The paper's claims, each checked against these figures: (claim, held?, the numbers)."""
    out: list[tuple[str, bool | None, str]] = []
    ex = results["experiments"]
    for name, res in ex.items():
        if res["task"]["name"] != "hammer" or res["task"]["seconds"] < 60:
            continue
        s, n, c = (mean_of(res, k, "l_eval_ma_60s") for k in ("stabilizer", "none", "stabilizer-constant"))
        if s is not None and n is not None:
            out.append((f"{name}: stabilizer's mean L_eval at 60 s below none's", s < n, f"{s:.2f} vs {n:.2f}"))
        if s is not None and c is not None:
            out.append((f"{name}: stabilizer's mean L_eval at 60 s below stabilizer-constant's", s < c, f"{s:.2f} vs {c:.2f}"))
        if name == "hammer":
            n0, c0 = mean_of(res, "none", "l_eval_ma_0s"), mean_of(res, "stabilizer-constant", "l_eval_ma_0s")
            s0 = mean_of(res, "stabilizer", "l_eval_ma_0s")
            if None not in (n0, c0, s0):
                claim = "hammer: at 0 s none is best and Constant Search worst (the paper's shape)"
                figs = f"none {n0:.3f}, stabilizer {s0:.3f}, constant {c0:.3f}"
                if max(n0, c0, s0) - min(n0, c0, s0) < 1e-9:  # type: ignore[type-var,operator]
                    # the controllers and the task start on the same step: at 0 s nothing has acted yet
                    out.append(
                        (claim, None, figs + " - identical: control starts with the task here, so 0 s cannot tell them apart")
                    )
                else:
                    out.append((claim, bool(n0 <= min(s0, c0) and c0 >= max(n0, s0)), figs))  # type: ignore[operator,type-var]
    for name, res in ex.items():
        if res["task"]["name"] != "broom":
            continue
        sm = res["summary"]
        if "stabilizer" in sm and "none" in sm:
            a, b = sm["stabilizer"]["held_full"], sm["none"]["held_full"]
            out.append(
                (
                    f"{name}: the stabilizer keeps the broom the full run in more trials than none",
                    a > b,
                    f"{a}/{sm['stabilizer']['trials']} vs {b}/{sm['none']['trials']} (paper: 3/5 vs 0/5)",
                )
            )
    vac = ex.get("vacuum")
    if vac is not None and "stabilizer" in vac["series"] and "none" in vac["series"]:

        def spread(cond: str) -> float | None:
            rows = series_of(vac, cond, "l_eval_ma")
            return float(np.mean([np.std(r[len(r) // 4 :]) for r in rows])) if rows else None

        a, b = spread("stabilizer"), spread("none")
        if a is not None and b is not None:
            out.append(
                ("vacuum: L_eval oscillates less with the stabilizer (sd over the run after 25 %)", a < b, f"{a:.3f} vs {b:.3f}")
            )
    tr = results.get("training")
    if tr and tr["final_test_loss"].get("variable") and tr["final_test_loss"].get("constant"):
        v, c = tr["final_test_loss"]["variable"]["mean"], tr["final_test_loss"]["constant"]["mean"]
        out.append(
            ("training: final test L_origin on Variable Search data at or below Constant's", v <= c, f"{v:.4f} vs {c:.4f}")
        )
    return out


@dataclass(frozen=True)
class ClaimSection:
    """A table of claims on the results page: its heading, what a row is (``claim`` or ``goal``),
    the verdict column's name, where it goes (``frontier``: in the holding section; ``claims``: after the overview; ``goals``: after
    the notes) and the function that checks them."""

    heading: str
    kind: str
    verdict: str
    place: str
    check: Callable[[dict[str, Any]], list[Claim]]


SECTIONS = (
    ClaimSection("### The anticipatory stabilizer's goals, checked", "goal", "reached", "frontier", anticipation_goals),
    ClaimSection("## The paper's claims, checked", "claim", "holds here", "claims", paper_claims),
    ClaimSection("## The adaptive stabilizer's goals, checked", "goal", "reached", "goals", adaptive_goals),
)


#: The held-out goals of the anticipatory stabilizer (docs/method.md, "The yardstick").
HELDOUT_GOAL_HOLDS_SHARE, HELDOUT_GOAL_RATIO, HELDOUT_GOAL_RATIO_SHAPED = 0.90, 0.85, 0.95
HELDOUT_GOAL_BELOW = ("load-coupled", SCRIPTED)
#: The controllers whose verdict and ratio the held-out page gives per draw.
HELDOUT_SHOWN = ("anticipatory", "load-coupled", SCRIPTED)


def heldout_goals(summary: dict[str, dict[str, Any]], cond: str = "anticipatory") -> list[tuple[str, bool | None, str]]:
    """The held-out goals for ``cond`` from :func:`~.heldout.heldout_summary`'s ``summary``:
    ``(goal, reached or None where not measured, figures)``."""
    s = summary.get(cond)
    if s is None:
        return []
    f2 = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    out: list[tuple[str, bool | None, str]] = []
    n_t = s["draws_with_t_min"]
    share = s["holds_with_t_min"] / n_t if n_t else None
    out.append(
        (
            f"holds in >= {HELDOUT_GOAL_HOLDS_SHARE:.0%} of the draws with a T_min",
            None if share is None else share >= HELDOUT_GOAL_HOLDS_SHARE,
            f"{s['holds_with_t_min']}/{n_t}" + ("" if share is None else f" ({share:.0%})"),
        )
    )
    r, rs = s["tension_ratio_median"], s.get("tension_ratio_shaped_median")
    out.append(
        (
            f"median tension_ratio <= {HELDOUT_GOAL_RATIO}",
            None if r is None else r <= HELDOUT_GOAL_RATIO,
            f"{f2(r)} over {n_t} draws",
        )
    )
    out.append(
        (
            f"median ratio to T_min_shaped <= {HELDOUT_GOAL_RATIO_SHAPED}",
            None if rs is None else rs <= HELDOUT_GOAL_RATIO_SHAPED,
            f"{f2(rs)} over {s.get('draws_with_t_min_shaped', 0)} draws",
        )
    )
    for other in HELDOUT_GOAL_BELOW:
        o = summary.get(other)
        ro = None if o is None else o["tension_ratio_median"]
        out.append(
            (
                f"median tension_ratio below `{other}`'s",
                None if r is None or ro is None else r < ro,
                f"{f2(r)} against {f2(ro)}",
            )
        )
    return out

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

from grasp_stabilizer.apps.experiment.figures import kept_only, long_run_figures, mean_of, series_of
from grasp_stabilizer.apps.experiment.plan import SCRIPTED
from grasp_stabilizer.shared import controllers

Claim = tuple[str, "bool | None", str]  # (the claim, whether it holds here (None: cannot tell), the figures)

#: The conditions of the README's headline table, in its column order (those the results hold).
HEADLINE_CONDITIONS = ("none", "stabilizer", "adaptive", "reactive", "scheduled", "anticipatory")


def anticipation_goals(results: dict[str, Any]) -> list[tuple[str, bool | None, str]]:
    """The anticipatory stabilizer's goals (docs/anticipation.md) on every tool and variant."""
    out: list[tuple[str, bool | None, str]] = []
    for name, res in results["experiments"].items():
        sm, fr = res["summary"], res.get("frontier") or {}
        a = sm.get("anticipatory")
        if a is None or not fr.get("points"):
            continue
        rule_kept_only = kept_only(res)
        m = lambda s, k: None if s is None or s.get(k) is None else s[k]["mean"]  # noqa: E731
        tn, tl = fr.get("t_min_n"), fr.get("t_min_level_mm")
        ratio = fr["tension_ratio"].get("anticipatory")
        bouts = bool(res["tool_overrides"].get("bout_work_s"))
        kept = a["held_full"] == a["trials"]
        if tn is not None:
            t = sm[f"{controllers.frontier()}:{tl:g}"]
            sl_ok = rule_kept_only or (
                m(a, "tool_slide_abs_mm") is not None and m(a, "tool_slide_abs_mm") <= m(t, "tool_slide_abs_mm") + 0.5
            )
            tu_ok = rule_kept_only or (m(a, "tool_rot_deg") is not None and m(a, "tool_rot_deg") <= m(t, "tool_rot_deg") + 5.0)
            cap = 0.85 if bouts else 1.0
            figs = (
                f"ratio {ratio:.2f} (goal <= {cap:g}); |slide| {m(a, 'tool_slide_abs_mm'):.2f} vs {m(t, 'tool_slide_abs_mm'):.2f} mm, "
                f"turn {m(a, 'tool_rot_deg'):.1f} vs {m(t, 'tool_rot_deg'):.1f} deg at T_min ({tl:g} mm, {tn:.0f} N); kept {a['held_full']}/{a['trials']}"
                if m(a, "tool_slide_abs_mm") is not None
                else f"ratio {ratio:.2f}; kept {a['held_full']}/{a['trials']}, the pose not averaged over drops"
            )
            out.append(
                (
                    f"{name}: holds as well as the T_min squeeze at tension_ratio <= {cap:g}",
                    bool(kept and sl_ok and tu_ok and ratio is not None and ratio <= cap),
                    figs,
                )
            )
            sch = sm.get(SCRIPTED)
            if bouts and sch is not None and sch["holds"] and a["holds"]:
                out.append(
                    (
                        f"{name}: no more tension than {SCRIPTED} (both hold)",
                        m(a, "mean_tension_n") <= m(sch, "mean_tension_n"),
                        f"{m(a, 'mean_tension_n'):.0f} N vs {m(sch, 'mean_tension_n'):.0f} N",
                    )
                )
        else:
            pts = fr["points"]
            sl, tu = m(a, "tool_slide_abs_mm"), m(a, "tool_rot_deg")
            ok = (
                sl is not None
                and tu is not None
                and all(sl < p["tool_slide_mm"] and tu < p["tool_rot_deg"] for p in pts if p["tool_slide_mm"] is not None)
            )
            out.append(
                (
                    f"{name}: no squeeze holds; slide and turn below every level of the firm curve",
                    bool(ok and kept),
                    f"|slide| {sl if sl is None else round(sl, 2)} mm, turn {tu if tu is None else round(tu, 1)} deg; the curve's least: "
                    f"{min(p['tool_slide_mm'] for p in pts):.2f} mm, {min(p['tool_rot_deg'] for p in pts):.1f} deg",
                )
            )
        if rule_kept_only:
            out.append((f"{name}: anticipatory keeps the tool every trial", kept, f"{a['held_full']}/{a['trials']}"))
        if not rule_kept_only and not bouts and a.get("load_lag_s"):
            lag = a["load_lag_s"]["mean"]
            out.append(
                (
                    f"{name}: the tension leads or meets the load (lag <= 0)",
                    lag <= 0.0,
                    f"lag {lag:+.3f} s (corr {a['load_corr']['mean']:.2f})",
                )
            )
    return out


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
        for key, what in (("tool_slide_mm", "absolute slide"), ("tool_rot_deg", "absolute turn")):
            va = mean_of(res, "adaptive", key)
            rivals = {c: mean_of(res, c, key) for c in ("none", "stabilizer", "reactive", "mppi") if c in sm}
            rivals = {c: v for c, v in rivals.items() if v is not None}
            if va is not None and rivals:
                ok = all(abs(va) <= abs(v) for v in rivals.values())
                out.append(
                    (
                        f"{name}: adaptive's mean {what} at most none's, stabilizer's, reactive's, mppi's",
                        ok,
                        f"{abs(va):.1f} vs " + ", ".join(f"{c} {abs(v):.1f}" for c, v in rivals.items()),
                    )
                )
        ta, tf = mean_of(res, "adaptive", "mean_tension_n"), mean_of(res, controllers.frontier(), "mean_tension_n")
        if ta is not None and tf is not None:
            out.append((f"{name}: adaptive's mean tension below firm's", ta < tf, f"{ta:.0f} N vs {tf:.0f} N"))
        if kept_only(res):
            out.append(
                (
                    f"{name}: adaptive keeps the tool 5/5",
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

"""The Markdown tables of the results page and the README, from an experiment's results object
alone: a tool's conditions, holding and effort, T_min, the summary over the tools, the held-out
draws, the study's claims, the long run, the training, L_eval against the slide, the yardstick's
changes and the README's headline table.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from grasp_stabilizer.lab.experiment import claims
from grasp_stabilizer.lab.experiment.claims import HELDOUT_SHOWN, heldout_goals
from grasp_stabilizer.lab.experiment.figures import effort_key, kept_only, long_run_figures
from grasp_stabilizer.lab.experiment.plan import split_arm
from grasp_stabilizer.lab.experiment.study import SCRIPTED
from grasp_stabilizer.shared.contracts import controllers
from grasp_stabilizer.shared.model.evaluation import EVAL_MARKS_S, mark_key

MARKS = tuple(int(m) for m in EVAL_MARKS_S)  # the marks, as the tables print them


# --- holding and effort: the measures in the field's terms -------------------------------------------
def _ci(mean: float | None, ci: Any, f: str) -> str:
    """``mean [lo, hi]`` (the interval where there is one)."""
    if mean is None:
        return "-"
    return f"{mean:{f}}" + (f" [{ci[0]:{f}}, {ci[1]:{f}}]" if ci else "")


def coupling_text(c: dict[str, Any] | None) -> str:
    """A condition's grip-load coupling: the median lead, gain and correlation over the trials
    whose grip moved with the load, and how many of them did; the word none when no trial's did."""
    if not c:
        return "-"
    if not c["coupled"]:
        return f"none (0/{c['trials']})"
    return f"{c['lead_s']:+.2f} s, x{c['gain']:.2f}, r {c['corr']:.2f} ({c['coupled']}/{c['trials']})"


def holding_table(res: dict[str, Any]) -> list[str]:
    """Per condition: the holding verdict (from the intervals), kept with its Wilson interval, the
    p95 |slide| and |turn| over the task with their bootstrap intervals, the end pose, the task
    window's tension (at work / at rest), the tension_ratio with its interval, and the grip-load
    coupling within the stroke; then the tension per channel. Only figures of conditions that
    hold are bolded."""
    summ, fr = res["summary"], res.get("frontier") or {}
    ratio, ratio_ci = fr.get("tension_ratio", {}), fr.get("tension_ratio_ci", {})
    head = [
        "condition",
        "holds",
        "kept [95 % CI]; trials by the rule",
        "p95 \\|slide\\| mm [CI]",
        "p95 \\|turn\\| deg [CI]",
        "end \\|slide\\| mm / \\|turn\\| deg",
        "tension N: task (work / rest)",
        "tension_ratio [CI]",
        "ratio to T_min_shaped",
        "coupling: lead, gain, r",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    holders = [c for c, s in summ.items() if s["holds"]]
    mean = lambda s, k: s[k]["mean"] if s.get(k) else None  # noqa: E731
    best = {
        k: _best({c: mean(summ[c], k) for c in holders}) if len(holders) > 1 else set(holders)
        for k in ("slide_p95_mm", "turn_p95_deg", "task_tension_n", "mean_tension_n")
    }
    for cond, s in summ.items():
        ci = s.get("ci") or {}

        def fig(k: str, f: str) -> str:
            v = _ci(mean(s, k), ci.get(k), f)
            return f"**{v}**" if cond in best.get(k, set()) else v

        kci = ci.get("kept")
        ran = s["trials"] - s["failed"]
        kept = f"{s['held_full']}/{ran}" + (f" [{kci[0]:.2f}, {kci[1]:.2f}]" if kci else "")
        if "trials_holding" in s:
            kept += f"; {s['trials_holding']} by the rule"
        end_s, end_t = mean(s, "slide_end_mm"), mean(s, "turn_end_deg")
        end = "-" if end_s is None else f"{end_s:.2f} / {'-' if end_t is None else f'{end_t:.1f}'}"
        work, rest = mean(s, "work_tension_n"), mean(s, "rest_tension_n")
        wr = "" if work is None else f" ({work:.0f} / {'-' if rest is None else f'{rest:.0f}'})"
        task = mean(s, effort_key(s))
        task_txt = "-" if task is None else (f"**{task:.0f}**" if cond in best[effort_key(s)] else f"{task:.0f}")
        cells = [
            f"`{cond}`",
            s["verdict"] if "verdict" in s else ("holds (end pose)" if s["holds"] else "does not hold (end pose)"),
            kept,
            fig("slide_p95_mm", ".2f"),
            fig("turn_p95_deg", ".1f"),
            end,
            task_txt + wr,
            _ci(ratio.get(cond), ratio_ci.get(cond), ".2f"),
            _ci((fr.get("tension_ratio_shaped") or {}).get(cond), None, ".2f"),
            coupling_text(s.get("coupling")),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    chans = [(c, s["channel_tension_n"]) for c, s in summ.items() if s.get("channel_tension_n")]
    if chans:
        n = len(chans[0][1])
        lines += ["", "Tension per channel over the task, N:", ""]
        lines += ["| condition | " + " | ".join(f"channel {k}" for k in range(n)) + " |", "|---|" + "---|" * n]
        lines += [f"| `{c}` | " + " | ".join(f"{x:.0f}" for x in v) + " |" for c, v in chans if len(v) == n]
    return lines


def _cell(text: str) -> str:
    """Text for a Markdown table cell (a bare | would end the cell)."""
    return text.replace("|", "\\|")


def _ms(v: dict[str, Any] | None, f: str = ".2f") -> str:
    return "-" if v is None else f"{v['mean']:{f}} ± {v['std']:{f}}"


#: the columns of a tool's table: (summary key, header, format); lower |mean| is better for each
TABLE_FIGURES: tuple[tuple[str, str, str], ...] = (
    ("l_eval_phase", "L_eval at phase (last 30 s)", ".2f"),
    ("tool_slide_mm", "slide mm", ".1f"),
    ("tool_rot_deg", "turn deg", ".1f"),
    ("task_tension_n", "mean tension N", ".0f"),
    ("peak_tension_n", "peak tension N", ".0f"),
    ("pred_error_T", "pred. error T ahead", ".3f"),
    ("smoothness", "smoothness mm/step", ".3f"),
)


def _best(values: dict[str, float | None], higher: bool = False, single: bool = False) -> set[str]:
    """The conditions with the best value (ties included); none where fewer than two have one,
    unless ``single`` (a column of holding figures: the one condition that holds is the best)."""
    have = {k: v for k, v in values.items() if v is not None}
    if len(have) < (1 if single else 2):
        return set()
    b = max(have.values()) if higher else min(have.values())
    return {k for k, v in have.items() if abs(v - b) <= 1e-12 * max(1.0, abs(b))}


def condition_table(res: dict[str, Any]) -> list[str]:
    """One row per condition; the best figure of each column in bold. The holding and effort figures
    (slide, turn, tension) are bolded among the conditions that hold only: the least tension of a
    condition that drops or slides the tool is no achievement."""
    marks = [m for m in MARKS if m <= res["task"]["seconds"] + 1e-9]
    cols = [(mark_key(m), f"L_eval @{m} s", ".3f" if m == 0 else ".2f") for m in marks] + list(TABLE_FIGURES)
    head = ["condition", *[h for _, h, _ in cols], "kept full run", "opt median / p99 ms"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    summ = res["summary"]
    holding_only = {"tool_slide_mm", "tool_rot_deg", "task_tension_n", "mean_tension_n", "peak_tension_n"}
    best = {
        k: _best(
            {
                c: (abs(sm[k]["mean"]) if sm.get(k) else None)
                for c, sm in summ.items()
                if sm.get("holds", True) or k not in holding_only
            },
            single=k in holding_only,
        )
        for k, _, _ in cols
    }
    best_kept = _best({c: float(sm["held_full"]) for c, sm in summ.items()}, higher=True)
    for cond, sm in summ.items():
        ok = sm["trials"] - sm["failed"]
        kept = f"{sm['held_full']}/{ok}" + (f" ({sm['failed']} failed)" if sm["failed"] else "")
        opt = "-" if sm["opt_median_ms"] is None else f"{sm['opt_median_ms']['mean']:.2f} / {sm['opt_p99_ms']['mean']:.2f}"
        cells = [f"`{cond}`"]
        for k, _, f in cols:
            v = _ms(sm.get(k), f)
            cells.append(f"**{v}**" if cond in best[k] else v)
        cells += [f"**{kept}**" if cond in best_kept else kept, opt]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def arm_forecast_table(res: dict[str, Any]) -> list[str]:
    """Per condition whose arm slowed (``@listen``, ``@arm:S``) or whose optimizer forecast the grip:
    the task's work (``Task.work_m``, the trials' mean) and its share of the full arm's (the same
    controller's condition without the ``@``, on the same seeds), the mean stroke scale, and the grip forecast's
    stroke-level record (lab/yardstick.forecast_hits): right, said it holds, held, strokes. Empty
    where no condition has either."""
    conds = res["conditions"]
    ok = {c: [r for r in rows if not r.get("error")] for c, rows in conds.items()}
    mean = lambda rows, k: float(np.mean([r[k] for r in rows])) if rows and all(r.get(k) is not None for r in rows) else None  # noqa: E731
    full = {c: mean(rows, "work_m") for c, rows in ok.items() if "@" not in c}
    any_full = next((w for w in full.values() if w), None)
    shown = [c for c, rows in ok.items() if "@" in c or any(r.get("forecast") for r in rows)]
    if not shown:
        return []
    lines = [
        "| condition | work, m | work kept | stroke scale | forecast right | said it holds | held | strokes |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in shown:
        rows = ok[c]
        work, scale = mean(rows, "work_m"), mean(rows, "stroke_scale_mean")
        full_work = full.get(split_arm(c)[0]) or any_full  # the same controller with the task's arm, where it ran
        fcs = [r["forecast"] for r in rows if r.get("forecast")]
        fm = lambda k: f"{np.mean([f[k] for f in fcs]):.2f}" if fcs else "-"  # noqa: E731
        lines.append(
            f"| `{c}` | {'-' if work is None else f'{work:.2f}'} | "
            f"{'-' if work is None or not full_work else f'{work / full_work:.0%}'} | {'-' if scale is None else f'{scale:.2f}'} | "
            f"{fm('hit_rate')} | {fm('said_holds')} | {fm('held')} | {sum(f['strokes'] for f in fcs) if fcs else '-'} |"
        )
    return lines


def claim_tables(results: dict[str, Any], place: str, always: bool = False) -> list[str]:
    """The page's tables of the study's claims (:mod:`.claims`) that go at ``place``; a table
    with no claim to check is left out unless ``always``."""
    L: list[str] = []
    for sec in claims.SECTIONS:
        if sec.place != place:
            continue
        rows = sec.check(results)
        if not rows and not always:
            continue
        L += [sec.heading, "", f"| {sec.kind} | {sec.verdict} | figures |", "|---|---|---|"]
        L += [f"| {_cell(c)} | {'yes' if ok else 'no' if ok is not None else '-'} | {_cell(figs)} |" for c, ok, figs in rows]
        L.append("")
    return L


def summary_table(results: dict[str, Any]) -> list[str]:
    """One table over every tool: rows are conditions; per tool the mean L_eval at phase (and the
    hammer's slide and grip effort, the broom's trials kept); the best of each column in bold."""
    ex = results["experiments"]
    conds = list(dict.fromkeys(c for r in ex.values() for c in r["summary"]))
    cols: list[tuple[str, str, Any, bool]] = []  # (header, run, getter(summary) -> value, higher is better)
    for name in ex:
        cols.append(
            (f"{name} L_eval at phase", name, lambda sm: sm["l_eval_phase"]["mean"] if sm.get("l_eval_phase") else None, False)
        )
        if not kept_only(ex[name]) and name == ex[name]["task"]["name"]:
            cols.append(
                (
                    f"{name} p95 slide mm",
                    name,
                    lambda sm: sm["slide_p95_mm"]["mean"] if sm.get("slide_p95_mm") else None,
                    False,
                )
            )
            cols.append(
                (f"{name} p95 turn deg", name, lambda sm: sm["turn_p95_deg"]["mean"] if sm.get("turn_p95_deg") else None, False)
            )
            cols.append(
                (
                    f"{name} tension N",
                    name,
                    lambda sm: sm[effort_key(sm)]["mean"] if sm.get(effort_key(sm)) else None,
                    False,
                )
            )
        if kept_only(ex[name]):
            cols.append((f"{name} kept", name, lambda sm: float(sm["held_full"]), True))
    fmt = lambda h, v: (
        "-"
        if v is None
        else (
            f"{int(v)}/5" if h.endswith("kept") else f"{v:.0f}" if "tension" in h else f"{v:.2f}" if "L_eval" in h else f"{v:.1f}"
        )
    )  # noqa: E731
    lines = ["| condition | " + " | ".join(h for h, _, _, _ in cols) + " |", "|---|" + "---|" * len(cols)]
    vals = {
        (c, k): (get(ex[run]["summary"][c]) if c in ex[run]["summary"] else None)
        for c in conds
        for k, (_, run, get, _) in enumerate(cols)
    }

    def holding_col(h: str) -> bool:
        return any(w in h for w in ("slide", "turn", "tension"))

    def eligible(c: str, h: str, run: str) -> bool:  # slide, turn and effort count only where the tool is held
        return not holding_col(h) or bool(ex[run]["summary"].get(c, {}).get("holds", True))

    best = {
        k: _best({c: vals[(c, k)] for c in conds if eligible(c, h, run)}, higher=hi, single=holding_col(h))
        for k, (h, run, _, hi) in enumerate(cols)
    }
    for c in conds:
        cells = []
        for k, (h, run, _, _) in enumerate(cols):
            v = vals[(c, k)]
            txt = fmt(h, v)
            if h.endswith("kept") and v is not None:
                txt = f"{int(v)}/{ex[run]['summary'][c]['trials']}"
            cells.append(f"**{txt}**" if c in best[k] else txt)
        lines.append(f"| `{c}` | " + " | ".join(cells) + " |")
    return lines


def _scheduled_cell(res: dict[str, Any]) -> str:
    """What ``scheduled`` squeezed on a tool: its fitted level, and on a tool in bouts its fitted rest and lead."""
    if SCRIPTED not in res["summary"]:
        return "-"
    fit = ((res.get("tuning") or {}).get("fitted") or {}).get(SCRIPTED) or {}
    sl = fit.get("controllers.scheduled.level_mm", res.get("scheduled_level_mm"))
    if sl is None:
        return "its setting (no level holds)"
    rest, lead = fit.get("controllers.scheduled.rest_mm"), fit.get("controllers.scheduled.lead_s")
    extra = "" if rest is None else f", {rest:g} mm at rest, from {lead:g} s before a bout"
    return f"{sl:g} mm at work{extra} (fitted on tuning seeds)"


def heldout_section(results: dict[str, Any]) -> list[str]:
    """The held-out draws' summary: per condition over the draws, the share that holds (with its
    Wilson interval), the tension_ratio's median and interquartile range over the draws with a
    T_min, and where no squeeze holds, how often it held and its median p95 slide against the
    firm curve's best level there; then each draw's tool."""
    from grasp_stabilizer.lab.yardstick import wilson_ci

    h = results["heldout"]
    sd = h["seeds"]
    L = [
        "## Held-out tools",
        "",
        f"Tool variants drawn on held-out seeds ({sd['range_first']}-{sd['range_last']}; these draws: "
        f"{', '.join(map(str, sd['seeds']))}), each with its own models, firm curve and T_min; the trials on evaluation "
        "seeds. No setting was chosen on them. The ranges: " + ", ".join(f"{k} {v}" for k, v in h["ranges"].items()) + ".",
        "",
        "| condition | holds (draws) [95 % CI] | with a T_min: holds | tension_ratio median [IQR] | "
        "ratio to T_min_shaped, median [IQR] (draws) | no T_min: holds | p95 slide mm, median (curve's best) |",
        "|---|---|---|---|---|---|---|",
    ]
    f2 = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    for c, s in h["summary"].items():
        ci = wilson_ci(s["holds"], s["draws"])
        iqr, iqs = s["tension_ratio_iqr"], s.get("tension_ratio_shaped_iqr")
        L.append(
            f"| `{c}` | {s['holds']}/{s['draws']}" + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "") + " | "
            f"{s['holds_with_t_min']}/{s['draws_with_t_min']} | {f2(s['tension_ratio_median'])}"
            + (f" [{iqr[0]:.2f}, {iqr[1]:.2f}]" if iqr else "")
            + f" | {f2(s.get('tension_ratio_shaped_median'))}"
            + (f" [{iqs[0]:.2f}, {iqs[1]:.2f}] ({s['draws_with_t_min_shaped']})" if iqs else "")
            + f" | {s['holds_without_t_min']}/{s['draws_without_t_min']} | "
            f"{f2(s['slide_p95_median_without_t_min'])} ({f2(s['curve_best_slide_p95_median_without_t_min'])}) |"
        )
    goals = heldout_goals(h["summary"])
    if goals:
        mark = {True: "reached", False: "not reached", None: "not measured"}
        L += ["", "The anticipatory stabilizer's held-out goals:", "", "| goal | reached | figures |", "|---|---|---|"]
        L += [f"| {g} | {mark[ok]} | {fig} |" for g, ok, fig in goals]
    shown = [c for c in HELDOUT_SHOWN if c in h["summary"]]
    L += [
        "",
        "Each draw: its T_min and T_min_shaped, and per controller its verdict and tension_ratio.",
        "",
        "| draw | task | tool (changed from the default) | T_min | T_min_shaped | " + " | ".join(f"`{c}`" for c in shown) + " |",
        "|---|---|---|---|---|" + "---|" * len(shown),
    ]
    for name, res in results["experiments"].items():
        fr = res.get("frontier") or {}
        tn, tsh = fr.get("t_min_n"), fr.get("t_min_shaped_n")
        over = ", ".join(f"{k} {v:g}" for k, v in res["tool_overrides"].items())
        cells = []
        for c in shown:
            sc, ratio = res["summary"].get(c), (fr.get("tension_ratio") or {}).get(c)
            cells.append("-" if sc is None else f"{sc['verdict']}" + ("" if ratio is None else f", {ratio:.2f}"))
        L.append(
            f"| {name} | {res['task']['name']} | {over} | {'none holds' if tn is None else f'{tn:.1f} N'} | "
            f"{'-' if tsh is None else f'{tsh:.1f} N'} | " + " | ".join(cells) + " |"
        )
    return L + [""]


# --- T_min, release times, the long run, the training ------------------------------------------
def t_min_table(ex: dict[str, Any]) -> list[str]:
    """Per tool with a firm curve: its holding rule, T_min (interpolated, and sampled with its
    level), T_min_shaped and what ``scheduled`` squeezed there."""
    L = [
        f"| tool | holding rule | T_min (interpolated) | T_min sampled (level) | T_min_shaped | `{SCRIPTED}` squeezes |",
        "|---|---|---|---|---|---|",
    ]
    for name, res in ex.items():
        fr = res.get("frontier") or {}
        if fr.get("points"):
            tn, tl = fr["t_min_n"], fr["t_min_level_mm"]
            sch = _scheduled_cell(res)
            t_min_txt = "none holds" if tn is None else f"{tn:.1f} N"
            ts = fr.get("t_min_sampled_n", tn)
            sampled = "-" if tl is None else f"{ts:.1f} N ({tl:g} mm)"
            tsh = fr.get("t_min_shaped_n")
            shaped_txt = "-" if "t_min_shaped_n" not in fr else ("not shown to hold" if tsh is None else f"{tsh:.1f} N")
            L.append(f"| {name} | {_cell(fr['rule'])} | {t_min_txt} | {sampled} | {shaped_txt} | {sch} |")
    return L


def release_table(res: dict[str, Any]) -> list[str]:
    """Per condition, when each trial released the tool (s after the start; '-': kept it the whole run)."""
    n = len(next(iter(res["conditions"].values())))
    L = ["| condition | " + " | ".join(f"trial {j + 1}" for j in range(n)) + " |", "|---|" + "---|" * n]
    for c, rows in res["conditions"].items():
        cells = ["failed" if r["error"] else "-" if r["released_at_s"] is None else f"{r['released_at_s']:.1f}" for r in rows]
        L.append(f"| `{c}` | " + " | ".join(cells) + " |")
    return L


def long_run_table(long_run: dict[str, Any]) -> list[str]:
    """The long run's conditions: model swaps, the prediction error first and last, L_eval and the slide."""
    L = [
        "| condition | model swaps | pred. error, first 60 s | pred. error, last 60 s | L_eval 60-120 s | L_eval last 60 s | slide mm |",
        "|---|---|---|---|---|---|---|",
    ]
    f4 = lambda v: "-" if v is None else f"{v:.4f}"  # noqa: E731
    f2 = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    for cond, f in long_run_figures(long_run).items():
        L.append(
            f"| `{cond}` | {f['swaps']} | {f4(f['pred_error_first_60s'])} | {f4(f['pred_error_last_60s'])} | "
            f"{f2(f['l_eval_60_120s'])} | {f2(f['l_eval_last_60s'])} | {f2(f['tool_slide_mm'])} |"
        )
    return L


def training_table(training: dict[str, Any]) -> list[str]:
    """The final test L_origin of each search mode's models, over the training seeds."""
    L = ["| data | final test L_origin (mean ± sd) | seeds |", "|---|---|---|"]
    for mode, v in training["final_test_loss"].items():
        L.append(f"| {mode} | {_ms(v, '.4f')} | {v['n'] if v else 0} |")
    return L


def grip_table(results: dict[str, Any]) -> list[str]:
    """Per tool: its held trials and the rank correlation of L_eval and |slide| at their end."""
    pairs = grip_pairs(results)
    L = ["| tool | trials | rho |", "|---|---|---|"]
    for name, r in per_run_spearman(results).items():
        n = sum(1 for p in pairs if p[0] == name)
        L.append(f"| {name} | {n} | {'-' if r is None else f'{r:+.2f}'} |")
    return L


# --- L_eval against the real grip ----------------------------------------------------------------
def spearman(x: list[float], y: list[float]) -> float | None:
    """Rank correlation (no scipy needed for one number); None below 3 points."""
    if len(x) < 3:
        return None
    rx, ry = np.argsort(np.argsort(x)).astype(float), np.argsort(np.argsort(y)).astype(float)
    if rx.std() == 0 or ry.std() == 0:
        return None
    return float(np.corrcoef(rx, ry)[0, 1])


def grip_pairs(results: dict[str, Any]) -> list[tuple[str, str, float, float]]:
    """(run, condition, L_eval 2 s average at the end, |tool slide| at the end in mm), every held trial."""
    out = []
    for name, res in results["experiments"].items():
        for cond in res["conditions"]:
            for row, ser in zip(res["conditions"][cond], res["series"][cond]):
                if row["error"] is None and row["released_at_s"] is None and ser.get("l_eval_ma"):
                    out.append((name, cond, float(ser["l_eval_ma"][-1]), abs(float(row["tool_slide_mm"]))))
    return out


def per_run_spearman(results: dict[str, Any]) -> dict[str, float | None]:
    """Rank correlation of L_eval and |slide| within each tool (pooling tools mixes scales)."""
    pairs = grip_pairs(results)
    return {
        name: spearman([p[3] for p in pairs if p[0] == name], [p[2] for p in pairs if p[0] == name])
        for name in results["experiments"]
    }


# --- the yardstick's changes: old results against new ---------------------------------------------
def yardstick_changes(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Old against new, per tool and condition both ran: T_min, each condition's tension_ratio and
    holding, with the figure that moved against the condition marked. ``old``: a results object
    from before the yardstick (end pose, effort with the pre-roll, sampled T_min, seeds 10000 on);
    ``new``: one by it. A verdict that moved from holds to anything else, or a ratio that rose,
    moved against the condition."""
    L = [
        "| tool | T_min old (level) | T_min new: interpolated, sampled (level) | condition | ratio old | ratio new [CI] "
        "| holds old (end pose) | verdict new (p95, intervals) | against it |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, res in new["experiments"].items():
        o = old["experiments"].get(name)
        if o is None:
            continue
        fo, fn = o.get("frontier") or {}, res.get("frontier") or {}
        t_old = "none holds" if fo.get("t_min_n") is None else f"{fo['t_min_n']:.1f} N ({fo['t_min_level_mm']:g} mm)"
        t_new = (
            "none holds"
            if fn.get("t_min_n") is None
            else f"{fn['t_min_n']:.1f}, {fn.get('t_min_sampled_n', fn['t_min_n']):.1f} N ({fn['t_min_level_mm']:g} mm)"
        )
        first = True
        for c, s in res["summary"].items():
            if c.startswith(controllers.frontier() + ":") or c not in o["summary"]:
                continue
            so = o["summary"][c]
            ro, rn = (fo.get("tension_ratio") or {}).get(c), (fn.get("tension_ratio") or {}).get(c)
            rci = (fn.get("tension_ratio_ci") or {}).get(c)
            against = []
            if so["holds"] and s.get("verdict") != "holds":
                against.append("holding")
            if ro is not None and rn is not None and rn > ro + 0.005:
                against.append("ratio")
            L.append(
                f"| {name if first else ''} | {t_old if first else ''} | {t_new if first else ''} | `{c}` | "
                f"{'-' if ro is None else f'{ro:.2f}'} | {_ci(rn, rci, '.2f')} | {'yes' if so['holds'] else 'no'} | "
                f"{s.get('verdict', '-')} | {', '.join(against) or '-'} |"
            )
            first = False
    return L


# --- the README's headline table -------------------------------------------------------------------
def readme_table(results: dict[str, Any]) -> list[str]:
    """Per tool: T_min, and for the main conditions the tension_ratio and whether they hold (where no
    squeeze holds: whether they do, with their slide and turn)."""
    ex = results["experiments"]
    conds = [c for c in claims.HEADLINE_CONDITIONS if any(c in r["summary"] for r in ex.values())]
    lines = [
        "| tool | T_min (level) | " + " | ".join(f"`{c}`" for c in conds) + " |",
        "|---|---|" + "---|" * len(conds),
    ]
    for name, res in ex.items():
        fr, sm = res.get("frontier") or {}, res["summary"]
        tn, tl = fr.get("t_min_n"), fr.get("t_min_level_mm")
        cells = [name, "none holds" if tn is None else f"{tn:.0f} N ({tl:g} mm)"]
        for c in conds:
            s = sm.get(c)
            if s is None:
                cells.append("-")
                continue
            verdict = s.get("verdict") or ("holds" if s["holds"] else ("drops" if s["dropped"] else "slides"))
            r = (fr.get("tension_ratio") or {}).get(c)
            rci = (fr.get("tension_ratio_ci") or {}).get(c)
            cells.append((_ci(r, rci, ".2f") + f", {verdict}") if r is not None else verdict)
        lines.append("| " + " | ".join(cells) + " |")
    m = results["machine"]
    lines += [
        "",
        f"Each cell: `tension_ratio` (mean tension over the task / T_min, interpolated; [95 % interval]) and whether the "
        f"condition holds the tool, read from the intervals: holds, slides, turns, drops, or not shown ({_rules(ex)}). "
        f"T_min (level): the interpolated least holding tension of the firm curve and the sampled level above it. "
        f"{results['plan']['trials']} trials on evaluation seeds; "
        f"{m['cpu']}, {m['date']}; `{results.get('command') or 'grasp-stabilizer experiment ' + results['experiment']}`.",
    ]
    return lines


def _rules(ex: dict[str, Any]) -> str:
    """The holding rules of the tools in ``ex``: the common one, then each task's own."""
    by: dict[str, list[str]] = {}
    for res in ex.values():
        rule = (res.get("frontier") or {}).get("rule") or res.get("holding_rule")
        if rule:
            by.setdefault(rule, [])
            if res["task"]["name"] not in by[rule]:
                by[rule].append(res["task"]["name"])
    if not by:
        return "the holding rule of each task"
    common = max(by, key=lambda k: len(by[k]))
    return "; ".join([common, *(f"the {', '.join(t)}: {k}" for k, t in by.items() if k != common)])

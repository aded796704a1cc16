"""Plots (matplotlib, PNG) and the results page (Markdown) of an experiment's results object.

Everything here reads only the JSON that :func:`grasp_stabilizer.lab.experiment.run_experiment` returns, so
a page can be made again from a saved run without simulating anything.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from grasp_stabilizer.lab.experiment import claims
from grasp_stabilizer.lab.experiment.claims import HELDOUT_SHOWN, heldout_goals
from grasp_stabilizer.lab.experiment.figures import effort_key, kept_only, long_run_figures, series_of
from grasp_stabilizer.lab.experiment.plan import SCRIPTED, TRAINING_TASK
from grasp_stabilizer.shared.contracts import controllers
from grasp_stabilizer.shared.model.evaluation import EVAL_MARKS_S, mark_key

MARKS = tuple(int(m) for m in EVAL_MARKS_S)  # the marks, as the tables print them


def _plt():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:  # type: ignore[no-untyped-def]
    """Every plot ends the same way: laid out, written as PNG, closed (matplotlib keeps figures)."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _band(ax, t, rows, colour, label):  # type: ignore[no-untyped-def]
    """Mean line and min-max band of equally long series."""
    n = min(len(r) for r in rows)
    a = np.array([r[:n] for r in rows], dtype=float)
    ax.plot(t[:n], a.mean(axis=0), color=colour, label=f"{label} (n={len(rows)})", lw=1.6)
    if len(rows) > 1:
        ax.fill_between(t[:n], a.min(axis=0), a.max(axis=0), color=colour, alpha=0.15, lw=0)


def plot_over_time(res: dict[str, Any], key: str, ylabel: str, title: str, path: Path) -> Path:
    plt = _plt()
    rate = res["task"]["rate_hz"]
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    for cond in res["conditions"]:
        rows = series_of(res, cond, key)
        if rows:
            t = np.arange(max(len(r) for r in rows)) / rate
            _band(ax, t, rows, controllers.colour(cond), cond)
    if key == "l_eval_ma":
        for cond, rows in res["conditions"].items():  # a release is where the curve stops meaning anything
            for r in rows:
                if r["error"] is None and r["released_at_s"] is not None:
                    ax.axvline(r["released_at_s"], color=controllers.colour(cond), ls=":", lw=0.8)
    ax.set_xlabel("time since the task started, s")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    _save(fig, path)
    return path


def plot_bars(res: dict[str, Any], title: str, path: Path) -> Path:
    """The paper's bar chart: the 2 s average of L_eval 0, 30 and 60 s in, mean and sd."""
    plt = _plt()
    conds = list(res["conditions"])
    marks = [m for m in MARKS if m <= res["task"]["seconds"] + 1e-9]
    fig, ax = plt.subplots(figsize=(7.5, 3.4))
    w = 0.8 / max(1, len(conds))
    for k, cond in enumerate(conds):
        sm = res["summary"][cond]
        means = [sm[mark_key(m)]["mean"] if sm[mark_key(m)] else np.nan for m in marks]
        sds = [sm[mark_key(m)]["std"] if sm[mark_key(m)] else 0.0 for m in marks]
        x = np.arange(len(marks)) + (k - (len(conds) - 1) / 2) * w
        ax.bar(x, means, w, yerr=sds, capsize=3, color=controllers.colour(cond), label=cond)
    ax.set_xticks(np.arange(len(marks)), [f"{m} s" for m in marks])
    ax.set_ylabel("L_eval, 2 s moving average")
    ax.set_title(title, fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, ncol=3)
    _save(fig, path)
    return path


def plot_training(tr: dict[str, Any], path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.0, 3.4))
    # each search mode in the colour of the first condition that runs over its model
    of_mode = {m: c for c, (_, m) in reversed(list(controllers.conditions().items())) if m is not None}
    for mode, colour in ((m, controllers.colour(of_mode.get(m, ""))) for m in ("variable", "constant")):
        rows = [r["test_loss"] for r in tr["curves"][mode] if r["test_loss"]]
        if not rows:
            continue
        for r in rows:
            ax.plot(np.arange(1, len(r) + 1), r, color=colour, alpha=0.25, lw=0.8)
        n = min(len(r) for r in rows)
        ax.plot(
            np.arange(1, n + 1),
            np.mean([r[:n] for r in rows], axis=0),
            color=colour,
            lw=1.8,
            label=f"{mode.capitalize()} Search data (mean of {len(rows)} seeds)",
        )
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("test L_origin")
    ax.set_title(f"Test loss during training ({tr.get('task', TRAINING_TASK)}), Variable vs Constant Search data", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    _save(fig, path)
    return path


def plot_success(res: dict[str, Any], title: str, path: Path) -> Path:
    """How long each trial kept the tool (the paper's brooming table, as a picture)."""
    plt = _plt()
    conds = list(res["conditions"])
    secs = res["task"]["seconds"]
    fig, ax = plt.subplots(figsize=(7.0, 0.6 + 0.45 * len(conds)))
    for k, cond in enumerate(conds):
        for j, r in enumerate(res["conditions"][cond]):
            if r["error"] is not None:
                ax.plot([0], [k + 0.12 * j], "x", color="k")
                continue
            kept = secs if r["released_at_s"] is None else r["released_at_s"]
            ax.plot([0, kept], [k + 0.12 * j] * 2, color=controllers.colour(cond), lw=2)
            if r["released_at_s"] is not None:
                ax.plot([kept], [k + 0.12 * j], "v", color="k", ms=4)
    ax.set_yticks(np.arange(len(conds)) + 0.12 * (max(len(v) for v in res["conditions"].values()) - 1) / 2, conds)
    ax.set_xlim(0, secs * 1.02)
    ax.set_xlabel("time the tool was kept, s (triangle: released)")
    ax.set_title(title, fontsize=10)
    ax.grid(axis="x", alpha=0.3)
    _save(fig, path)
    return path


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


def plot_scatter(results: dict[str, Any], path: Path) -> tuple[Path, dict[str, float | None]]:
    """L_eval against the tool's real slide: does the grip metric track the grip?"""
    plt = _plt()
    pairs = grip_pairs(results)
    fig, ax = plt.subplots(figsize=(7.0, 4.4))
    markers = dict(zip(results["experiments"], "os^Dvp<>"))
    for name, cond, le, sl in pairs:
        ax.scatter(sl, le, s=18, color=controllers.colour(cond), marker=markers.get(name, "o"), alpha=0.8)
    order = list(controllers.conditions())
    for cond in sorted(
        {c for _, c, _, _ in pairs},
        key=lambda c: (order.index(c.partition(":")[0]) if c.partition(":")[0] in order else len(order), c),
    ):
        ax.scatter([], [], color=controllers.colour(cond), label=cond, s=18)
    for name, m in markers.items():
        ax.scatter([], [], color="k", marker=m, label=name, s=18)
    rho = per_run_spearman(results)
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_xlabel("|tool slide| at the end of the trial, mm (ground truth)")
    ax.set_ylabel("L_eval, 2 s average at the end")
    txt = ", ".join(f"{k} {v:+.2f}" for k, v in rho.items() if v is not None)
    import textwrap

    ax.set_title(
        "\n".join(
            ["L_eval against real grip change, held trials", *textwrap.wrap(f"rank correlation within each tool: {txt}", 80)]
        )
        if txt
        else "L_eval against real grip change",
        fontsize=8,
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    _save(fig, path)
    return path, rho


def write_plots(results: dict[str, Any], out_dir: str | Path) -> list[Path]:
    """Every plot of ``results`` into ``out_dir``; the files written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    for name, res in results["experiments"].items():
        tool = ", ".join(f"{k}={v:g}" for k, v in res["tool_overrides"].items()) or "default tool"
        files.append(
            plot_over_time(
                res, "l_eval_ma", "L_eval, 2 s moving average", f"{name} ({tool}): L_eval over time", out / f"l_eval_{name}.png"
            )
        )
        files.append(
            plot_over_time(
                res,
                "tool_slide_mm",
                "tool slide along the handle, mm",
                f"{name}: tool slide (simulation ground truth)",
                out / f"slide_{name}.png",
            )
        )
        files.append(plot_bars(res, f"{name}: L_eval 0, 30 and 60 s after the start (mean, sd)", out / f"bars_{name}.png"))
        if kept_only(res):
            files.append(plot_success(res, f"{name}: how long the tool was kept", out / f"success_{name}.png"))
        if effort_pairs(res):
            files.append(
                plot_effort(res, f"{name}: slide against grip effort, every trial (+: the mean)", out / f"effort_{name}.png")
            )
        if (res.get("frontier") or {}).get("points"):
            files.append(plot_frontier(res, f"{name}: holding against effort", out / f"frontier_{name}.png"))
    lr = results.get("long_run")
    if lr and any(not r.get("error") for r in lr.get("conditions", {}).values()):
        files.append(plot_long_run(lr, out / "long_run_hammer.png"))
    if results.get("training"):
        files.append(plot_training(results["training"], out / "training.png"))
    if results["experiments"]:
        files.append(plot_scatter(results, out / "l_eval_vs_slide.png")[0])
    return files


def plot_frontier(res: dict[str, Any], title: str, path: Path) -> Path:
    """p95 slide and turn against the mean task tension: the firm curve a line, every other
    condition a point; down and left is better, and a point below the curve holds better for the
    same effort. (Results from before the yardstick: the end pose and the old effort.)"""
    plt = _plt()
    fr = res.get("frontier") or {}
    pts = [p for p in fr.get("points", []) if p["mean_tension_n"] is not None]
    fig, axes = plt.subplots(1, 2, figsize=(10.0, 4.0))
    p95 = any(p.get("slide_p95_mm") is not None for p in pts)
    for ax, key, sm_key, label in (
        (axes[0], "slide_p95_mm", "slide_p95_mm", "p95 |slide| over the task, mm")
        if p95
        else (axes[0], "tool_slide_mm", "tool_slide_abs_mm", "mean |slide| at the end, mm"),
        (axes[1], "turn_p95_deg", "turn_p95_deg", "p95 |turn| over the task, deg")
        if p95
        else (axes[1], "tool_rot_deg", "tool_rot_deg", "mean turn at the end, deg"),
    ):
        held = [p for p in pts if p[key] is not None]  # a level that dropped the tool in every trial has no pose
        if held:
            ax.plot(
                [p["mean_tension_n"] for p in held],
                [p[key] for p in held],
                "-o",
                color=controllers.colour(controllers.frontier()),
                ms=3,
                label="firm curve",
            )
            for p in held:
                ax.annotate(
                    f"{p['level_mm']:g}", (p["mean_tension_n"], p[key]), fontsize=6, xytext=(2, 2), textcoords="offset points"
                )
        for cond, s in res["summary"].items():
            ek = effort_key(s)
            if cond.startswith(controllers.frontier() + ":") or s.get(ek) is None or s.get(sm_key) is None:
                continue
            ax.scatter(
                [s[ek]["mean"]],
                [s[sm_key]["mean"]],
                s=40,
                color=controllers.colour(cond),
                label=cond,
                marker="o" if s["holds"] else "x",
            )
        if fr.get("t_min_n"):
            ax.axvline(fr["t_min_n"], color="k", lw=0.6, ls=":", label="T_min")
        ax.set_xlabel("effort: mean summed tension over the task, N" if p95 else "effort: mean summed tension, N")
        ax.set_ylabel(label)
        ax.set_yscale("symlog", linthresh=1.0)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=6, ncol=2)
    fig.suptitle(title + " (o holds, x does not or not shown; numbers: squeeze mm)", fontsize=9)
    _save(fig, path)
    return path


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


def effort_pairs(res: dict[str, Any]) -> list[tuple[str, float, float]]:
    """(condition, mean summed tension N, p95 |slide| mm) of every trial that ran (the old effort
    and the end pose for results from before the yardstick)."""
    return [
        (
            c,
            float(r[effort_key(r)]),
            float(r["slide_p95_mm"]) if r.get("slide_p95_mm") is not None else abs(float(r["tool_slide_mm"])),
        )
        for c, rows in res["conditions"].items()
        for r in rows
        if r["error"] is None and r.get(effort_key(r)) is not None
    ]


def plot_effort(res: dict[str, Any], title: str, path: Path) -> Path:
    """The tool's slide against the grip effort, every trial: down and left is better."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for cond in res["conditions"]:
        pts = [(t, sl) for c, t, sl in effort_pairs(res) if c == cond]
        if pts:
            ax.scatter([p[0] for p in pts], [p[1] for p in pts], s=22, color=controllers.colour(cond), label=cond, alpha=0.85)
            m = np.mean(np.array(pts), axis=0)
            ax.scatter([m[0]], [m[1]], s=90, marker="+", color=controllers.colour(cond), lw=2)
    ax.set_yscale("symlog", linthresh=1.0)
    ax.set_xlabel("grip effort: mean summed muscle tension over the task, N")
    ax.set_ylabel("p95 |tool slide| over the task, mm")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    _save(fig, path)
    return path


def plot_long_run(long_run: dict[str, Any], path: Path) -> Path:
    """The long hammer run: the model's error T steps ahead and L_eval, with and without online adaptation."""
    plt = _plt()
    rate = long_run["rate_hz"]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.5, 5.4), sharex=True)
    for cond, r in long_run["conditions"].items():
        if r.get("error"):
            continue
        col = controllers.colour(cond)
        pe = np.array(r["pred_error_T"], dtype=float)
        if len(pe):
            w = max(1, round(10.0 * rate))
            a1.plot(pe[:, 0], pe[:, 1], color=col, alpha=0.2, lw=0.6)
            a1.plot(
                pe[w - 1 :, 0],
                np.convolve(pe[:, 1], np.ones(w) / w, mode="valid"),
                color=col,
                lw=1.6,
                label=f"{cond} ({r['swaps']} swaps)" if r.get("swaps") else cond,
            )
        le = np.array(r["l_eval_ma"], dtype=float)
        a2.plot(np.arange(len(le)) / rate, le, color=col, lw=1.2, label=cond)
    a1.set_ylabel("prediction error T steps ahead\n(RMS, model units; 10 s mean)")
    a1.set_yscale("log")
    a1.grid(alpha=0.3, which="both")
    a1.legend(fontsize=8)
    a2.set_ylabel("L_eval, 2 s moving average")
    a2.set_xlabel("time since the hammering started, s")
    a2.grid(alpha=0.3)
    a1.set_title(f"{long_run['seconds']:g} s of hammering: online adaptation against the same model frozen", fontsize=10)
    _save(fig, path)
    return path


def _claim_tables(results: dict[str, Any], place: str, always: bool = False) -> list[str]:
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


#: results written before the simulated hands were plug-ins ran on the project's hand
_DEFAULT_HAND = "flexible"


def write_results_md(
    results: dict[str, Any],
    path: str | Path,
    plots: list[Path],
    json_path: str | Path | None = None,
    notes: str | Path | None = None,
    heldout: dict[str, Any] | None = None,
    heldout_json: str | Path | None = None,
) -> Path:
    """``docs/results.md``: the command, the machine, the checks, the tables, the plots.

    ``heldout``: the results of an ``experiment heldout`` run (read from ``heldout_json``) whose
    summary the page shows beside its own figures, with that run's command, machine and date.

    ``notes``: a hand-written discussion (Markdown) to include; by default ``<page>-notes.md``
    beside ``path`` (``results-notes.md`` for ``results.md``) when it exists.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rel = {
        p.name: Path(p).resolve().relative_to(path.parent.resolve())
        if Path(p).resolve().is_relative_to(path.parent.resolve())
        else Path(p)
        for p in plots
    }

    def img(name: str, alt: str) -> list[str]:
        return [f"![{alt}]({rel[name].as_posix()})", ""] if name in rel else []

    m = results["machine"]
    plan = results["plan"]
    # the discussion beside the page: results.md's is results-notes.md, results-myohand.md's results-myohand-notes.md
    notes_path: Path | None = Path(notes) if notes is not None else path.with_name(f"{path.stem}-notes.md")
    if not notes_path.exists():
        notes_path = None
    hand = results.get("sim_hand") or {"name": _DEFAULT_HAND, "n_muscles": 4, "n_loadcells": 9}  # runs before hands
    on_hand = "" if hand["name"] == _DEFAULT_HAND else f" on {hand['name']}"
    L = [
        f"# Results{on_hand}: the paper's experiments in simulation",
        "",
        f"_Generated by `grasp-stabilizer experiment {results['experiment']}`; do not edit by hand"
        + (f" (the discussion comes from `{notes_path.name}` beside this page)._" if notes_path else "._"),
        "",
        f"- Command: `{results.get('command') or 'grasp-stabilizer experiment ' + results['experiment']}`"
        + "".join(f"; merged with `{c}`" for c in results.get("merged_commands", [])),
        f"- Machine: {m['cpu']}, {m['cores']} cores, {m['memory_gib']} GiB; {m['platform']}; Python {m['python']}; "
        + ", ".join(f"{k} {v}" for k, v in m["versions"].items() if v),
        f"- Date: {m['date']}; wall time {results['wall_s'] / 60:.1f} min"
        + (f"; services restarted: {results['restarts']}" if results.get("restarts") else ""),
        f"- {plan['trials']} trial(s) per condition, seed {plan['seed']}; search {plan['search_episodes']} x {plan['episode_steps']} "
        f"steps per model; every service its own process over Zenoh, lockstep clock, MuJoCo hand `{hand['name']}` "
        f"({hand['n_muscles']} channels, {hand['n_loadcells']} load cells)"
        + (f"; the trials on {results['hands']} simulated hands at once." if results.get("hands", 1) > 1 else ".")
        + (f" Raw figures: `{Path(json_path).as_posix()}`." if json_path else ""),
        "",
    ]
    ex = results["experiments"]
    if results.get("heldout"):
        L += heldout_section(results)
    elif heldout is not None and heldout.get("heldout"):
        sec = heldout_section(heldout)
        runs = []
        for part in heldout.get("parts") or [heldout]:
            pm = part["machine"]
            runs.append(
                f"`{part.get('command') or 'grasp-stabilizer experiment heldout'}` ({pm['cpu']}, {pm['cores']} cores; "
                f"{pm['date']}; wall time {float(part['wall_s']) / 60:.1f} min"
                + ("; cut short: the draws it finished" if part.get("partial") else "")
                + ")"
            )
        head = "_From " + "; and ".join(runs) + f"; {heldout['plan']['trials']} trial(s) per condition"
        head += (f"; raw figures `{heldout_json}`" if heldout_json else "") + "._"
        L += sec[:2] + [head, ""] + sec[2:]
    if any((r.get("frontier") or {}).get("points") for r in ex.values()):
        L += [
            "## Holding and effort: the firm curve",
            "",
            'Holding is judged over the task, not at its end (docs/method.md, "The yardstick"): per trial the p95 and '
            "max of the tool's |slide| along the handle and |turn| in the palm from the motion's start (simulation ground "
            "truth), and the end pose beside them; a dropped trial is counted apart and its pose is not averaged with the "
            "held ones. A condition **holds** where every trial kept the tool and the 95 % interval (the expanded percentile "
            "bootstrap, as wide as Student's t for five trials) of its mean "
            "p95 figures lies under the task's bounds; it **slides** or **turns** where the interval lies over one, **drops** "
            "where a trial dropped the tool, and is **not shown** otherwise. Effort is the summed muscle tension over the "
            "task window only (the pre-roll, where conditions differ in what they do, is not counted), at work and at rest "
            f"apart and per channel. The firm curve is a constant squeeze of every muscle (`{controllers.frontier()}:K`, K mm); "
            "**T_min** is the least tension at which it meets the holding rule (on its levels' mean p95 figures), interpolated "
            "between the two levels that bracket the crossing, with the sampled level beside it; `tension_ratio` = mean task "
            "tension / T_min (its interval from the condition's trials; T_min taken as known); T_min_shaped is the tension of "
            "`firm-shaped`, the per-channel squeeze fitted on tuning seeds, where it holds. The coupling is how the commanded "
            "squeeze moves with the tool's load within each stroke: the lead (positive: the squeeze moves first), the gain "
            "(mm of squeeze per N of load) and the correlation at the best lead within a quarter stroke each way, over the "
            "trials whose squeeze moved with the load; `none` for a squeeze that does not. Only holding figures are bolded.",
            "",
        ]
        L += [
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
        L.append("")
        L += _claim_tables(results, "frontier")
        for name, res in ex.items():
            if (res.get("frontier") or {}).get("points"):
                L += (
                    [f"### {name}: holding and effort", ""]
                    + holding_table(res)
                    + [""]
                    + img(f"frontier_{name}.png", f"{name} holding against effort")
                )
    if results["experiments"]:
        L += [
            "## At a glance",
            "",
            "Mean over the trials; L_eval at phase over the last 30 s; the best figure of each column in bold.",
            "",
        ]
        L += summary_table(results) + [""]
    L += _claim_tables(results, "claims", always=True)
    if notes_path:
        L += [notes_path.read_text().rstrip(), ""]
    L += _claim_tables(results, "goals")
    models_of = {
        "variable": "a model trained on Variable Search data",
        "constant": "a model trained on Constant Search data",
        "task": "a model trained on Variable Search data mixed with search during the task motion",
    }
    L += ["## Conditions", ""]
    models_of.update(
        plan="a motion-aware model (the arm's plan as input) trained on Variable Search data mixed with search during the task motion in bouts",
        **{"plan-blind": "the motion-aware model's data, trained without the plan"},
    )
    for cond, (alg, mode) in controllers.conditions().items():
        ran = sorted(
            {c for r in results["experiments"].values() for c in r["conditions"] if c == cond or c.startswith(cond + ":")}
        )
        if ran:
            L.append(
                f"- `{cond}`"
                + (f" (as {', '.join(f'`{c}`' for c in ran if c != cond)})" if ran != [cond] else "")
                + f": {controllers.get(alg).summary}"
                + (f"; over {models_of.get(mode, mode)}." if mode else ".")
            )
    L += [
        "",
        f"Control runs from the grasp {plan.get('pre_roll_s', 0):g} s before the task motion starts (the pre-roll); the figures are "
        "of the trial from the motion's start. L_eval is the 2 s moving average; L_eval at phase is L_eval at one fixed phase of "
        "the motion cycle (the top of each hammer stroke, each broom and vacuum reversal), averaged over the cycles of the last "
        "30 s; slide is along the handle (negative: towards the head); tension is the summed muscle tension (the grip effort); "
        "prediction error is the model's RMS error T steps ahead on the trial's own states; "
        "'kept full run' counts trials in which the tool never left the hand; smoothness is mean |u[t+1] - u[t]|. "
        "The best figure of each column is in bold.",
        "",
    ]
    for name, res in results["experiments"].items():
        tool = ", ".join(f"{k} = {v:g}" for k, v in res["tool"].items())
        over = ", ".join(f"{k} = {v:g}" for k, v in res["tool_overrides"].items())
        L += [
            f"## {name}",
            "",
            f"Task `{res['task']['name']}`, {res['task']['seconds']:g} s per trial; tool: {tool}"
            + (f" (changed from the default: {over})" if over else "")
            + ".",
            "",
        ]
        models = ", ".join(
            f"{k} `{v.get('model_version', '-')}` (test L_origin {v['final_test_loss']:.4f})"
            if v.get("final_test_loss") is not None
            else f"{k}: {v.get('error', '-')}"
            for k, v in res["models"].items()
        )
        if models:
            L += [f"Models: {models}.", ""]
        L += condition_table(res) + [""]
        failed = [(c, r) for c, rows in res["conditions"].items() for r in rows if r["error"]]
        for c, r in failed:
            L.append(f"- failed: `{c}` seed {r['seed']}: {r['error']}")
        if failed:
            L.append("")
        if kept_only(res):
            L += [
                "Release times (s after the start; '-' kept the tool the whole run):",
                "",
                "| condition | "
                + " | ".join(f"trial {j + 1}" for j in range(len(next(iter(res["conditions"].values())))))
                + " |",
                "|---|" + "---|" * len(next(iter(res["conditions"].values()))),
            ]
            for c, rows in res["conditions"].items():
                cells = [
                    "failed" if r["error"] else "-" if r["released_at_s"] is None else f"{r['released_at_s']:.1f}" for r in rows
                ]
                L.append(f"| `{c}` | " + " | ".join(cells) + " |")
            L.append("")
            L += img(f"success_{name}.png", f"{name} success")
        L += (
            img(f"l_eval_{name}.png", f"{name} L_eval")
            + img(f"bars_{name}.png", f"{name} bars")
            + img(f"slide_{name}.png", f"{name} slide")
        )
        L += img(f"effort_{name}.png", f"{name} slide against effort")
    lr = results.get("long_run")
    if lr:
        L += [f"## A {lr['seconds']:g} s hammer run: online adaptation against the same model frozen", ""]
        if lr.get("error"):
            L += [f"Did not run: {lr['error']}", ""]
        else:
            L += [
                "`adaptive` and `adaptive-frozen` from the same seed over the same task model; the prediction error is the "
                "optimizer's live figure (what the model in use predicted T steps back against what came).",
                "",
                "| condition | model swaps | pred. error, first 60 s | pred. error, last 60 s | L_eval 60-120 s | L_eval last 60 s | slide mm |",
                "|---|---|---|---|---|---|---|",
            ]
            f4 = lambda v: "-" if v is None else f"{v:.4f}"  # noqa: E731
            f2 = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
            for cond, f in long_run_figures(lr).items():
                L.append(
                    f"| `{cond}` | {f['swaps']} | {f4(f['pred_error_first_60s'])} | {f4(f['pred_error_last_60s'])} | "
                    f"{f2(f['l_eval_60_120s'])} | {f2(f['l_eval_last_60s'])} | {f2(f['tool_slide_mm'])} |"
                )
            for cond, r in lr["conditions"].items():
                if r.get("error"):
                    L.append(f"- `{cond}` failed: {r['error']}")
            L += [""] + img("long_run_hammer.png", "long run")
    tr = results.get("training")
    if tr:
        L += [
            "## Training: test L_origin, Variable vs Constant Search data",
            "",
            f"Hammer, {tr['epochs']} epochs, {len(tr['curves']['variable'])} seed(s) (search and initialisation).",
            "",
            "| data | final test L_origin (mean ± sd) | seeds |",
            "|---|---|---|",
        ]
        for mode, v in tr["final_test_loss"].items():
            L.append(f"| {mode} | {_ms(v, '.4f')} | {v['n'] if v else 0} |")
        L += [""] + img("training.png", "training curves")
    if results["experiments"]:
        pairs = grip_pairs(results)
        rho = per_run_spearman(results)
        L += [
            "## Does L_eval track the real grip?",
            "",
            "The paper checks L_eval against the sound of the tool hitting; here the simulation's ground truth is at hand. "
            f"Rank correlation (Spearman) between L_eval at the end of a trial and the tool's |slide| then, over the "
            f"{len(pairs)} trials that kept the tool, within each tool (all conditions together):",
            "",
            "| tool | trials | rho |",
            "|---|---|---|",
        ]
        for name, r in rho.items():
            n = sum(1 for p in pairs if p[0] == name)
            L.append(f"| {name} | {n} | {'-' if r is None else f'{r:+.2f}'} |")
        L.append("")
        L += img("l_eval_vs_slide.png", "L_eval against slide")
    path.write_text("\n".join(L) + "\n")
    return path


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
README_BEGIN, README_END = "<!-- results:begin -->", "<!-- results:end -->"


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


def update_readme(path: str | Path, results: dict[str, Any]) -> bool:
    """Write the headline table between the README's markers; False when it has none."""
    p = Path(path)
    text = p.read_text() if p.exists() else ""
    if README_BEGIN not in text or README_END not in text:
        return False
    head, rest = text.split(README_BEGIN, 1)
    _, tail = rest.split(README_END, 1)
    p.write_text(head + README_BEGIN + "\n" + "\n".join(readme_table(results)) + "\n" + README_END + tail)
    return True

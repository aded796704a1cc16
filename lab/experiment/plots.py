"""The plots (matplotlib, PNG) of an experiment's results object: one set per tool, the long run,
the training curves and L_eval against the real slide.

Like the page (:mod:`.report`), they read only the JSON that
:func:`grasp_stabilizer.lab.experiment.run_experiment` returns.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from grasp_stabilizer.lab.experiment.figures import effort_key, kept_only, series_of
from grasp_stabilizer.lab.experiment.study import TRAINING_TASK
from grasp_stabilizer.lab.experiment.tables import MARKS, grip_pairs, per_run_spearman
from grasp_stabilizer.shared.contracts import controllers
from grasp_stabilizer.shared.model.evaluation import mark_key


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

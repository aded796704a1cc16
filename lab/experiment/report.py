"""The results page (Markdown) of an experiment's results object, and the README's headline table.

Everything here reads only the JSON that :func:`grasp_stabilizer.lab.experiment.run_experiment` returns, so
a page can be made again from a saved run without simulating anything. The page is written here,
one section at a time; its tables come from :mod:`.tables` and its plots from :mod:`.plots`
(:func:`write_plots`, re-exported here: the page and its plots are made together).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from grasp_stabilizer.lab.experiment.figures import kept_only
from grasp_stabilizer.lab.experiment.plots import write_plots
from grasp_stabilizer.lab.experiment.tables import (
    arm_forecast_table,
    claim_tables,
    condition_table,
    grip_pairs,
    grip_table,
    heldout_section,
    holding_table,
    long_run_table,
    readme_table,
    release_table,
    summary_table,
    t_min_table,
    training_table,
)
from grasp_stabilizer.services.sim_hand import tasks as sim_tasks
from grasp_stabilizer.shared.contracts import controllers

__all__ = ["README_BEGIN", "README_END", "update_readme", "write_plots", "write_results_md"]

#: results written before the simulated hands were plug-ins ran on the project's hand
_DEFAULT_HAND = "flexible"

#: what each search mode's model is, as the page's list of conditions says it
_MODELS_OF = {
    "variable": "a model trained on Variable Search data",
    "constant": "a model trained on Constant Search data",
    "task": "a model trained on Variable Search data mixed with search during the task motion",
    "plan": "a motion-aware model (the arm's plan as input) trained on Variable Search data mixed with search during the task motion in bouts",
    "plan-blind": "the motion-aware model's data, trained without the plan",
}

#: a plot's link on the page: (file name, alt text) -> the lines, none when the plot was not made
Images = Callable[[str, str], list[str]]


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
    img = _images(plots, path.parent)
    notes_path = _notes_beside(path, notes)
    L = _header(results, notes_path, json_path)
    L += _heldout_part(results, heldout, heldout_json)
    L += _frontier_part(results, img)
    L += _glance_part(results)
    L += claim_tables(results, "claims", always=True)
    if notes_path:
        L += [notes_path.read_text().rstrip(), ""]
    L += claim_tables(results, "goals")
    L += _conditions_part(results)
    for name, res in results["experiments"].items():
        L += _tool_part(name, res, img)
    L += _long_run_part(results.get("long_run"), img)
    L += _training_part(results.get("training"), img)
    L += _grip_part(results, img)
    path.write_text("\n".join(L) + "\n")
    return path


def _images(plots: list[Path], page_dir: Path) -> Images:
    """The page's links to its plots, by file name: relative to the page where the plot is under its folder."""
    rel = {
        p.name: Path(p).resolve().relative_to(page_dir.resolve())
        if Path(p).resolve().is_relative_to(page_dir.resolve())
        else Path(p)
        for p in plots
    }

    def img(name: str, alt: str) -> list[str]:
        return [f"![{alt}]({rel[name].as_posix()})", ""] if name in rel else []

    return img


def _notes_beside(path: Path, notes: str | Path | None) -> Path | None:
    """The hand-written discussion the page includes, where it exists: ``notes``, or by default the
    one beside the page (results.md's is results-notes.md, results-myohand.md's results-myohand-notes.md)."""
    notes_path = Path(notes) if notes is not None else path.with_name(f"{path.stem}-notes.md")
    return notes_path if notes_path.exists() else None


def _header(results: dict[str, Any], notes_path: Path | None, json_path: str | Path | None) -> list[str]:
    """The title, and what made the figures: the command, the machine, the date, the plan, the hand."""
    m = results["machine"]
    plan = results["plan"]
    hand = results.get("sim_hand") or {"name": _DEFAULT_HAND, "n_muscles": 4, "n_loadcells": 9}  # runs before hands
    on_hand = "" if hand["name"] == _DEFAULT_HAND else f" on {hand['name']}"
    return [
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


def _heldout_part(results: dict[str, Any], heldout: dict[str, Any] | None, heldout_json: str | Path | None) -> list[str]:
    """The held-out draws' summary: of this run (an ``experiment heldout``), or of the held-out
    run(s) ``heldout`` shown beside this one's figures, under a line naming each of those runs."""
    if results.get("heldout"):
        return heldout_section(results)
    if heldout is None or not heldout.get("heldout"):
        return []
    sec = heldout_section(heldout)
    runs = [_heldout_run(part) for part in heldout.get("parts") or [heldout]]
    head = "_From " + "; and ".join(runs) + f"; {heldout['plan']['trials']} trial(s) per condition"
    head += (f"; raw figures `{heldout_json}`" if heldout_json else "") + "._"
    return sec[:2] + [head, ""] + sec[2:]


def _heldout_run(part: dict[str, Any]) -> str:
    """One held-out run as the page names it: its command, machine, date and wall time."""
    pm = part["machine"]
    return (
        f"`{part.get('command') or 'grasp-stabilizer experiment heldout'}` ({pm['cpu']}, {pm['cores']} cores; "
        f"{pm['date']}; wall time {float(part['wall_s']) / 60:.1f} min"
        + ("; cut short: the draws it finished" if part.get("partial") else "")
        + ")"
    )


def _frontier_part(results: dict[str, Any], img: Images) -> list[str]:
    """Holding and effort, where a firm curve was measured: how holding is judged, T_min per tool,
    the claims placed there, then each tool's holding table and its plot against the curve."""
    ex = results["experiments"]
    if not any((r.get("frontier") or {}).get("points") for r in ex.values()):
        return []
    L = [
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
    L += t_min_table(ex)
    L.append("")
    L += claim_tables(results, "frontier")
    for name, res in ex.items():
        if (res.get("frontier") or {}).get("points"):
            L += (
                [f"### {name}: holding and effort", ""]
                + holding_table(res)
                + [""]
                + img(f"frontier_{name}.png", f"{name} holding against effort")
            )
    return L


def _glance_part(results: dict[str, Any]) -> list[str]:
    """The summary over every tool (none without a tool)."""
    if not results["experiments"]:
        return []
    return [
        "## At a glance",
        "",
        "Mean over the trials; L_eval at phase over the last 30 s; the best figure of each column in bold.",
        "",
        *summary_table(results),
        "",
    ]


def _conditions_part(results: dict[str, Any]) -> list[str]:
    """Every registered condition that ran (with its parameters), what it is and over which model;
    then what the figures of the tools' tables mean."""
    plan = results["plan"]
    L = ["## Conditions", ""]
    for cond, (alg, mode) in controllers.conditions().items():
        ran = sorted(
            {c for r in results["experiments"].values() for c in r["conditions"] if c == cond or c.startswith(cond + ":")}
        )
        if ran:
            L.append(
                f"- `{cond}`"
                + (f" (as {', '.join(f'`{c}`' for c in ran if c != cond)})" if ran != [cond] else "")
                + f": {controllers.get(alg).summary}"
                + (f"; over {_MODELS_OF.get(mode, mode)}." if mode else ".")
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
    return L


def _tool_part(name: str, res: dict[str, Any], img: Images) -> list[str]:
    """One tool: its task and tool, its models, its table of conditions, the failed trials, the
    release times (a tool whose holding is whether it was kept) and its plots."""
    tool = ", ".join(f"{k} = {v:g}" for k, v in res["tool"].items())
    over = ", ".join(f"{k} = {v:g}" for k, v in res["tool_overrides"].items())
    L = [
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
    arm = arm_forecast_table(res)
    if arm:
        work = sim_tasks.get(res["task"]["name"]).work_name
        L += [
            f"The arm and the grip forecast (work: {work}; the forecast judged per stroke over its horizon, docs/holding.md):",
            "",
            *arm,
            "",
        ]
    failed = [(c, r) for c, rows in res["conditions"].items() for r in rows if r["error"]]
    for c, r in failed:
        L.append(f"- failed: `{c}` seed {r['seed']}: {r['error']}")
    if failed:
        L.append("")
    if kept_only(res):
        L += ["Release times (s after the start; '-' kept the tool the whole run):", ""]
        L += release_table(res) + [""]
        L += img(f"success_{name}.png", f"{name} success")
    L += (
        img(f"l_eval_{name}.png", f"{name} L_eval")
        + img(f"bars_{name}.png", f"{name} bars")
        + img(f"slide_{name}.png", f"{name} slide")
    )
    L += img(f"effort_{name}.png", f"{name} slide against effort")
    return L


def _long_run_part(lr: dict[str, Any] | None, img: Images) -> list[str]:
    """The long hammer run, online adaptation against the same model frozen (or why it did not run)."""
    if not lr:
        return []
    L = [f"## A {lr['seconds']:g} s hammer run: online adaptation against the same model frozen", ""]
    if lr.get("error"):
        return L + [f"Did not run: {lr['error']}", ""]
    L += [
        "`adaptive` and `adaptive-frozen` from the same seed over the same task model; the prediction error is the "
        "optimizer's live figure (what the model in use predicted T steps back against what came).",
        "",
    ]
    L += long_run_table(lr)
    for cond, r in lr["conditions"].items():
        if r.get("error"):
            L.append(f"- `{cond}` failed: {r['error']}")
    return L + [""] + img("long_run_hammer.png", "long run")


def _training_part(tr: dict[str, Any] | None, img: Images) -> list[str]:
    """The training curves: test L_origin over Variable against Constant Search data."""
    if not tr:
        return []
    L = [
        "## Training: test L_origin, Variable vs Constant Search data",
        "",
        f"Hammer, {tr['epochs']} epochs, {len(tr['curves']['variable'])} seed(s) (search and initialisation).",
        "",
    ]
    return L + training_table(tr) + [""] + img("training.png", "training curves")


def _grip_part(results: dict[str, Any], img: Images) -> list[str]:
    """Does L_eval track the real grip: its rank correlation with the tool's slide, within each tool."""
    if not results["experiments"]:
        return []
    L = [
        "## Does L_eval track the real grip?",
        "",
        "The paper checks L_eval against the sound of the tool hitting; here the simulation's ground truth is at hand. "
        f"Rank correlation (Spearman) between L_eval at the end of a trial and the tool's |slide| then, over the "
        f"{len(grip_pairs(results))} trials that kept the tool, within each tool (all conditions together):",
        "",
    ]
    return L + grip_table(results) + [""] + img("l_eval_vs_slide.png", "L_eval against slide")


# --- the README's headline table -------------------------------------------------------------------
README_BEGIN, README_END = "<!-- results:begin -->", "<!-- results:end -->"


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

"""Lockstep against real time: the same tools, seeds, settings and models, side by side.

    python -m grasp_stabilizer.lab.studies.clocks LABEL=RUN.json [LABEL=RUN.json ...] --out docs/results-realtime.md
        [--json docs/results-realtime/clocks.json] [--reference LABEL] [--plans RUN.json] [--latency-only LABEL=RUN.json ...]
        [--heldout LABEL=HELDOUT.json[,HELDOUT.json ...] ...]

Each RUN is the JSON of an ``experiment`` run (``--clock lockstep`` or ``realtime``, the sensors at
their rate, the machine idle or loaded); the first (or ``--reference``) is the one the others are
read against. Per tool and condition the page gives how often it held and how far the tool went
(p95 slide and turn, mean over trials with its 95 % interval), the tension against T_min, and for
the runs on the wall clock how old the states and commands were, the share of held steps and the
reflex's latency (from a slip's onset to the first squeeze that answers it). A real-time figure
inside the reference's interval is marked; one outside it is named in the verdicts below the table.
``--heldout`` adds the held-out draws of ``experiment heldout`` runs (one label per clock, its
tasks' JSONs joined): per task how many draws each condition held and its median tension ratio
over them on each clock, and per draw the same rows as the tools'.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from grasp_stabilizer.lab.experiment.heldout import heldout_summary, merge_heldout
from grasp_stabilizer.lab.yardstick import ANSWER_WINDOW_S, bootstrap_mean_ci

HOLDING = ("slide_p95_mm", "turn_p95_deg")


def _ci(vals: list[float]) -> tuple[float, tuple[float, float] | None]:
    a = np.array([v for v in vals if v is not None], dtype=np.float64)
    return (float(np.mean(a)) if len(a) else float("nan")), (bootstrap_mean_ci(a) if len(a) > 1 else None)


def _fmt(m: float, ci: tuple[float, float] | None, f: str = ".2f") -> str:
    return f"{m:{f}}" + ("" if ci is None else f" [{ci[0]:{f}}, {ci[1]:{f}}]")


def _pooled(rows: list[dict[str, Any]], key: str, stat: str) -> float | None:
    vals = [r["timing"][key][stat] for r in rows if r.get("timing") and r["timing"][key][stat] is not None]
    return None if not vals else float(np.median(vals) if stat == "median" else np.max(vals))


def condition_figures(exp: dict[str, Any], cond: str) -> dict[str, Any]:
    """One condition's figures on one tool of one run."""
    rows = [r for r in exp["conditions"].get(cond, []) if r.get("error") is None]
    fr = exp.get("frontier") or {}
    out: dict[str, Any] = {"trials": len(exp["conditions"].get(cond, [])), "ok": len(rows)}
    sm = exp["summary"].get(cond, {})
    out["held"] = sm.get("trials_holding", sm.get("held_full"))
    out["verdict"] = sm.get("verdict")
    for k in HOLDING:
        out[k] = _ci([r[k] for r in rows])
    # tension against T_min (the reference's firm curve, with its interval): the page's own figure
    ratio = (fr.get("tension_ratio") or {}).get(cond)
    ci = (fr.get("tension_ratio_ci") or {}).get(cond)
    out["ratio"] = (float("nan"), None) if ratio is None else (ratio, None if ci is None else tuple(ci))
    timed = [r for r in rows if r.get("timing")]
    out["state_age_p95_ms"] = _pooled(timed, "state_age_ms", "p95")
    out["cmd_age_p95_ms"] = _pooled(timed, "cmd_age_ms", "p95")
    held = [r["timing"]["held_share"] for r in timed]
    out["held_share"] = float(np.mean(held)) if held else None
    out["held_steps"] = int(sum(len(r["timing"]["held_steps"]) for r in timed))
    lat = [x for r in rows if r.get("reflex") for x in r["reflex"]["latencies_ms"]]
    slips = sum(r["reflex"]["slips"] for r in rows if r.get("reflex"))
    rates = [r["reflex"]["squeezes_per_s"] for r in rows if r.get("reflex")]
    out["reflex"] = {
        "slips": slips,
        "answered": len(lat),
        "median_ms": float(np.median(lat)) if lat else None,
        "p95_ms": float(np.percentile(lat, 95)) if lat else None,
        "max_ms": float(np.max(lat)) if lat else None,
        "squeezes_per_s": float(np.mean(rates)) if rates else None,
    }
    loops = [r["reflex"]["loop_ms"] for r in rows if r.get("reflex") and r["reflex"].get("loop_ms")]
    out["reflex"]["loop_ms"] = (
        None
        if not loops
        else {
            "median": float(np.median([x["median"] for x in loops])),
            "p95": float(np.max([x["p95"] for x in loops])),
            "max": float(np.max([x["max"] for x in loops])),
        }
    )
    return out


def inside(ref: tuple[float, tuple[float, float] | None], val: tuple[float, Any]) -> bool | None:
    """Whether ``val``'s mean lies inside ``ref``'s interval (None: no interval)."""
    if ref[1] is None or not np.isfinite(val[0]):
        return None
    return bool(ref[1][0] - 1e-9 <= val[0] <= ref[1][1] + 1e-9)


def compare(runs: dict[str, dict[str, Any]], reference: str) -> dict[str, Any]:
    """Every tool and condition of the runs: the figures per run, and against the reference's intervals."""
    out: dict[str, Any] = {"runs": {}, "tools": {}}
    for label, res in runs.items():
        out["runs"][label] = {
            "command": res.get("command", ""),
            "clock": res.get("clock", "lockstep"),
            "sensor_rate_hz": res.get("sensor_rate_hz"),
            "machine": res.get("machine", {}),
            "hands": res.get("hands"),
            "seeds": res.get("seeds"),
            "wall_s": res.get("wall_s"),
        }
    ref = runs[reference]
    for tool, exp in ref["experiments"].items():
        conds = list(exp["conditions"])
        for res in runs.values():
            conds += [c for c in res["experiments"].get(tool, {}).get("conditions", {}) if c not in conds]
        per: dict[str, Any] = {}
        for cond in conds:
            figs = {
                lab: condition_figures(res["experiments"][tool], cond)
                for lab, res in runs.items()
                if cond in res["experiments"].get(tool, {}).get("conditions", {})
            }
            base = figs.get(reference)
            for lab, f in figs.items():
                if base is not None and lab != reference:
                    f["inside"] = {k: inside(base[k], f[k]) for k in (*HOLDING, "ratio")}
            per[cond] = figs
        out["tools"][tool] = per
    return out


TOOL_HEADER = [
    "| condition | run | held | slide p95 mm | turn p95 deg | tension / T_min | state age p95 ms (worst trial) | command age p95 ms (worst trial) | held steps (share) | reflex: slips answered, median / p95 / max ms |",
    "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
]


def _tool_rows(cmp: dict[str, Any], per: dict[str, Any], labels: list[str]) -> list[str]:
    """One tool's table rows: each condition on each run (a mark ``!``: outside the reference's interval)."""
    lines: list[str] = []
    for cond, figs in per.items():
        for lab in labels:
            f = figs.get(lab)
            if f is None:
                continue
            mark = lambda k: "" if f.get("inside", {}).get(k) in (None, True) else " !"  # noqa: E731
            rx = f["reflex"]
            walled = cmp["runs"][lab]["clock"] == "realtime"  # lockstep: the hand waits, no latency to measure
            rxs = (
                "-"
                if not rx["slips"] or not walled
                else f"{rx['answered']}/{rx['slips']}"
                + ("" if rx["median_ms"] is None else f", {rx['median_ms']:.0f} / {rx['p95_ms']:.0f} / {rx['max_ms']:.0f}")
            )
            ratio = "-" if not np.isfinite(f["ratio"][0]) else _fmt(*f["ratio"])
            age = lambda v: "-" if v is None else f"{v:.1f}"  # noqa: E731
            held = "-" if f["held_share"] is None or not walled else f"{f['held_steps']} ({100 * f['held_share']:.2f} %)"
            lines.append(
                f"| `{cond}` | {lab} | {f['held']}/{f['trials']} | {_fmt(*f['slide_p95_mm'])}{mark('slide_p95_mm')} "
                f"| {_fmt(*f['turn_p95_deg'], '.1f')}{mark('turn_p95_deg')} | {ratio}{mark('ratio')} "
                f"| {age(f['state_age_p95_ms'])} | {age(f['cmd_age_p95_ms'])} | {held} | {rxs} |"
            )
    return lines


def page(cmp: dict[str, Any], reference: str, latency_only: frozenset[str] = frozenset()) -> str:
    """The page: the runs, a table per tool (but for the runs in ``latency_only``, which appear in
    the reflex's latency table only), the reflex's latency, the figures outside the intervals."""
    labels = [lab for lab in cmp["runs"] if lab not in latency_only]
    lines = [
        "# Lockstep and real time",
        "",
        "Generated by `python -m grasp_stabilizer.lab.studies.clocks`; what it means and why: "
        "[results-realtime-notes.md](results-realtime-notes.md). The runs:",
        "",
        "| run | clock | sensors | hands | machine | wall | command |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for lab, r in cmp["runs"].items():
        m = r["machine"]
        lines.append(
            f"| {lab} | {r['clock']} | {r['sensor_rate_hz'] or '-'} Hz | {r['hands']} | {m.get('cpu', '?')}, {m.get('date', '?')} "
            f"| {(r['wall_s'] or 0) / 60:.1f} min | `{r['command']}` |"
        )
    seeds = cmp["runs"][reference].get("seeds") or {}
    lines += [
        "",
        f"Every run's trials are on the same {seeds.get('range', '?')} seeds {seeds.get('seeds', '')}; no setting was chosen on "
        "them (the baselines' settings and T_min come from the lockstep page's tuning seeds, `--settings-from`). "
        "Mean over trials [95 % interval]; a real-time mean outside the reference's interval is marked `!`.",
        "",
    ]
    for tool, per in cmp["tools"].items():
        lines += [
            f"## {tool}",
            "",
            *TOOL_HEADER,
        ]
        lines += _tool_rows(cmp, per, labels)
        lines.append("")
    lines += [
        "## The reflex's latency",
        "",
        "From each slip's onset (the tool sliding faster than 20 mm/s or turning faster than 60 deg/s, after 0.25 s "
        "below both) to the first reflex squeeze that went out within 0.5 s, on the wall clock, pooled over the "
        "trials (`lab/yardstick.py`). `anticipatory`'s reflex runs in the controller once per control step; "
        "`anticipatory-fastreflex`'s in hand-IO at every reading. *By chance*: the slips that squeezes going out at "
        "the same rate but blind to the slips would answer (1 - exp(-rate x 0.5 s) of them). *Loop*: from the reading a "
        "squeeze answers going out to the squeeze going out (its p95: the worst trial's); the sensing adds up to one "
        "sensor period before that reading.",
        "",
        "| tool | run | sensors | condition | slips | answered | by chance | median ms | p95 ms | max ms | squeezes / s | loop ms: median / p95 / max |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for tool, per in cmp["tools"].items():
        for cond, figs in per.items():
            for lab, f in figs.items():
                r = cmp["runs"][lab]
                rx = f["reflex"]
                if lab in latency_only and not rx.get("loop_ms"):
                    continue
                if r["clock"] != "realtime" or not (rx["squeezes_per_s"] or 0) > 0:
                    continue
                ms = lambda v: "-" if v is None else f"{v:.0f}"  # noqa: E731
                # squeezes that come at that rate regardless of the slips would "answer" this share of them
                chance = 1.0 - np.exp(-rx["squeezes_per_s"] * ANSWER_WINDOW_S)
                lp = rx.get("loop_ms")
                loop = "-" if not lp else f"{lp['median']:.1f} / {lp['p95']:.1f} / {lp['max']:.1f}"
                lines.append(
                    f"| {tool} | {lab} | {r['sensor_rate_hz'] or '-'} Hz | `{cond}` | {rx['slips']} | {rx['answered']} "
                    f"| {chance * rx['slips']:.1f} | {ms(rx['median_ms'])} | {ms(rx['p95_ms'])} | {ms(rx['max_ms'])} "
                    f"| {rx['squeezes_per_s']:.2f} | {loop} |"
                )
    lines.append("")
    out = list(lines)
    outside = [
        f"{tool} `{cond}` {lab}: {k}"
        for tool, per in cmp["tools"].items()
        for cond, figs in per.items()
        for lab, f in figs.items()
        for k, ok in f.get("inside", {}).items()
        if ok is False and lab not in latency_only
    ]
    out += ["## Outside the reference's interval", ""]
    out += [f"- {x}" for x in outside] or ["- none"]
    return "\n".join(out) + "\n"


def heldout_section(runs: dict[str, dict[str, Any]], reference: str) -> list[str]:
    """The held-out draws on each clock (``runs``: label to a merged ``experiment heldout`` result):
    per task, each condition's draws held and median tension ratio over them; per draw, the tools'
    rows; and the figures outside the reference's interval."""
    cmp = compare(runs, reference)
    labels = list(runs)
    ref = runs[reference]
    seeds = (ref.get("heldout") or {}).get("seeds") or {}
    lines = [
        "## The held-out draws",
        "",
        "Tools drawn on held-out seeds (docs/method.md), each with its firm curve and T_min from the held-out page's "
        f"lockstep run (`--settings-from`). Draw seeds {seeds.get('seeds', '?')}; trial seeds {(ref.get('seeds') or {}).get('seeds', '?')}.",
        "",
        "| run | clock | sensors | hands | machine | wall | command |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for lab, r in cmp["runs"].items():
        m = r["machine"]
        lines.append(
            f"| {lab} | {r['clock']} | {r['sensor_rate_hz'] or '-'} Hz | {r['hands']} | {m.get('cpu', '?')}, {m.get('date', '?')} "
            f"| {(r['wall_s'] or 0) / 60:.1f} min | `{r['command']}` |"
        )
    lines += [
        "",
        "### Over the draws",
        "",
        "A draw held: every trial kept the tool within the task's rule (the held-out page's verdict). Tension ratio: "
        "median [interquartile range] over the draws with a T_min.",
        "",
        "| task | condition | run | draws held | tension / T_min | state age p95 ms (worst trial) | held steps (share) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    tasks = list(dict.fromkeys(e["task"]["name"] for e in ref["experiments"].values()))
    for task in tasks:
        per_run = {
            lab: heldout_summary(
                {n: e for n, e in res["experiments"].items() if e["task"]["name"] == task},
                tuple(dict.fromkeys(c for e in res["experiments"].values() for c in e["summary"] if ":" not in c)),
            )
            for lab, res in runs.items()
        }
        conds = list(dict.fromkeys(c for sm in per_run.values() for c in sm))
        for cond in conds:
            for lab in labels:
                sm = per_run[lab].get(cond)
                if sm is None:
                    continue
                med, iqr = sm["tension_ratio_median"], sm["tension_ratio_iqr"]
                ratio = "-" if med is None else f"{med:.2f} [{iqr[0]:.2f}, {iqr[1]:.2f}]"
                figs = [
                    cmp["tools"][t][cond][lab]
                    for t, e in runs[lab]["experiments"].items()
                    if e["task"]["name"] == task and lab in cmp["tools"].get(t, {}).get(cond, {})
                ]
                walled = cmp["runs"][lab]["clock"] == "realtime"
                ages = [f["state_age_p95_ms"] for f in figs if f["state_age_p95_ms"] is not None]
                shares = [f["held_share"] for f in figs if f["held_share"] is not None]
                held = (
                    "-"
                    if not walled or not shares
                    else f"{sum(f['held_steps'] for f in figs)} ({100 * float(np.mean(shares)):.2f} %)"
                )
                lines.append(
                    f"| {task} | `{cond}` | {lab} | {sm['holds']}/{sm['draws']} | {ratio} "
                    f"| {'-' if not ages else f'{max(ages):.1f}'} | {held} |"
                )
    lines.append("")
    for tool, per in cmp["tools"].items():
        tp = ref["experiments"][tool].get("tool") or {}
        lines += [
            f"### {tool}",
            "",
            "Tool: " + ", ".join(f"{k} {v}" for k, v in tp.items()) + ".",
            "",
            *TOOL_HEADER,
            *_tool_rows(cmp, per, labels),
            "",
        ]
    outside = [
        f"{tool} `{cond}` {lab}: {k}"
        for tool, per in cmp["tools"].items()
        for cond, figs in per.items()
        for lab, f in figs.items()
        for k, ok in f.get("inside", {}).items()
        if ok is False
    ]
    n_figs = sum(len(f.get("inside", {})) for per in cmp["tools"].values() for figs in per.values() for f in figs.values())
    lines += ["### The held-out draws outside the reference's interval", "", f"{len(outside)} of {n_figs} figures.", ""]
    lines += [f"- {x}" for x in outside] or ["- none"]
    return lines


def plan_table(res: dict[str, Any], exact: str = "anticipatory") -> list[str]:
    """The plan errors of one run (conditions ``exact@plan:...`` beside ``exact``): per tool, how
    each held and at what tension, and whether its figures lie inside the exact plan's intervals."""
    lines = [
        "## The arm's plan as a real arm gives it",
        "",
        f"`{res.get('command', '')}` ({res.get('clock', 'lockstep')}; {res.get('machine', {}).get('cpu', '?')}, "
        f"{res.get('machine', {}).get('date', '?')}). The same motion under every condition; only what the arm announced differs "
        "(docs/experiments.md). `!`: outside the exact plan's interval.",
        "",
    ]
    for tool, exp in res["experiments"].items():
        base = condition_figures(exp, exact)
        lines += [
            f"### {tool}",
            "",
            "| condition | held | slide p95 mm | turn p95 deg | tension / T_min |",
            "| --- | --- | --- | --- | --- |",
        ]
        for cond in exp["conditions"]:
            f = condition_figures(exp, cond)
            mark = lambda k: "" if cond == exact or inside(base[k], f[k]) in (None, True) else " !"  # noqa: E731, B023
            ratio = "-" if not np.isfinite(f["ratio"][0]) else _fmt(*f["ratio"], ".3f")
            lines.append(
                f"| `{cond}` | {f['held']}/{f['trials']} | {_fmt(*f['slide_p95_mm'])}{mark('slide_p95_mm')} "
                f"| {_fmt(*f['turn_p95_deg'], '.1f')}{mark('turn_p95_deg')} | {ratio}{mark('ratio')} |"
            )
        lines.append("")
    return lines


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="LABEL=RUN.json")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--reference", help="The label the others are read against (default: the first).")
    ap.add_argument("--plans", type=Path, help="A run of plan errors (conditions anticipatory@plan:...): its table too.")
    ap.add_argument(
        "--latency-only", action="append", default=[], help="LABEL=RUN.json of a run shown in the reflex's latency table only."
    )
    ap.add_argument(
        "--heldout",
        action="append",
        default=[],
        help="LABEL=HELDOUT.json[,HELDOUT.json ...]: an `experiment heldout` run on one clock (its tasks' JSONs joined); "
        "the first label is the reference.",
    )
    a = ap.parse_args(argv)
    runs = {}
    for spec in a.runs:
        label, sep, path = spec.partition("=")
        if not sep:
            raise SystemExit(f"{spec!r}: give LABEL=RUN.json")
        runs[label] = json.loads(Path(path).read_text())
    extra = set()
    for spec in a.latency_only:
        label, sep, path = spec.partition("=")
        if not sep:
            raise SystemExit(f"{spec!r}: give LABEL=RUN.json")
        runs[label] = json.loads(Path(path).read_text())
        extra.add(label)
    reference = a.reference or next(iter(runs))
    cmp = compare(runs, reference)
    text = page(cmp, reference, frozenset(extra))
    if a.plans:
        text += "\n" + "\n".join(plan_table(json.loads(a.plans.read_text()))) + "\n"
    if a.heldout:
        ho = {}
        for spec in a.heldout:
            label, sep, paths = spec.partition("=")
            if not sep:
                raise SystemExit(f"{spec!r}: give LABEL=HELDOUT.json[,HELDOUT.json ...]")
            ho[label] = merge_heldout([json.loads(Path(x).read_text()) for x in paths.split(",")])
        text += "\n" + "\n".join(heldout_section(ho, next(iter(ho)))) + "\n"
    a.out.write_text(text)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(cmp, indent=1) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()

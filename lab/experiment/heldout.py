"""Held-out tools by construction (``experiment heldout``): tool variants drawn from ranges named
here, on seeds of their own (``lab/seeds.py``: the held-out range), that no setting was ever
chosen on. Each draw is a tool a user might bring: it gets its own firm curve and T_min, its own
models (a user trains once per tool), and every condition's trials on evaluation seeds.

The ranges, each uniform: mass x0.8-1.3, handle radius x0.85-1.15, pad friction x0.7-1.1, speed
0.85-1.15, tempo and amplitude jitter 0-0.2, and half the draws in bouts with work 6-12 s and
rest 4-10 s. A scale multiplies the task's default; a range is clipped to what the tool allows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class DrawRanges:
    """Where a held-out tool is drawn from: a scale of the task's default ``(lo, hi)``, or a value."""

    mass_scale: tuple[float, float] = (0.8, 1.3)
    handle_radius_scale: tuple[float, float] = (0.85, 1.15)
    grip_friction_scale: tuple[float, float] = (0.7, 1.1)
    speed: tuple[float, float] = (0.85, 1.15)
    tempo_jitter: tuple[float, float] = (0.0, 0.2)
    amplitude_jitter: tuple[float, float] = (0.0, 0.2)
    bouts_share: float = 0.5
    bout_work_s: tuple[float, float] = (6.0, 12.0)
    bout_rest_s: tuple[float, float] = (4.0, 10.0)

    def describe(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


RANGES = DrawRanges()


def draw_tool(task: str, seed: int, ranges: DrawRanges = RANGES) -> dict[str, float]:
    """The tool overrides of one held-out draw of ``task`` from ``seed`` (a held-out seed); the
    same seed always gives the same tool. Every value rounded to 4 digits (a readable JSON)."""
    from grasp_stabilizer.services.sim_hand.scene import tool_params

    base = tool_params(task)
    rng = np.random.default_rng([seed, sum(map(ord, task))])
    u = lambda r: float(rng.uniform(*r))  # noqa: E731
    out = {
        "mass_kg": base.mass_kg * u(ranges.mass_scale),
        "handle_radius_m": float(np.clip(base.handle_radius_m * u(ranges.handle_radius_scale), 0.0051, 0.03)),
        "grip_friction": base.grip_friction * u(ranges.grip_friction_scale),
        "speed": u(ranges.speed),
        "tempo_jitter": u(ranges.tempo_jitter),
        "amplitude_jitter": u(ranges.amplitude_jitter),
    }
    in_bouts = bool(rng.uniform() < ranges.bouts_share)
    work, rest = u(ranges.bout_work_s), u(ranges.bout_rest_s)  # drawn either way: a draw's other fields never shift
    if in_bouts:
        out.update(bout_work_s=work, bout_rest_s=rest)
    return {k: round(v, 4) for k, v in out.items()}


def heldout_summary(runs: dict[str, dict[str, Any]], conditions: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    """Per condition over the draws (each ``runs`` value an ``experiment`` tool result): the share
    of draws where it holds (its verdict ``holds``), the median and interquartile range of its
    tension_ratio over the draws that have a T_min, and, where no squeeze holds, how often it
    held anyway and its median p95 |slide| against the curve's best level there."""
    out: dict[str, dict[str, Any]] = {}
    for c in conditions:
        ran = {n: r for n, r in runs.items() if c in r["summary"]}
        if not ran:
            continue
        with_t = {n: r for n, r in ran.items() if (r.get("frontier") or {}).get("t_min_n") is not None}
        without = {n: r for n, r in ran.items() if n not in with_t}
        ratios = [r["frontier"]["tension_ratio"].get(c) for r in with_t.values()]
        ratios = [x for x in ratios if x is not None]
        # against T_min_shaped: over the draws where the fitted per-channel squeeze held
        shaped = [(r.get("frontier") or {}).get("tension_ratio_shaped", {}).get(c) for r in ran.values()]
        shaped = [x for x in shaped if x is not None]
        holds = [n for n, r in ran.items() if r["summary"][c]["holds"]]
        slides_none = [
            (r["summary"][c].get("slide_p95_mm") or {}).get("mean")
            for r in without.values()
            if (r["summary"][c].get("slide_p95_mm") or {}).get("mean") is not None
        ]
        best_curve = [
            min((p["slide_p95_mm"] for p in r["frontier"]["points"] if p.get("slide_p95_mm") is not None), default=None)
            for r in without.values()
        ]
        best_curve = [x for x in best_curve if x is not None]
        out[c] = {
            "draws": len(ran),
            "holds": len(holds),
            "holds_share": len(holds) / len(ran),
            "draws_with_t_min": len(with_t),
            "holds_with_t_min": sum(1 for n in holds if n in with_t),
            "tension_ratio_median": float(np.median(ratios)) if ratios else None,
            "tension_ratio_iqr": [float(np.quantile(ratios, 0.25)), float(np.quantile(ratios, 0.75))] if ratios else None,
            "draws_with_t_min_shaped": len(shaped),
            "tension_ratio_shaped_median": float(np.median(shaped)) if shaped else None,
            "tension_ratio_shaped_iqr": [float(np.quantile(shaped, 0.25)), float(np.quantile(shaped, 0.75))] if shaped else None,
            "draws_without_t_min": len(without),
            "holds_without_t_min": sum(1 for n in holds if n in without),
            "slide_p95_median_without_t_min": float(np.median(slides_none)) if slides_none else None,
            "curve_best_slide_p95_median_without_t_min": float(np.median(best_curve)) if best_curve else None,
        }
    return out


class HeldoutMergeError(ValueError):
    """Held-out runs that cannot be shown as one: other ranges, trials or hands, or a draw twice."""


def merge_heldout(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """One held-out result from the JSONs of several ``experiment heldout`` runs (for example one
    per task, ``--tasks hammer`` then ``--tasks broom``: the same seed draws the same tools), or
    from one run cut short (its checkpoint, ``partial``): the draws together and the summary over
    them worked out again. Each part's command, machine and wall time are kept in ``parts``."""
    from grasp_stabilizer.lab.seeds import describe

    if not parts:
        raise HeldoutMergeError("no held-out run to show")
    for p in parts:
        if (p.get("plan") or {}).get("experiment") != "heldout":
            raise HeldoutMergeError(f"{p.get('command') or 'a file'} is not the JSON of an `experiment heldout` run")
    first = parts[0]
    key = lambda p: (p["plan"]["trials"], p["plan"]["seed"], (p.get("sim_hand") or {}).get("name"))  # noqa: E731
    ranges = lambda p: (p.get("heldout") or {}).get("ranges", RANGES.describe())  # noqa: E731
    for p in parts[1:]:
        if key(p) != key(first) or ranges(p) != ranges(first):
            raise HeldoutMergeError(
                f"{p.get('command')}: its trials, seed, hand or ranges differ from {first.get('command')}'s: one summary needs one of each"
            )
    experiments: dict[str, Any] = {}
    for p in parts:
        twice = set(experiments) & set(p["experiments"])
        if twice:
            raise HeldoutMergeError(f"draw(s) {', '.join(sorted(twice))} in two runs")
        experiments.update(p["experiments"])
    conditions = tuple(dict.fromkeys(c for p in parts for c in p["plan"]["conditions"] if ":" not in c))
    seeds = sorted({s for p in parts for s in p["plan"].get("draw_seeds", [])})
    out = dict(first)
    out["experiments"] = experiments
    out["wall_s"] = sum(float(p.get("wall_s") or 0.0) for p in parts)
    out["command"] = "; ".join(str(p.get("command")) for p in parts)
    out["partial"] = any(p.get("partial") for p in parts)
    out["parts"] = [
        {"command": p.get("command"), "machine": p.get("machine"), "wall_s": p.get("wall_s"), "partial": bool(p.get("partial"))}
        for p in parts
    ]
    out["heldout"] = {
        "ranges": ranges(first),
        "seeds": describe("heldout", seeds),
        "summary": heldout_summary(experiments, conditions),
    }
    return out

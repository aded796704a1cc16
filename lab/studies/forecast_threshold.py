"""Where should the grip forecast warn? Its threshold on ``p_slip``, chosen on tuning seeds.

    python -m grasp_stabilizer.lab.studies.forecast_threshold RUN.json [RUN.json ...] [--json out.json]

Each RUN.json is an ``experiment ... --tuning`` run whose model-based conditions published the
grip forecast: every trial row carries, per stroke, the classifier's ``p_slip`` at the stroke's
start and whether the grip then held over the horizon (``forecast.per_stroke``,
lab/yardstick.forecast_hits). For each candidate threshold it prints the share of strokes called
right per tool, and chooses the one with the best mean over the tools (each tool counts once,
whatever its number of strokes; a tie goes to the threshold nearer 0.5). Rows on any seed that is
not a tuning seed are refused: the figures reported elsewhere never chose it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from grasp_stabilizer.lab import seeds

#: the thresholds tried
CANDIDATES = tuple(round(0.05 * k, 2) for k in range(2, 19))


def strokes(run: dict[str, Any]) -> dict[str, list[tuple[float, bool]]]:
    """Per tool of a run, every judged stroke's (p_slip, held) over its conditions' trials."""
    out: dict[str, list[tuple[float, bool]]] = {}
    for name, res in run["experiments"].items():
        over = res.get("tool_overrides") or {}
        tool = name + "".join(f" {k}={v:g}" for k, v in over.items())  # a variant run as its task: named by what it changed
        for rows in res["conditions"].values():
            for row in rows:
                if seeds.range_of(int(row["seed"])) != "tuning":
                    raise SystemExit(f"{tool}: a row on seed {row['seed']}, not a tuning seed: no setting is chosen on it")
                fc = row.get("forecast") or {}
                for p, held in fc.get("per_stroke") or []:
                    if p is not None:
                        out.setdefault(tool, []).append((float(p), bool(held)))
    return out


def choose(per_tool: dict[str, list[tuple[float, bool]]]) -> dict[str, Any]:
    """The hit rate of every candidate threshold per tool, and the chosen one."""
    table: dict[str, dict[str, float]] = {}
    for th in CANDIDATES:
        table[f"{th:g}"] = {tool: float(np.mean([(p < th) == held for p, held in st])) for tool, st in per_tool.items() if st}
    mean = {k: float(np.mean(list(v.values()))) for k, v in table.items() if v}
    best = max(mean, key=lambda k: (round(mean[k], 6), -abs(float(k) - 0.5)))
    base = {tool: float(np.mean([h for _, h in st])) for tool, st in per_tool.items() if st}
    return {
        "hit_rate": table,
        "mean": mean,
        "chosen": float(best),
        "held": base,
        "strokes": {t: len(s) for t, s in per_tool.items()},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    per_tool: dict[str, list[tuple[float, bool]]] = {}
    for f in a.runs:
        for tool, st in strokes(json.loads(f.read_text())).items():
            per_tool.setdefault(tool, []).extend(st)
    if not per_tool:
        raise SystemExit("no stroke carries a p_slip: run a model-based condition with a model that has a classifier")
    res = choose(per_tool)
    tools = sorted(per_tool)
    print("threshold  " + "  ".join(f"{t:>22s}" for t in tools) + "      mean")
    for k, row in res["hit_rate"].items():
        mark = "  <- chosen" if float(k) == res["chosen"] else ""
        print(f"{k:>9s}  " + "  ".join(f"{row.get(t, float('nan')):22.3f}" for t in tools) + f"  {res['mean'][k]:8.3f}{mark}")
    print("held      " + "  ".join(f"{res['held'][t]:22.3f}" for t in tools) + "   (the share of strokes that held)")
    print("strokes   " + "  ".join(f"{res['strokes'][t]:22d}" for t in tools))
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()

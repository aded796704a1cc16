"""Merge the figures of single-tool experiments into a saved ``experiment all`` JSON.

    python -m grasp_stabilizer.lab.studies.merge_results BASE.json PART.json [PART.json ...] --out MERGED.json [--name TOOL=NAME ...]

Each part is the JSON of one ``grasp-stabilizer experiment TASK ...`` run. Its conditions replace
the same conditions of the same tool in the base (a tool the base lacks is added whole), with
the settings its baselines were fitted to on tuning seeds; each tool's firm curve,
``tension_ratio`` and T_min_shaped are worked out again from the merged summary, and the
part's command and wall time are recorded in ``merged_commands`` / ``merged_from``, which the
results page prints. Use it to re-run some conditions after a change that touches only them
(the other conditions' figures then still come from the same code and seeds); the page says so.
A part goes to the base's tool of the same task and tool, else to the variant of ``all`` its tool
overrides are (``broom --tempo-jitter 0.2 --amplitude-jitter 0.2``: ``broom-irregular``); ``--name
PART_TOOL=BASE_TOOL`` names it outright.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from grasp_stabilizer.lab.experiment import VARIANTS, frontier_of
from grasp_stabilizer.lab.experiment.fitting import shaped_t_min
from grasp_stabilizer.services.sim_hand import tasks

PER_CONDITION = ("conditions", "summary", "series")


def merge(base: dict, part: dict, name: str | None = None) -> str:  # type: ignore[type-arg]
    """Merge ``part``'s single tool into ``base`` in place; returns the tool's name in the base."""
    hand = lambda r: r.get("sim_hand", {"name": "flexible"})  # noqa: E731 - runs before the hand plug-ins: the project's
    if hand(part) != hand(base):
        raise SystemExit(f"the part ran on another hand ({hand(part)}) than the base ({hand(base)}): one page per hand")
    (pname, exp), *more = part["experiments"].items()
    if more:
        raise SystemExit(f"a part holds one tool; this one holds {len(more) + 1}")
    if name is None:  # the base's tool with the same task and tool, else the variant of `all` it is
        over = exp.get("tool_overrides", {})
        same = [
            n
            for n, e in base["experiments"].items()
            if e["task"] == exp["task"] and e["tool"] == exp["tool"] and e.get("tool_overrides", {}) == over
        ]
        variant = [n for n, (t, o) in VARIANTS.items() if t == exp["task"]["name"] and o == over]
        name = same[0] if same else (variant[0] if variant else pname)
    into = base["experiments"].get(name)
    if into is None:
        base["experiments"][name] = exp
        into = exp
    else:
        if (into["task"], into["tool"], into.get("tool_overrides", {})) != (
            exp["task"],
            exp["tool"],
            exp.get("tool_overrides", {}),
        ):
            raise SystemExit(f"{name}: the part's task or tool differs from the base's ({exp['task']} {exp['tool']})")
        for key in PER_CONDITION:
            into.setdefault(key, {}).update(exp.get(key, {}))
        into.setdefault("models", {}).update(exp.get("models", {}))
    into["frontier"] = frontier_of(into["summary"], tasks.get(into["task"]["name"]).holding)
    into["frontier"].update(shaped_t_min(into["summary"], into["frontier"]))
    # the part's baselines' settings, fitted on tuning seeds, replace the base's for its conditions
    fit = (exp.get("tuning") or {}).get("fitted") or {}
    if into is not exp and fit:
        tun = into.setdefault("tuning", {})
        tun.setdefault("fitted", {}).update({c: v for c, v in fit.items() if c in exp["conditions"]})
        for key in ("scheduled_search", "firm_shaped_search"):
            if key in exp["tuning"]:
                tun[key] = exp["tuning"][key]
    base.setdefault("merged_from", {})[f"{name} ({', '.join(exp['conditions'])})"] = part.get("wall_s")
    base.setdefault("merged_commands", []).append(part.get("command", "?"))
    return name


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("base", type=Path)
    ap.add_argument("parts", type=Path, nargs="+")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--name", action="append", default=[], help="PART_TOOL=BASE_TOOL")
    a = ap.parse_args()
    names = dict(kv.split("=", 1) for kv in a.name)
    base = json.loads(a.base.read_text())
    for p in a.parts:
        part = json.loads(p.read_text())
        pname = next(iter(part["experiments"]))
        print(f"{p}: {merge(base, part, names.get(pname))}")
    a.out.write_text(json.dumps(base, indent=1))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()

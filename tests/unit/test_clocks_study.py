"""The lockstep-against-real-time study (lab/studies/clocks.py): what it marks outside the
reference's intervals, and its held-out section's counts over the draws."""

from __future__ import annotations

import copy
from typing import Any

from grasp_stabilizer.lab.studies import clocks


def _row(seed: int, slide: float, held: list[int] | None = None) -> dict[str, Any]:
    timed = held is not None
    return {
        "seed": seed,
        "error": None,
        "slide_p95_mm": slide,
        "turn_p95_deg": 7.0 + 0.1 * seed,
        "timing": None
        if not timed
        else {
            "state_age_ms": {"median": 2.0, "p95": 3.0 + seed, "max": 6.0},
            "cmd_age_ms": {"median": 1.0, "p95": 2.0, "max": 3.0},
            "held_steps": held,
            "held_share": len(held) / 300,
        },
        "reflex": None,
    }


def _draw(slides: list[float], holds: bool, ratio: float, held: list[list[int]] | None = None) -> dict[str, Any]:
    rows = [_row(i, s, None if held is None else held[i]) for i, s in enumerate(slides)]
    return {
        "task": {"name": "hammer", "seconds": 60.0, "rate_hz": 5.0},
        "tool": {"mass_kg": 0.4},
        "conditions": {"anticipatory": rows},
        "summary": {
            "anticipatory": {"holds": holds, "held_full": len(rows) if holds else 0, "trials_holding": len(rows) if holds else 0}
        },
        "frontier": {
            "t_min_n": 180.0,
            "tension_ratio": {"anticipatory": ratio},
            "tension_ratio_ci": {"anticipatory": [ratio - 0.01, ratio + 0.01]},
        },
    }


def _run(clock: str, draws: dict[str, dict[str, Any]]) -> dict[str, Any]:
    return {
        "command": f"experiment heldout --clock {clock}",
        "clock": clock,
        "sensor_rate_hz": 5.0,
        "machine": {"cpu": "test", "date": "today"},
        "hands": 2,
        "seeds": {"range": "evaluation", "seeds": [50000, 50001, 50002]},
        "heldout": {"seeds": {"seeds": [90000, 90001]}},
        "wall_s": 60.0,
        "experiments": draws,
    }


def test_a_figure_outside_the_reference_interval_is_named_and_one_inside_is_not() -> None:
    ref = _run("lockstep", {"hammer-draw0": _draw([0.20, 0.21, 0.22], True, 0.92)})
    same = copy.deepcopy(ref)
    same["clock"] = "realtime"
    moved = copy.deepcopy(same)
    for r in moved["experiments"]["hammer-draw0"]["conditions"]["anticipatory"]:
        r["slide_p95_mm"] += 0.5  # far past an interval 0.02 wide
    cmp = clocks.compare({"lockstep": ref, "same": same, "moved": moved}, "lockstep")
    figs = cmp["tools"]["hammer-draw0"]["anticipatory"]
    assert figs["same"]["inside"] == {"slide_p95_mm": True, "turn_p95_deg": True, "ratio": True}
    assert figs["moved"]["inside"]["slide_p95_mm"] is False
    assert figs["moved"]["inside"]["turn_p95_deg"] is True
    text = clocks.page(cmp, "lockstep")
    assert "- hammer-draw0 `anticipatory` moved: slide_p95_mm" in text
    assert "same: slide_p95_mm" not in text


def test_the_heldout_section_counts_draws_held_and_held_steps_per_clock() -> None:
    lock = _run(
        "lockstep",
        {"hammer-draw0": _draw([0.2, 0.2, 0.2], True, 0.90), "hammer-draw1": _draw([3.0, 3.1, 3.2], False, 1.10)},
    )
    rt = _run(
        "realtime",
        {
            "hammer-draw0": _draw([0.2, 0.2, 0.2], True, 0.91, held=[[], [12], []]),
            "hammer-draw1": _draw([0.3, 0.3, 0.3], True, 1.00, held=[[], [], [40, 41]]),
        },
    )
    lines = clocks.heldout_section({"lockstep": lock, "real time": rt}, "lockstep")
    text = "\n".join(lines)
    assert "| hammer | `anticipatory` | lockstep | 1/2 | 1.00 [0.95, 1.05] | - | - |" in text
    # real time: both draws held; its three held steps over the two draws, the mean share over the trials
    share = 100 * (1 + 2) / 300 / 6
    assert f"| hammer | `anticipatory` | real time | 2/2 | 0.96 [0.93, 0.98] | 5.0 | 3 ({share:.2f} %) |" in text
    assert "- hammer-draw1 `anticipatory` real time: slide_p95_mm" in text
    assert "- hammer-draw0 `anticipatory` real time: slide_p95_mm" not in text
    assert any(x.startswith("### hammer-draw1") for x in lines)
    # two draws x three figures, each with an interval: draw 1's slide and its ratio moved out
    assert "2 of 6 figures." in lines

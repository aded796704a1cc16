"""The chaos run's fault schedule: what may be struck, how, and when, drawn from a seed.

Pure: no Docker, no bus (``devtools.chaos`` runs it; ``tests/unit/test_chaos.py`` checks it).
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field

#: The liveliness token each service declares (the viewer has none).
TOKENS = ("hand_io", "sim_hand", "search_collector", "trainer", "optimizer", "monitor_relay")
#: Every container the schedule may strike (with the viewer profile on).
TARGETS = ("router", "hand_io", "sim_hand", "search_collector", "trainer", "optimizer", "viewer", "monitor_relay")
#: The compute side: what a partition cuts off (it dials the router over TLS).
COMPUTE = ("search_collector", "trainer", "optimizer")
#: Each kind of fault and how often it is drawn.
KINDS = {"kill": 0.3, "restart": 0.15, "pause": 0.2, "partition": 0.2, "fill": 0.15}
#: The control rate of each phase of the run: the shipped rate, then 20 Hz set by config.
RATES_HZ = (5.0, 20.0)


@dataclass
class Fault:
    """One strike of the schedule: when (s from the start of the faults), what, at whom, how long."""

    at_s: float
    kind: str
    targets: list[str]
    hold_s: float = 0.0
    # filled in when it runs
    wall_start: float = 0.0
    wall_end: float = 0.0
    phase_hz: float = 0.0
    job: str = ""  # what the operator was doing: collect, train, stabilize
    error: str = ""
    recovery: dict[str, float] = field(default_factory=dict)
    started_at: dict[str, str] = field(default_factory=dict)


def schedule(seed: int, seconds: float) -> list[Fault]:
    """The faults of a run of ``seconds`` from ``seed``: the same seed, the same schedule."""
    rng = random.Random(seed)
    out: list[Fault] = []
    t = rng.uniform(20, 60)
    kinds, weights = list(KINDS), list(KINDS.values())
    while t < seconds - 20:
        n = 2 if rng.random() < 0.25 else 1  # sometimes two at once
        used: set[str] = set()
        for _ in range(n):
            kind = rng.choices(kinds, weights)[0]
            if kind == "partition":
                pool = [c for c in COMPUTE if c not in used]
                who = rng.sample(pool, rng.randint(1, len(pool))) if pool else []
                hold = rng.uniform(5, 20)
            elif kind == "fill":
                who, hold = ["grasp-data"], rng.uniform(10, 30)
            else:
                pool = [c for c in TARGETS if c not in used]
                who = [rng.choice(pool)]
                hold = rng.uniform(2, 8) if kind == "pause" else 0.0
            if not who or (kind == "fill" and "grasp-data" in used):
                continue
            used.update(who)
            out.append(Fault(round(t, 2), kind, who, round(hold, 2)))
        t += rng.uniform(20, 60)
    return out

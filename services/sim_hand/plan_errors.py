"""The arm's plan as a real arm's controller gives it (a tool's ``plan_*`` fields; off by default).

In simulation the plan on ``arm/plan`` is exactly what the arm will do. A real arm's controller
announces a plan and then tracks it with error, late, and replans. These options make the
simulated announcement differ from the motion the way that happens - the motion itself (and every
other seeded draw of the trial) stays as it is, so a trial with plan errors runs the very motion of
the trial without them and only what the controller is told differs:

* **timing and amplitude** (``plan_time_error_ms``, ``plan_amp_error``): each stroke is executed
  off its announcement by a timing error and an amplitude error drawn uniformly in +- the bound,
  one pair per stroke of the nominal cycle: the announcement at ``t`` shows the motion at
  ``t + e_t``, scaled by ``1 / (1 + e_a)`` (the executed stroke is ``1 + e_a`` times the announced);
* **unannounced bouts** (``plan_unannounced``): the plan goes on as the arm moves now - a bout that
  starts or stops is not announced before it does;
* **late** (``plan_late_ms``, in :class:`LatePlans`): each plan reaches the hand up to this late
  (uniform per plan); at each step the hand passes on the newest plan that has arrived, shifted to
  the step (what the controller's dead reckoning would make of it, and deterministic in lockstep);
* **none** (``plan_none``): no plan at all (the sim node publishes none).

Every draw comes from the plan errors' own seeded stream.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

#: strokes whose errors are drawn ahead at a time (the stream is consumed in order: deterministic)
_BLOCK = 256


@dataclass
class PlanErrors:
    """The timing and amplitude errors of the announced strokes, and whether bouts are announced."""

    time_error_s: float
    amp_error: float
    unannounced: bool
    rng: np.random.Generator
    stroke_s: Callable[[], float]
    t0_s: float | None = None  # the task's start (strokes count from it)
    _e_t: list[float] = field(default_factory=list)
    _e_a: list[float] = field(default_factory=list)

    @classmethod
    def of(cls, tool: Any, rng: np.random.Generator, stroke_s: Callable[[], float]) -> "PlanErrors | None":
        """The plan errors ``tool`` asks for, or None (the exact plan)."""
        if not (tool.plan_time_error_ms > 0 or tool.plan_amp_error > 0 or tool.plan_unannounced):
            return None
        return cls(tool.plan_time_error_ms / 1e3, tool.plan_amp_error, bool(tool.plan_unannounced), rng, stroke_s)

    def _draw(self, upto: int) -> None:
        while len(self._e_t) <= upto:
            self._e_t += list(self.rng.uniform(-1, 1, _BLOCK) * self.time_error_s)
            self._e_a += list(self.rng.uniform(-1, 1, _BLOCK) * self.amp_error)

    def announced(
        self, times: NDArray[np.float64], now_s: float, task_start_s: float | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64] | None, float | None]:
        """For the plan's sample ``times``: the instants of the motion the announcement shows there,
        its amplitude scale, and the instant whose bout envelope it shows throughout (None: each
        instant's own)."""
        t0 = self.t0_s if task_start_s is None else task_start_s
        base = float(times[0]) if t0 is None else t0
        idx = np.maximum(0, np.floor((times - base) / self.stroke_s()).astype(int))
        self._draw(int(idx.max()) if len(idx) else 0)
        e_t = np.asarray(self._e_t)[idx]
        e_a = np.asarray(self._e_a)[idx]
        scale = None if self.amp_error <= 0 else 1.0 / (1.0 + e_a)
        return times + e_t, scale, (now_s if self.unannounced else None)


class LatePlans:
    """Plans that reach the hand late: each made at a step arrives ``U(0, late_s)`` later; at each
    step the newest that has arrived is passed on, shifted to the step (its first rows dropped, its
    last repeated): the dead reckoning a controller does on a late plan."""

    def __init__(self, late_s: float, period_s: float, rng: np.random.Generator):
        self.late_s, self.period_s, self.rng = late_s, period_s, rng
        self._made: deque[tuple[int, float, NDArray[np.float64]]] = deque()  # (step, arrives at s, rows)

    def pass_on(self, step: int, rows: NDArray[np.float64]) -> NDArray[np.float64]:
        """The rows to publish at ``step``, whose fresh plan is ``rows`` (its delay drawn now)."""
        now = step * self.period_s
        self._made.append((step, now + float(self.rng.uniform(0.0, self.late_s)), rows))
        arrived = [m for m in self._made if m[1] <= now + 1e-12]
        if not arrived:
            return np.zeros_like(rows)  # nothing has arrived yet: a plan of no motion
        j, _, old = arrived[-1]
        while self._made and self._made[0][0] < j:  # older ones can never be the newest again
            self._made.popleft()
        shift = step - j
        idx = np.minimum(np.arange(shift, shift + len(rows)), len(old) - 1)
        return old[idx]

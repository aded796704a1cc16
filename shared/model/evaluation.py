"""How a trial is measured, once for everyone: the marks, the trial length in steps, the figure
names, ``s_keep``, the summary of a trial, and the one-step-delay loop of an in-process trial.

The JSON the experiments and the demo write keeps its names (``l_eval_ma_0s``, ...): they are
made here, by :func:`mark_key`, from :data:`EVAL_MARKS_S`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

import numpy as np
from numpy.typing import NDArray

from grasp_stabilizer.shared.model.losses import l_eval_ma_at

#: The paper reports the 2 s moving average of L_eval 0, 30 and 60 s into a trial.
EVAL_MARKS_S: tuple[float, ...] = (0.0, 30.0, 60.0)
#: How long s_keep is averaged over after the grasp (choice: one reading would carry its noise into every L_eval).
KEEP_S = 1.0


def trial_steps(seconds: float, rate_hz: float) -> int:
    """The states a trial of ``seconds`` sees: both ends included (0 s and ``seconds``)."""
    return round(seconds * rate_hz) + 1


def keep_steps(keep_s: float, rate_hz: float) -> int:
    """Readings averaged into ``s_keep`` over ``keep_s``."""
    return max(1, round(keep_s * rate_hz))


def mark_key(seconds: float) -> str:
    """The figure's name at a mark: ``l_eval_ma_30s``."""
    return f"l_eval_ma_{int(seconds)}s"


def marks_within(seconds: float) -> tuple[float, ...]:
    """The marks a trial of ``seconds`` reaches."""
    return tuple(m for m in EVAL_MARKS_S if m <= seconds + 1e-9)


def l_eval_marks(l_eval: Any, seconds: float, rate_hz: float) -> dict[str, float | None]:
    """Every mark's figure (None for a mark past the trial's end)."""
    return {mark_key(m): (l_eval_ma_at(l_eval, m, rate_hz) if m <= seconds + 1e-9 else None) for m in EVAL_MARKS_S}


#: ``l_eval_phase`` averages over the motion cycles of a trial's last this many seconds.
PHASE_WINDOW_S = 30.0


def l_eval_phase(l_eval: Any, phase_rad: Any, mark_rad: float, rate_hz: float, window_s: float = PHASE_WINDOW_S) -> float | None:
    """L_eval at one fixed phase of the task's motion, averaged over the complete cycles of the
    last ``window_s``: the grip compared at the same moment of every stroke, so that the loading
    within a stroke does not count as a change of grip. In each cycle (the phase wraps from 2 pi
    to 0 between cycles) the reading nearest to ``mark_rad`` is taken. None without a complete cycle.
    """
    le = np.asarray(l_eval, dtype=np.float64)
    ph = np.array([np.nan if p is None else p for p in phase_rad], dtype=np.float64)
    n = len(le)
    if len(ph) != n:
        raise ValueError(f"l_eval has {n} steps, phase {len(ph)}")
    valid = np.isfinite(ph)
    wraps = [k for k in range(1, n) if valid[k] and valid[k - 1] and ph[k] < ph[k - 1]]
    start = n - round(window_s * rate_hz)
    picks = []
    for a, b in zip(wraps[:-1], wraps[1:]):  # complete cycles only: from one wrap to the next
        if a < start:
            continue
        d = np.abs(np.angle(np.exp(1j * (ph[a:b] - mark_rad))))
        picks.append(le[a + int(np.argmin(d))])
    return float(np.mean(picks)) if picks else None


def tension_figures_n(tension_n: Any) -> tuple[float | None, float | None]:
    """(mean, peak) of the summed muscle tension per step, N: the grip effort of a trial."""
    t = np.asarray(tension_n, dtype=np.float64)
    return (float(t.mean()), float(t.max())) if t.size else (None, None)


def s_keep_of(contact_states: Any) -> NDArray[np.float64]:
    """``s_keep``: the mean of the contact states captured after the grasp."""
    return np.mean(np.asarray(contact_states, dtype=np.float64), axis=0)


@dataclass
class TrialSummary:
    """A trial's figures, as the tables and the JSON name them."""

    l_eval: dict[str, float | None]  # mark_key -> 2 s average of L_eval
    tool_slide_mm: float | None = None
    tool_rot_deg: float | None = None
    released_at_s: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def of(cls, l_eval: Any, seconds: float, rate_hz: float, **kw: Any) -> "TrialSummary":
        return cls(l_eval_marks(l_eval, seconds, rate_hz), **kw)

    def row(self, seconds: float | None = None) -> dict[str, Any]:
        """The flat row; with ``seconds``, only the marks that trial reaches."""
        marks = {k: v for k, v in self.l_eval.items() if seconds is None or k in {mark_key(m) for m in marks_within(seconds)}}
        return {
            **marks,
            "tool_slide_mm": self.tool_slide_mm,
            "tool_rot_deg": self.tool_rot_deg,
            "released_at_s": self.released_at_s,
            **self.extra,
        }


def one_step_delay(
    read: Callable[[], Any],
    write: Callable[[NDArray[np.float64]], None],
    steps: int,
    choose: Callable[[Any, NDArray[np.float64]], NDArray[np.float64]],
    u0: NDArray[np.float64],
) -> Iterator[tuple[Any, NDArray[np.float64]]]:
    """The paper's loop, in one place: at step t the hand reports a reading; the command ``u_t``
    in effect was chosen at t-1; ``choose(reading, u_t)`` picks ``u_{t+1}`` while ``u_t`` is
    applied from t to t+1. Yields ``(reading_t, u_t)``."""
    u_cur = np.asarray(u0, dtype=np.float64)
    for _ in range(steps):
        raw = read()
        u_next = choose(raw, u_cur)
        yield raw, u_cur
        write(u_cur)
        u_cur = u_next


# --- holding, effort and the firm curve (docs/method.md) -------------------------------------------
#: The one rule of holding, unless a task declares its own (with the reason, in its task file):
#: p95 |slide| <= 1 mm and p95 |turn| <= 15 deg over the task, and the tool kept in every trial.
HOLD_SLIDE_MM = 1.0
HOLD_TURN_DEG = 15.0


@dataclass(frozen=True)
class HoldingRule:
    """When a condition holds the tool: every trial kept, and (where set) the p95 of |slide| and
    of |turn| over the task within bounds (docs/method.md, "The yardstick": the experiment reads
    them from their intervals). A task may declare its own (``why`` says why)."""

    slide_mm: float | None = HOLD_SLIDE_MM
    turn_deg: float | None = HOLD_TURN_DEG
    why: str = ""

    def holds(self, kept: int, trials: int, slide_abs_mm: float | None, turn_deg: float | None) -> bool:
        """On point figures (no interval): every trial kept and the figures within the bounds."""
        if trials == 0 or kept < trials:
            return False
        if self.slide_mm is not None and (slide_abs_mm is None or slide_abs_mm > self.slide_mm):
            return False
        return not (self.turn_deg is not None and (turn_deg is None or turn_deg > self.turn_deg))

    def describe(self) -> str:
        parts = [f"p95 |slide| <= {self.slide_mm:g} mm"] if self.slide_mm is not None else []
        parts += [f"p95 |turn| <= {self.turn_deg:g} deg"] if self.turn_deg is not None else []
        return ", ".join(parts + ["kept in every trial"]) + (f" ({self.why})" if self.why else "")


def spread(values: Any) -> dict[str, float | None]:
    """Median, 95th percentile and max of ``values`` (None entries left out; all None when empty):
    how the pages report a latency or an age."""
    a = np.array([x for x in values if x is not None], dtype=np.float64)
    if not len(a):
        return {"median": None, "p95": None, "max": None}
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "max": float(np.max(a))}


def effort_figures_n(tension_n: Any) -> tuple[float | None, float | None]:
    """(mean, RMS) of the summed muscle tension per step, N: the effort, over all the time a
    controller was in charge (the pre-roll included). RMS weighs peaks as motor heating does."""
    t = np.asarray(tension_n, dtype=np.float64)
    return (float(t.mean()), float(np.sqrt(np.mean(t * t)))) if t.size else (None, None)

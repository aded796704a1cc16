"""How a result is judged (docs/method.md, "The yardstick"): a tool's excursion over the task, the
least holding tension of a firm curve, how the grip follows the load within a stroke, and the
intervals every verdict is read from. Pure numpy: the experiment harness, the studies and the
tests use the same functions.

Why each is what it is:

* **Excursion, not the end pose.** A tool that swings 30 deg mid-task and comes back has not been
  held. :func:`excursion` gives the p95 and max of |x| over the task and the seconds outside a
  bound; the holding rule is on the p95 (robust to one sample's chatter at an impact).
* **T_min interpolated.** The firm curve is sampled every 0.5 mm (~10 N); the least holding tension
  is where the curve crosses the rule, linear between the two levels that bracket it
  (:func:`interpolated_t_min`), so a ratio does not move with where a level happens to fall.
* **Coupling within the stroke.** :func:`stroke_coupling` removes each series' mean over one
  stroke, searches the lead within half a stroke (beyond that a lead is a lag of the next
  stroke), and says "no coupling" for a grip that does not move with the load: a constant
  squeeze cannot pass it.
* **Intervals.** :func:`bootstrap_mean_ci` (the expanded percentile bootstrap of a mean, as wide
  as Student's t for few trials; seeded: the page is reproducible) and :func:`wilson_ci` (a share
  of trials). A verdict is "holds" or "fails" only
  where the interval is on one side of the bound (:func:`verdict`); otherwise "not shown".
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from grasp_stabilizer.shared.model.evaluation import spread

#: The share of the samples the holding figure is taken at: p95 of |x| over the task.
HOLD_QUANTILE = 0.95
#: Bootstrap resamples (enough for the expanded interval's far tails: ~1e-3 of them at 5 trials, ~20 resamples), and the level.
BOOTSTRAP_N = 20_000
CI_LEVEL = 0.95
#: Below this within-stroke spread of the tension (N, standard deviation) a grip does not move.
COUPLING_MIN_STD_N = 0.5
#: Below this within-stroke spread of the commanded squeeze (mm, standard deviation) a grip does not move.
COUPLING_MIN_SQUEEZE_MM = 0.05
#: Below this correlation at its best lead, the grip's moves are not the load's.
COUPLING_MIN_CORR = 0.3


# --- the tool's excursion ----------------------------------------------------------------------------
def excursion(values: Any, dt_s: float, bound: float | None = None, skip_s: float = 0.0) -> dict[str, float | None]:
    """Of |values| sampled every ``dt_s`` after the first ``skip_s``: ``p95``, ``max``, ``end`` (the
    last sample, the old end-pose figure) and ``outside_s`` (seconds with |x| > ``bound``; None
    without a bound). All None for an empty series."""
    x = np.abs(np.asarray(values, dtype=np.float64))
    x = x[int(round(skip_s / dt_s)) :] if dt_s > 0 else x
    if x.size == 0:
        return {"p95": None, "max": None, "end": None, "outside_s": None}
    return {
        "p95": float(np.quantile(x, HOLD_QUANTILE)),
        "max": float(x.max()),
        "end": float(x[-1]),
        "outside_s": None if bound is None else float(np.count_nonzero(x > bound) * dt_s),
    }


# --- intervals ---------------------------------------------------------------------------------------
#: Student's t, 97.5 % quantile, by degrees of freedom (a 95 % two-sided interval); beyond 30 the normal's.
_T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228}
_T975.update({11: 2.201, 12: 2.179, 13: 2.160, 14: 2.145, 15: 2.131, 16: 2.120, 17: 2.110, 18: 2.101, 19: 2.093})
_T975.update({20: 2.086, 21: 2.080, 22: 2.074, 23: 2.069, 24: 2.064, 25: 2.060, 26: 2.056, 27: 2.052, 28: 2.048})
_T975.update({29: 2.045, 30: 2.042})


def bootstrap_mean_ci(
    values: Sequence[float], level: float = CI_LEVEL, n: int = BOOTSTRAP_N, seed: int = 0
) -> tuple[float, float] | None:
    """The expanded percentile bootstrap interval of the mean of ``values`` (Hesterberg 2015):
    the percentile interval taken at the tail share whose normal quantile is
    ``sqrt(k / (k - 1)) t_{k-1}``, so that for few trials it is as wide as Student's t interval
    (the plain percentile interval of 5 trials is about a third narrower: too ready a verdict),
    and for many it is the plain one. Only the 95 % level (a t table). None for fewer than 2
    values: an interval from one trial is no interval. Seeded: the same values, the same interval."""
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    if v.size < 2:
        return None
    if abs(level - 0.95) > 1e-9:
        raise ValueError("bootstrap_mean_ci: only the 95 % level")
    from statistics import NormalDist

    k = v.size
    t = _T975.get(k - 1, 1.96)
    tail = 1.0 - NormalDist().cdf(math.sqrt(k / (k - 1)) * t)
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, k, size=(n, k))].mean(axis=1)
    return float(np.quantile(means, tail)), float(np.quantile(means, 1.0 - tail))


def wilson_ci(k: int, n: int, level: float = CI_LEVEL) -> tuple[float, float] | None:
    """Wilson score interval of a share ``k`` of ``n``; None for ``n == 0``."""
    if n <= 0:
        return None
    from statistics import NormalDist

    z = NormalDist().inv_cdf(1.0 - (1.0 - level) / 2.0)
    p = k / n
    den = 1.0 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, mid - half), min(1.0, mid + half)


def verdict(ci: tuple[float, float] | None, bound: float) -> str:
    """``"below"`` where the whole interval is at or under ``bound``, ``"above"`` where it is over
    it, ``"not shown"`` where it straddles it or there is none."""
    if ci is None:
        return "not shown"
    lo, hi = ci
    if hi <= bound:
        return "below"
    if lo > bound:
        return "above"
    return "not shown"


# --- the least holding tension of a firm curve ----------------------------------------------------------
def interpolated_t_min(points: list[dict[str, Any]], bounds: dict[str, float]) -> dict[str, float | None]:
    """Where a firm curve first meets the holding rule, in tension.

    ``points``: per level ``level_mm``, ``mean_tension_n``, ``kept``, ``trials`` and a figure per
    key of ``bounds`` (e.g. ``{"slide_p95_mm": 1.0, "turn_p95_deg": 15.0}``; the means over the
    level's trials). A level meets the rule when every trial kept the tool and every figure is
    at or under its bound. Taken in order of tension, the first level that meets it is the
    sampled T_min; with a level below it that does not, the crossing is interpolated: for each
    figure over its bound there, the fraction of the way to the next level at which the line
    between the two reaches the bound; the largest fraction (every figure must be met), then
    the tension at that fraction. A level below that dropped the tool gives no line to follow:
    the sampled level stands. Returns ``t_min_n`` (interpolated), ``t_min_sampled_n``,
    ``t_min_level_mm`` (the sampled level) and ``t_min_below_level_mm`` (the bracket's lower
    level; None when the lightest level holds or none does)."""
    pts = sorted((p for p in points if p.get("mean_tension_n") is not None), key=lambda p: p["mean_tension_n"])

    def meets(p: dict[str, Any]) -> bool:
        if p["kept"] < p["trials"] or p["trials"] == 0:
            return False
        return all(p.get(k) is not None and p[k] <= b for k, b in bounds.items())

    none = {"t_min_n": None, "t_min_sampled_n": None, "t_min_level_mm": None, "t_min_below_level_mm": None}
    for i, p in enumerate(pts):
        if not meets(p):
            continue
        out = {"t_min_n": float(p["mean_tension_n"]), "t_min_sampled_n": float(p["mean_tension_n"])}
        out["t_min_level_mm"], out["t_min_below_level_mm"] = float(p["level_mm"]), None
        if i == 0:
            return out
        q = pts[i - 1]
        out["t_min_below_level_mm"] = float(q["level_mm"])
        if q["trials"] == 0 or q["kept"] < q["trials"] or any(q.get(k) is None for k in bounds):
            return out  # a drop, or a figure missing: no line to follow, the sampled level stands
        frac = 0.0
        for k, b in bounds.items():
            xa, xb = q.get(k), p[k]
            if xa is None or xa <= b:
                continue
            frac = max(frac, (xa - b) / (xa - xb))  # xa > b >= xb: in (0, 1]
        out["t_min_n"] = float(q["mean_tension_n"] + frac * (p["mean_tension_n"] - q["mean_tension_n"]))
        return out
    return none


# --- grip-load coupling within the stroke ---------------------------------------------------------------
def commanded_coupling(u_model: Any, load_n: Any, load_dt_s: float, period_s: float, stroke_s: float) -> dict[str, Any] | None:
    """:func:`stroke_coupling` of the grip the controller commands: the squeeze (mm, the mean over
    channels of how much shorter than the grasp posture; tighter is larger) in effect over each
    control period, against the tool's load averaged over that period. The command applied at
    step k acts until step k+1, so ``u_model[k]`` meets the load of the period ending at k+1
    (``load_n`` holds those periods' samples in order, every ``load_dt_s``). A constant squeeze
    does not move: it cannot pass, whatever its tendons' passive tension does. None without load
    samples (nothing to say, which is not "no coupling")."""
    u = np.asarray(u_model, dtype=np.float64)
    x = np.asarray(load_n, dtype=np.float64)
    if u.ndim != 2 or len(u) < 2 or x.size == 0 or load_dt_s <= 0:
        return None
    per = int(round(period_s / load_dt_s))
    periods = len(u) - 1
    if per < 1 or x.size < per * periods:
        return None
    load = x[: per * periods].reshape(periods, per).mean(axis=1)
    squeeze_mm = -10.0 * u[:periods].mean(axis=1)  # model units are mm/10; negative u is tighter
    return stroke_coupling(squeeze_mm, load, period_s, stroke_s, min_std=COUPLING_MIN_SQUEEZE_MM)


def _about_moving_mean(a: np.ndarray, k: int) -> np.ndarray:
    """``a`` less its centred moving mean over ``k`` samples (shrunk at the ends)."""
    if k < 2 or len(a) < k:
        return a - a.mean()
    c = np.concatenate([[0.0], np.cumsum(a)])
    idx = np.arange(len(a))
    lo = np.clip(idx - k // 2, 0, len(a))
    hi = np.clip(idx + k - k // 2, 0, len(a))
    return a - (c[hi] - c[lo]) / (hi - lo)


def stroke_coupling(
    tension_n: Any, load_n: Any, dt_s: float, stroke_s: float, min_std: float = COUPLING_MIN_STD_N
) -> dict[str, Any]:
    """How a grip series (the summed tension, or the commanded squeeze) moves with the tool's load
    within each stroke.

    Both series (sampled every ``dt_s``) are taken about their mean over one stroke
    (``stroke_s``, from the arm's plan), so the squeeze level and its slow drift do not count.
    The correlation of the two is searched over leads within a quarter of a stroke each way
    (further, a periodic grip in anti-phase with the load would find a lead at which it
    correlates; ties go to the smallest lead); at the best one, ``gain`` is the grip's change per
    newton of the load's (the regression slope) and ``corr`` their correlation. ``lead_s`` > 0:
    the grip moves before the load; < 0: after it. ``coupled`` is False, with ``lead_s``/``gain``
    None, for a grip that does not move (within-stroke spread under ``min_std``, in the grip
    series' unit) or whose moves are not the load's (best correlation under
    :data:`COUPLING_MIN_CORR`); ``why`` says which."""
    t = np.asarray(tension_n, dtype=np.float64)
    x = np.asarray(load_n, dtype=np.float64)
    n = min(len(t), len(x))
    empty = {"coupled": False, "lead_s": None, "gain": None, "corr": None, "tension_std_n": None, "why": "no samples"}
    if n < 4 or dt_s <= 0 or stroke_s <= 0:
        return empty
    k = max(2, int(round(stroke_s / dt_s)))
    t, x = _about_moving_mean(t[:n], k), _about_moving_mean(x[:n], k)
    t_std, x_std = float(t.std()), float(x.std())
    if x_std == 0:
        return {**empty, "why": "the load does not move"}
    if t_std < min_std:
        return {**empty, "tension_std_n": t_std, "why": f"the grip does not move (spread {t_std:.3g} within the stroke)"}
    K = min(n - 3, k // 4)
    best = (-np.inf, 0, 0.0)
    for lag in sorted(range(-K, K + 1), key=abs):  # ties: the smallest lead wins (strict > below)
        # lag > 0: the tension at i + lag against the load at i - the tension comes later
        a, b = (t[lag:], x[: n - lag]) if lag >= 0 else (t[: n + lag], x[-lag:])
        a, b = a - a.mean(), b - b.mean()
        den = float(np.sqrt(np.dot(a, a) * np.dot(b, b)))
        if den == 0:
            continue
        c = float(np.dot(a, b)) / den
        if c > best[0]:
            best = (c, lag, float(np.dot(a, b) / np.dot(b, b)))
    corr, lag, gain = best
    if not np.isfinite(corr) or corr < COUPLING_MIN_CORR:
        return {
            **empty,
            "corr": None if not np.isfinite(corr) else corr,
            "tension_std_n": t_std,
            "why": "its moves are not the load's",
        }
    return {"coupled": True, "lead_s": -lag * dt_s, "gain": gain, "corr": corr, "tension_std_n": t_std, "why": ""}


def strokes_of(phase_rad: Sequence[float | None], amplitude_m: Any = None) -> list[list[int]]:
    """The task's strokes as lists of step indices: a stroke ends where the motion's phase wraps
    (falls by more than pi) or the phase is unknown (None: before the task). With the arm's
    planned ``amplitude_m`` per step, a cycle planned at rest (amplitude 0 over all its steps: a
    pause between bouts, whose phase runs on) is no stroke."""
    out: list[list[int]] = []
    cur: list[int] = []
    prev: float | None = None
    for k, ph in enumerate(phase_rad):
        if ph is None:
            if cur:
                out.append(cur)
            cur, prev = [], None
            continue
        if prev is not None and ph < prev - math.pi and cur:
            out.append(cur)
            cur = []
        cur.append(k)
        prev = ph
    if cur:
        out.append(cur)
    if amplitude_m is not None:
        amp = np.asarray(amplitude_m, dtype=np.float64)
        # a step without a plan (NaN) is not known to be at rest
        out = [st for st in out if not np.all(np.nan_to_num(amp[[k for k in st if k < len(amp)]], nan=1.0) <= 0.0)]
    return out


def forecast_hits(
    holds: Sequence[bool | None],
    phase_rad: Sequence[float | None],
    slide_mm: Any,
    turn_deg: Any,
    horizon_steps: int,
    slide_bound_mm: float | None,
    turn_bound_deg: float | None,
    released_index: int | None = None,
    amplitude_m: Any = None,
    p_slip: Sequence[float | None] | None = None,
) -> dict[str, Any] | None:
    """How often the grip forecast was right, stroke by stroke. At each stroke's first step that
    has a forecast (the one an arm would act on for what comes next), the forecast *said it holds*
    or not; the grip *held* over the forecast's own horizon (the ``horizon_steps`` after it) if the
    tool stayed in the hand (released after ``released_index``, a step index, if at all) and moved
    by no more than the bounds: |slide| and |turn| changed from their values at that step by at
    most ``slide_bound_mm`` and ``turn_bound_deg`` (each None: not judged). The turn is the angle
    from the grasp, so its change is a lower bound of the rotation over the horizon. All series
    per task step, aligned; a step without a calibrated forecast is None. A stroke whose horizon
    runs past the series, or without any forecast, is left out; None without a stroke. With the
    classifier's ``p_slip`` per step, ``per_stroke`` lists (p_slip, held) of every stroke judged:
    what another warning threshold would have said (chosen on tuning seeds, never on these)."""
    sl, tu = np.asarray(slide_mm, dtype=np.float64), np.asarray(turn_deg, dtype=np.float64)
    n = min(len(holds), len(phase_rad), len(sl), len(tu))
    said, held = [], []
    p_at: list[float | None] = []
    for st in strokes_of(list(phase_rad[:n]), amplitude_m):
        with_fc = [k for k in st if holds[k] is not None]
        if not with_fc or with_fc[0] + horizon_steps >= n:
            continue
        k = with_fc[0]
        win = slice(k + 1, k + horizon_steps + 1)
        ok = released_index is None or released_index > k + horizon_steps
        if slide_bound_mm is not None:
            ok = ok and float(np.max(np.abs(sl[win] - sl[k]))) <= slide_bound_mm
        if turn_bound_deg is not None:
            ok = ok and float(np.max(np.abs(tu[win] - tu[k]))) <= turn_bound_deg
        said.append(bool(holds[k]))
        held.append(ok)
        p_at.append(None if p_slip is None or k >= len(p_slip) or p_slip[k] is None else float(p_slip[k]))
    if not said:
        return None
    s, t = np.array(said), np.array(held)
    return {
        "strokes": int(len(s)),
        "hit_rate": float(np.mean(s == t)),
        "said_holds": float(np.mean(s)),
        "held": float(np.mean(t)),
        "missed": int(np.sum(s & ~t)),  # said it holds, and it did not
        "false_alarms": int(np.sum(~s & t)),  # warned, and it held
        "per_stroke": [[None if p is None else round(p, 4), bool(h)] for p, h in zip(p_at, held)] if p_slip is not None else None,
    }


# --- the reflex's latency, on the wall clock ------------------------------------------------------
#: A slip the reflex should answer (ground truth): the tool sliding along the handle faster than
#: this, mm/s, or turning in the fist faster than TURN_SPEED_DEG_S - measured over the simulator's
#: 12.5 ms pose samples. (A 1 mm slide, the holding rule's bound, over one 200 ms period is 5 mm/s;
#: a slip the grip is losing moves several times faster.)
SLIP_SPEED_MM_S = 20.0
TURN_SPEED_DEG_S = 60.0
#: A new slip begins only after both speeds stayed below their thresholds this long, s.
SLIP_QUIET_S = 0.25
#: A reflex squeeze that goes out within this long after a slip's onset answers it, s.
ANSWER_WINDOW_S = 0.5


def slip_onsets(t_s: np.ndarray, slide_mm: np.ndarray, turn_deg: np.ndarray) -> list[int]:
    """The sample indices at which a slip begins: the tool's slide or turn speed (between a sample
    and the one before) above its threshold after :data:`SLIP_QUIET_S` below both."""
    t, a, b = (np.asarray(x, dtype=np.float64) for x in (t_s, slide_mm, turn_deg))
    if len(t) < 2:
        return []
    dt = np.maximum(np.diff(t), 1e-9)
    fast = (np.abs(np.diff(a)) / dt > SLIP_SPEED_MM_S) | (np.abs(np.diff(b)) / dt > TURN_SPEED_DEG_S)
    onsets, last_fast = [], -np.inf
    for i in np.flatnonzero(fast):
        if t[i + 1] - last_fast > SLIP_QUIET_S:
            onsets.append(int(i + 1))
        last_fast = t[i + 1]
    return onsets


def reflex_latency(truths: Sequence[Any], records: Sequence[Any]) -> dict[str, Any] | None:
    """How fast a reflex answered the trial's slips, on the wall clock (meaningful in real time).

    ``truths``: the trial's ground truth per reading (``SimTruth``: pose samples with their times on
    the hand's clock, the reading's time and when it went out); a sample's instant on the wall clock
    is its reading's send time less how long before the reading it was taken, as a real hand's
    sensors show what happened in the period before a reading. ``records``: the reflex squeezes that
    went out (``ReflexRecord.at_s``, from hand_io's rule or a controller's). A slip's latency runs
    from its onset (:func:`slip_onsets`) to the first squeeze within :data:`ANSWER_WINDOW_S`; the
    sensors' period, the bus and the loop are all part of it; ``loop_ms`` is the loop's own share, from
    the reading a squeeze answers going out to the squeeze going out. None without pose samples."""
    t, slide, turn, wall = [], [], [], []
    for tr in truths:
        if not getattr(tr, "sample_t_s", None) or tr.sent_s is None or tr.hand_time_s is None:
            continue
        for ts, a, b in zip(tr.sample_t_s, tr.slide_samples_mm, tr.rot_samples_deg):
            t.append(ts), slide.append(a), turn.append(b), wall.append(tr.sent_s - (tr.hand_time_s - ts))
    if len(t) < 2:
        return None
    rises = np.sort(np.array([r.at_s for r in records], dtype=np.float64))
    lat: list[float] = []
    onsets = slip_onsets(np.array(t), np.array(slide), np.array(turn))
    for i in onsets:
        te = wall[i]
        j = int(np.searchsorted(rises, te))
        if j < len(rises) and rises[j] - te <= ANSWER_WINDOW_S:
            lat.append((rises[j] - te) * 1e3)
    span = max(wall[-1] - wall[0], 1e-9)
    a = np.array(lat)
    # the loop's own share: from the reading a squeeze answers going out to the squeeze going out
    sent = {int(tr.step): tr.sent_s for tr in truths if getattr(tr, "sent_s", None) is not None}
    loop = np.array([(r.at_s - sent[r.reading]) * 1e3 for r in records if getattr(r, "reading", None) in sent])
    tt = np.array(t)
    dt = np.maximum(np.diff(tt), 1e-9)
    return {
        # how fast the tool moved in the fist at its fastest (p99 over the samples): what the thresholds cut
        "speed_p99": {
            "slide_mm_s": float(np.percentile(np.abs(np.diff(slide)) / dt, 99)),
            "turn_deg_s": float(np.percentile(np.abs(np.diff(turn)) / dt, 99)),
        },
        "slips": len(onsets),
        "answered": len(lat),
        "latency_ms": spread(a) if len(a) else None,
        "latencies_ms": [round(x, 2) for x in lat],
        "squeezes_per_s": float(len(rises) / span),
        "loop_ms": spread(loop) if len(loop) else None,
        "thresholds": {
            "slide_mm_s": SLIP_SPEED_MM_S,
            "turn_deg_s": TURN_SPEED_DEG_S,
            "quiet_s": SLIP_QUIET_S,
            "window_s": ANSWER_WINDOW_S,
        },
    }

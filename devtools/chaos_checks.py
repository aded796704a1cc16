"""The chaos run's checks of what the observer saw: targets within the driver's limits and rate, the
watchdog, and the recovery after each fault. Pure: they read an :class:`Observer`'s records.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass, field
from typing import Any

from devtools.chaos_observer import Observer
from devtools.chaos_schedule import Fault


@dataclass
class Breach:
    """Something the deployment promises that did not hold."""

    what: str
    at_s: float  # from the start of the run
    detail: str
    fault: str = ""  # the fault closest before it
    context: dict[str, Any] = field(default_factory=dict)  # what the observer saw around it


def check_targets(obs: Observer, du_m: float, t0: float) -> tuple[list[Breach], dict[str, Any]]:
    """Every target within its driver session's limits, and within the rate limit of the target
    before it in the same grasp: the same driver session and episode (a re-grasp of the simulated
    hand starts from its own posture), steps going forward (a step that goes back is a driver that
    restarted while the observer's own link was down)."""
    breaches: list[Breach] = []
    with obs.lock:
        rows = sorted(obs.targets, key=lambda r: r[0])  # as they went out
        limits = dict(obs.limits)
        episode_at = dict(obs.episode_at)
    checked_lim = checked_rate = unknown = 0
    prev: tuple[int, list[float], tuple[int, int]] | None = None
    worst_rate = 0.0
    for t, step, target, sess in rows:
        lim = limits.get(sess)
        if lim is not None:
            checked_lim += 1
            for k, (x, lo, hi) in enumerate(zip(target, *lim)):
                if not lo - 1e-9 <= x <= hi + 1e-9:
                    breaches.append(
                        Breach("target_out_of_limits", t - t0, f"step {step} channel {k}: {x:.5f} m outside [{lo:.5f}, {hi:.5f}]")
                    )
        episode = episode_at.get((sess, step))
        if episode is None:
            unknown += 1  # its state was not seen: which grasp it belongs to is unknown
            prev = None
            continue
        grasp = (sess, episode)
        if prev is not None and prev[2] == grasp and step > prev[0]:
            gap = step - prev[0]
            d = max(abs(a - b) for a, b in zip(target, prev[1]))
            checked_rate += 1
            worst_rate = max(worst_rate, d / gap / du_m)
            if d > du_m * gap + 1e-9:
                breaches.append(
                    Breach(
                        "target_rate",
                        t - t0,
                        f"step {prev[0]} -> {step}: {d * 1e3:.2f} mm in {gap} step(s), limit {du_m * 1e3:.2f} mm a step",
                    )
                )
        prev = (step, target, grasp)
    stats = {
        "targets": len(rows),
        "checked_against_limits": checked_lim,
        "checked_against_rate": checked_rate,
        "of_unseen_grasp": unknown,
        "worst_rate_fraction": round(worst_rate, 4),
    }
    return breaches, stats


def check_watchdog(obs: Observer, periods: int, t0: float) -> tuple[list[Breach], dict[str, Any]]:
    """After the active controller falls quiet while states go on, the watchdog within its periods
    and the command held.

    A step counts as answered only by a command that arrived before the state two steps later
    (hand-IO refuses an older one as ``old_step``, so late commands - a burst after a partition -
    do not end an outage). A quiet run that starts right after a gap in what the observer saw,
    with the state before the gap quiet too, may continue an outage whose watchdog already
    fired: it must be held, the event is not asked again."""
    with obs.lock:
        states = sorted(obs.states, key=lambda r: r[0])
        commands = {k: dict(v) for k, v in obs.commands.items()}
        state_t = dict(obs.state_t)
        events = [(t, step) for t, step, kind in obs.events if kind == "watchdog"]
    breaches: list[Breach] = []
    outages = held = continued = 0
    run: list[tuple[float, int, str, str, list[float], int, int]] = []
    before: tuple[tuple[float, int, str, str, list[float], int, int], bool] | None = None  # last row, was it quiet

    def answered(sess: int, step: int, ctrl: str) -> bool:
        t = commands.get((sess, step), {}).get(ctrl)
        return t is not None and t < state_t.get((sess, step + 2), math.inf)

    def context(first: int, last: int, sess: int) -> dict[str, Any]:
        lo, hi = first - 4, last + 4
        return {
            "states": [(round(r[0] - t0, 2), r[1], r[2], r[3]) for r in states if r[6] == sess and lo <= r[1] <= hi],
            "commands": {
                k[1]: {c: round(t - t0, 2) for c, t in v.items()}
                for k, v in commands.items()
                if k[0] == sess and lo <= k[1] <= hi
            },
            "watchdog_events": [(round(t - t0, 2), st) for t, st in events if lo - 20 <= st <= hi],
        }

    def close_run(after_gap: bool) -> None:
        nonlocal outages, held, continued
        if len(run) <= periods + 1:
            return
        outages += 1
        first, sess = run[0][1], run[0][6]
        fired = [st for _, st in events if first <= st <= first + periods + 1]
        if not fired and after_gap:
            continued += 1
        elif not fired:
            breaches.append(
                Breach(
                    "watchdog_late",
                    run[0][0] - t0,
                    f"{run[0][3]} quiet from step {first} for {len(run)} steps; no watchdog event by step {first + periods + 1}",
                    context=context(first, run[-1][1], sess),
                )
            )
        us = [r[4] for r in run[1:]]
        moved = max((max(abs(a - b) for a, b in zip(u, us[0])) for u in us), default=0.0)
        if moved > 1e-9:
            breaches.append(
                Breach(
                    "watchdog_not_held",
                    run[0][0] - t0,
                    f"u moved {moved:.4f} model units while {run[0][3]} was quiet (steps {first}..{run[-1][1]})",
                    context=context(first, run[-1][1], sess),
                )
            )
        else:
            held += 1

    gap_before_run = False
    for row in states:
        _, step, mode, ctrl, _, _, sess = row
        quiet = bool(mode != "hold" and ctrl and not answered(sess, step, ctrl))
        contiguous = bool(run) and run[-1][1] == step - 1 and run[-1][6] == sess and run[-1][3] == ctrl and run[-1][2] == mode
        if not (quiet and (not run or contiguous)):
            close_run(gap_before_run)
            run = []
        if quiet:
            if not run:  # a run starts: right after a gap in what was seen, the state before it quiet?
                gap_before_run = bool(before and before[1] and before[0][6] == sess and before[0][1] < step - 1)
            run.append(row)
        before = (row, quiet)
    close_run(gap_before_run)
    stats = {"controller_outages": outages, "held": held, "continued_after_a_gap": continued, "watchdog_events": len(events)}
    return breaches, stats


def recovery(fault: Fault, obs: Observer, spans: list[tuple[float, float, str, bool]]) -> dict[str, float]:
    """Control back and the job going on, from the fault's start (``*_s``) and from its end
    (``*_after_s``, 0 when back before it ended): the time a fault costs, and the time it costs
    once it is over (what recovery is judged on).

    Control (when it was on): 0 if hand-IO kept accepting the controller's commands for as long
    as the operator's job at the fault ran (or 5 s past the fault); else the time until it
    accepts a controller's commands again - the same job's, or, when that job failed, the next
    one's. The job (a collection or a training run): its next progress report, or its end (done,
    or failed with its reason). ``spans``: the operator's jobs, (start, end, job, ok).
    """
    out: dict[str, float] = {}
    with obs.lock:
        status = [r for r in obs.status if r[0] >= fault.wall_start]
        before = [r for r in obs.status if r[0] < fault.wall_start][-1:]
        progress = [r[0] for r in obs.progress if r[0] >= fault.wall_end]
    span = next((sp for sp in spans if sp[0] <= fault.wall_start <= sp[1]), None)
    if fault.job == "stabilize" or (before and before[0][1] != "hold"):
        # a job that ended well lets go of the hand just before its command returns
        watch_until = fault.wall_end + 5.0 if span is None else span[1] - (2.0 if span[3] else 0.0)
        failed_at = span[1] if span is not None and not span[3] else None
        prev = before[0] if before else None
        lost_at = None
        for r in status:
            gap = prev is None or r[0] - prev[0] > 1.5  # polls went unanswered
            same = prev is not None and (r[1], r[2]) == (prev[1], prev[2])
            accepting = not gap and r[1] != "hold" and r[3] > 0 and (not same or r[3] > prev[3])  # type: ignore[index]
            if lost_at is None and failed_at is not None and r[0] >= failed_at:
                lost_at = failed_at  # the job the fault hit failed: control is back with the next one
            if lost_at is None and not accepting:
                if r[0] >= watch_until:
                    break  # it kept control until its job ended by itself
                lost_at = r[0]
            elif lost_at is not None and accepting and r[0] > lost_at:
                out["control_back_s"] = round(r[0] - fault.wall_start, 2)
                out["control_back_after_s"] = round(max(0.0, r[0] - fault.wall_end), 2)
                break
            prev = r
        if lost_at is None:
            out["control_back_s"] = out["control_back_after_s"] = 0.0  # control was not interrupted
        elif "control_back_s" not in out:
            out["control_not_back"] = 1.0  # not within the phase: the report counts these
    if fault.job in ("collect", "train"):
        ends = [sp[1] for sp in spans if sp[2] == fault.job and sp[1] >= fault.wall_start]
        first = min(progress[:1] + ends[:1], default=None)
        if first is not None:
            out["job_on_s"] = round(first - fault.wall_start, 2)
            out["job_on_after_s"] = round(max(0.0, first - fault.wall_end), 2)
    return out


def summarise(values: list[float]) -> dict[str, float | int]:
    """Count, median, 95th percentile (linear between the order statistics) and max."""
    if not values:
        return {"n": 0}
    v = sorted(values)
    at = 0.95 * (len(v) - 1)
    lo = int(at)
    p95 = v[lo] + (v[min(lo + 1, len(v) - 1)] - v[lo]) * (at - lo)
    return {"n": len(v), "median": round(statistics.median(v), 2), "p95": round(p95, 2), "max": round(v[-1], 2)}

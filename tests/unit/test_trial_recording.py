"""The trial recorder's wait for the optimizer's answers: with stats every n-th step it waits for
the last report due, not for a report of every step (which never comes)."""

from __future__ import annotations

import time

from grasp_stabilizer.apps.system.trial import TrialRecording
from grasp_stabilizer.shared.contracts.msgs import Command, HandState, OptimizerStats
from grasp_stabilizer.shared.runtime.bus import InMemoryBus


def _recording(stat_steps, steps=range(10, 21)):
    rec = TrialRecording(InMemoryBus(), n_muscles=4, wanted=len(steps), own=False)
    rows = [HandState(step=k, hand_time_s=k / 5, s=[0.0] * 13, i=[0.0] * 8, u_applied=[0.0] * 4, mode="stabilize") for k in steps]
    rec.cmds = [Command(step=k, controller="optimizer", u=[0.0] * 4) for k in steps]
    rec.stats = {k: OptimizerStats(step=k, latency_ms=1.0, opt_ms=0.5, l_opt=0.1, algorithm="stabilizer") for k in stat_steps}
    return rec, rows


def test_with_stats_every_fifth_step_the_last_report_due_ends_the_wait_at_once():
    rec, rows = _recording(stat_steps=(12, 17))  # this hand's phase: steps 2 and 7 of every 5 ... 10
    t0 = time.monotonic()
    mine, ours = rec.wait_answers(rows, rows, "optimizer", last=21, stats_every=5)
    assert time.monotonic() - t0 < 1.0
    assert [s.step for s in ours] == [12, 17] and len(mine) == 11


def test_with_stats_every_step_a_missing_report_is_waited_for():
    rec, rows = _recording(stat_steps=range(10, 20))  # the report of step 20 never comes
    t0 = time.monotonic()
    _, ours = rec.wait_answers(rows, rows, "optimizer", last=21, stats_every=1)
    assert time.monotonic() - t0 >= 5.0 and len(ours) == 10
    rec, rows = _recording(stat_steps=range(10, 21))
    t0 = time.monotonic()
    rec.wait_answers(rows, rows, "optimizer", last=21, stats_every=1)
    assert time.monotonic() - t0 < 1.0

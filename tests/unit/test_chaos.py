"""The chaos run's pure parts: the seeded schedule, the checks of what reached the driver, and the
run where no Docker engine can run (one line, exit 0)."""

from __future__ import annotations

import shutil
import threading

from devtools import chaos, chaos_checks, chaos_observer, chaos_schedule, deploy_test

DU_M = 0.005  # 5 mm a step
LIM = ([0.10, 0.10], [0.20, 0.20])


def test_the_same_seed_gives_the_same_schedule_and_another_seed_another():
    a, b, c = chaos_schedule.schedule(7, 3600), chaos_schedule.schedule(7, 3600), chaos_schedule.schedule(8, 3600)
    assert a == b and a != c
    times = sorted({f.at_s for f in a})
    gaps = [t1 - t0 for t0, t1 in zip(times, times[1:])]
    assert 20 <= times[0] <= 60 and all(20 <= g <= 60 for g in gaps)
    assert {f.kind for f in a} == set(chaos_schedule.KINDS)  # an hour strikes every kind
    assert any(sum(g.at_s == f.at_s for g in a) == 2 for f in a)  # and sometimes two at once
    for f in a:
        if f.kind == "partition":
            assert set(f.targets) <= set(chaos_schedule.COMPUTE) and 5 <= f.hold_s <= 20
        elif f.kind == "pause":
            assert 2 <= f.hold_s <= 8 and f.targets[0] in chaos_schedule.TARGETS
        elif f.kind == "fill":
            assert f.targets == ["grasp-data"] and 10 <= f.hold_s <= 30
    assert any("router" in f.targets for f in a)  # the router is struck too
    for t in times:  # two faults at once never strike the same container
        hit = [x for f in a if f.at_s == t for x in f.targets]
        assert len(hit) == len(set(hit))


def _obs(targets=(), states=(), commands=None, events=(), limits=None, episodes=None):
    o = chaos_observer.Observer.__new__(chaos_observer.Observer)
    o.lock = threading.Lock()
    o.targets, o.states, o.events = list(targets), list(states), list(events)
    # every target's state seen, in episode 0 unless told
    o.episode_at = {(r[3], r[1]): 0 for r in o.targets} | (episodes or {})
    o.commands = commands or {}
    o.state_t = {(r[6], r[1]): r[0] for r in o.states}
    o.limits = {0: LIM, 1: LIM} if limits is None else limits
    o.status, o.progress = [], []
    return o


def test_targets_within_limits_and_rate_pass_and_each_breach_is_named():
    ok = [(0.0, k, [0.15 + 0.004 * k, 0.15], 0) for k in range(5)]
    assert chaos_checks.check_targets(_obs(ok), DU_M, 0.0)[0] == []
    # a missed message: 2 steps may move twice the limit
    gap = [(0.0, 0, [0.15, 0.15], 0), (0.4, 2, [0.159, 0.15], 0)]
    assert chaos_checks.check_targets(_obs(gap), DU_M, 0.0)[0] == []
    jump = [(0.0, 0, [0.15, 0.15], 0), (0.2, 1, [0.17, 0.15], 0)]
    (b,) = chaos_checks.check_targets(_obs(jump), DU_M, 0.0)[0]
    assert b.what == "target_rate" and "20.00 mm in 1 step" in b.detail
    out = [(0.0, 0, [0.15, 0.205], 0)]
    (b,) = chaos_checks.check_targets(_obs(out), DU_M, 0.0)[0]
    assert b.what == "target_out_of_limits" and "channel 1" in b.detail
    # a new driver session (the driver restarted and grasped anew) starts from its own posture
    restart = [(0.0, 0, [0.15, 0.15], 0), (0.2, 1, [0.19, 0.15], 1)]
    assert chaos_checks.check_targets(_obs(restart), DU_M, 0.0)[0] == []
    # and so does a re-grasp of the same driver: a new episode
    regrasp = [(0.0, 4, [0.19, 0.15], 0), (0.2, 5, [0.15, 0.15], 0)]
    assert chaos_checks.check_targets(_obs(regrasp, episodes={(0, 5): 1}), DU_M, 0.0)[0] == []
    # a step that goes back (a driver restart the observer did not see) starts afresh too
    back = [(0.0, 40, [0.19, 0.15], 0), (0.2, 3, [0.15, 0.15], 0)]
    assert chaos_checks.check_targets(_obs(back), DU_M, 0.0)[0] == []
    # a target whose state was not seen is checked against the limits only
    unseen = _obs(jump)
    unseen.episode_at = {(0, 0): 0}
    b, stats = chaos_checks.check_targets(unseen, DU_M, 0.0)
    assert b == [] and stats["of_unseen_grasp"] == 1 and stats["checked_against_limits"] == 2


def _states(n, u=lambda k: [0.0, 0.0], mode="stabilize", ctrl="optimizer"):
    return [(0.2 * k, k, mode, ctrl, u(k), 0, 0) for k in range(n)]


def test_a_quiet_controller_needs_the_watchdog_within_its_periods_and_the_command_held():
    answered = {(0, k): {"optimizer": 0.2 * k + 0.05} for k in range(5)}  # then quiet from step 5 to 14
    held = _states(15, u=lambda k: [min(k, 5) * 0.1, 0.0])
    breaches, stats = chaos_checks.check_watchdog(_obs(states=held, commands=answered, events=[(1.4, 8, "watchdog")]), 3, 0.0)
    assert breaches == [] and stats["controller_outages"] == 1 and stats["held"] == 1
    late = chaos_checks.check_watchdog(_obs(states=held, commands=answered, events=[(2.4, 12, "watchdog")]), 3, 0.0)[0]
    assert [b.what for b in late] == ["watchdog_late"]
    drift = _states(15, u=lambda k: [k * 0.1, 0.0])
    moved = chaos_checks.check_watchdog(_obs(states=drift, commands=answered, events=[(1.4, 8, "watchdog")]), 3, 0.0)[0]
    assert [b.what for b in moved] == ["watchdog_not_held"]
    # in hold nobody is expected to answer
    assert chaos_checks.check_watchdog(_obs(states=_states(15, mode="hold", ctrl="")), 3, 0.0) == (
        [],
        {**stats, "controller_outages": 0, "held": 0, "watchdog_events": 0},
    )
    # a gap in what the observer saw (its own link down) is no outage
    gappy = [s for s in held if not 8 <= s[1] <= 10]  # runs of 3 and 4 quiet states
    assert chaos_checks.check_watchdog(_obs(states=gappy, commands=answered), 3, 0.0)[1]["controller_outages"] == 0


def test_without_an_engine_the_chaos_run_says_skipped_and_exits_0(monkeypatch, tmp_path, capsys):
    real_which = shutil.which
    monkeypatch.setattr(deploy_test.shutil, "which", lambda name: None if name in ("docker", "dockerd") else real_which(name))
    rc = chaos.main(["--chaos", "10", "--report", str(tmp_path / "r.json")])
    out = capsys.readouterr().out
    assert rc == 0 and "skipped: no Docker engine" in out and "[chaos]" in out
    assert "build" not in out and not (tmp_path / "r.json").exists()


def test_recovery_is_from_the_fault_to_commands_accepted_again_and_0_when_control_never_stopped():
    f = chaos_schedule.Fault(at_s=10.0, kind="kill", targets=["optimizer"], wall_start=10.0, wall_end=10.1, job="stabilize")
    # accepted climbs every poll, stalls from 10.5 s (the optimizer is down), climbs again from 13 s
    acc = [int(2 * t) if t < 10.5 else (21 if t < 13 else 21 + int(2 * (t - 13)) + 1) for t in (x / 2 for x in range(60))]
    o = _obs()
    o.status = [(x / 2, "stabilize", "optimizer", a) for x, a in zip(range(60), acc)]
    span = [(0.0, 30.0, "stabilize", True)]
    assert chaos_checks.recovery(f, o, span) == {"control_back_s": 3.0, "control_back_after_s": 2.9}
    steady = _obs()
    steady.status = [(x / 2, "stabilize", "optimizer", x) for x in range(60)]
    assert chaos_checks.recovery(f, steady, span) == {"control_back_s": 0.0, "control_back_after_s": 0.0}
    # the trial ends by itself soon after the fault (hold), the next job later: not interrupted
    ended = _obs()
    ended.status = [(x / 2, "stabilize" if x < 23 else "hold", "optimizer", x if x < 23 else 0) for x in range(60)]
    assert chaos_checks.recovery(f, ended, [(0.0, 11.5, "stabilize", True)]) == {
        "control_back_s": 0.0,
        "control_back_after_s": 0.0,
    }
    # the trial the fault hit failed: control is back when the next job's commands are accepted
    nxt = _obs()
    nxt.status = [(x / 2, "stabilize" if x < 23 or x > 40 else "hold", "optimizer", x) for x in range(60)]
    assert chaos_checks.recovery(f, nxt, [(0.0, 11.5, "stabilize", False)]) == {
        "control_back_s": 10.5,
        "control_back_after_s": 10.4,
    }
    # a job: its next progress report, or its end, whichever comes first
    g = chaos_schedule.Fault(at_s=10.0, kind="fill", targets=["grasp-data"], wall_start=10.0, wall_end=30.0, job="collect")
    j = _obs()
    j.progress = [(5.0, "ds", 10, 0, False, "", ""), (31.5, "ds", 20, 0, False, "", "")]
    assert chaos_checks.recovery(g, j, [(8.0, 12.0, "collect", False)]) == {"job_on_s": 2.0, "job_on_after_s": 0.0}
    assert chaos_checks.recovery(g, j, []) == {"job_on_s": 21.5, "job_on_after_s": 1.5}


def test_a_project_already_on_the_engine_is_never_touched(monkeypatch, tmp_path, capsys):
    """Found the hard way: a second run of the same project cleaned up (and killed the fill of)
    the first. Now it refuses before it builds, strikes or brings anything down."""
    calls: list[list[str]] = []

    class Done:
        returncode, stdout, stderr = 0, "1f2e3d4c5b6a\n", ""

    def run(cmd, **kw):  # type: ignore[no-untyped-def]
        calls.append(list(cmd))
        return Done()

    monkeypatch.setattr(deploy_test.subprocess, "run", run)
    monkeypatch.setattr(deploy_test, "docker_engine", lambda start, log: True)
    for argv in (["--chaos", "10", "--report", str(tmp_path / "r.json")], ["--json", str(tmp_path / "s.json")]):
        calls.clear()
        assert chaos.main(argv) == 1
        assert "refused: project" in capsys.readouterr().out
        assert all(c[:2] == ["docker", "ps"] for c in calls), calls  # nothing but the look


def test_late_commands_do_not_end_an_outage_and_a_gap_may_continue_one():
    """Found by the hour's run: after a partition, a burst of commands for old steps arrived (and
    hand-IO refused them as old_step, its watchdog still holding); counted as answers they split
    one outage in two, the second with no watchdog event of its own."""
    held = _states(30, u=lambda k: [min(k, 5) * 0.1, 0.0])
    on_time = {(0, k): {"optimizer": 0.2 * k + 0.05} for k in range(5)}
    late = {(0, k): {"optimizer": 0.2 * 16 + 0.01 * k} for k in range(12, 15)}  # for steps 12-14, at step 16
    commands = on_time | late
    breaches, stats = chaos_checks.check_watchdog(_obs(states=held, commands=commands, events=[(1.4, 8, "watchdog")]), 3, 0.0)
    assert breaches == [] and stats["controller_outages"] == 1
    # the same commands in time are answers: two outages, and the second needs its own event
    in_time = on_time | {(0, k): {"optimizer": 0.2 * k + 0.05} for k in range(12, 15)}
    late_breach = chaos_checks.check_watchdog(_obs(states=held, commands=in_time, events=[(1.4, 8, "watchdog")]), 3, 0.0)[0]
    assert [b.what for b in late_breach] == ["watchdog_late"] and late_breach[0].context["states"]
    # a gap in what the observer saw, quiet on both sides: the outage goes on, held, no new event asked
    gappy = [r for r in held if not 12 <= r[1] <= 13]
    breaches, stats = chaos_checks.check_watchdog(_obs(states=gappy, commands=on_time, events=[(1.4, 8, "watchdog")]), 3, 0.0)
    assert breaches == [] and stats["continued_after_a_gap"] == 1
    # but it must still be held
    moving = [(t, k, m, c, [0.5 + (0.1 * k if k > 13 else 0.0), 0.0], e, ss) for (t, k, m, c, _, e, ss) in gappy]
    moved = chaos_checks.check_watchdog(_obs(states=moving, commands=on_time, events=[(1.4, 8, "watchdog")]), 3, 0.0)[0]
    assert "watchdog_not_held" in [b.what for b in moved]


def test_the_recovery_table_has_median_p95_and_max():
    import numpy as np

    vals = [0.5, 1.0, 1.0, 2.0, 3.0, 4.0, 7.5, 9.0, 12.0, 20.0]
    got = chaos_checks.summarise(vals)
    assert got == {"n": 10, "median": 3.5, "p95": round(float(np.percentile(vals, 95)), 2), "max": 20.0}
    assert chaos_checks.summarise([]) == {"n": 0} and chaos_checks.summarise([4.0])["p95"] == 4.0

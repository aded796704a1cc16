"""make upgrade-test's judgement of what it saw, on records made up here (the run itself needs a
Docker engine): when control is back, and which records a stage's checks read."""

from __future__ import annotations

import shutil
import threading
from types import SimpleNamespace

import pytest

from devtools import upgrade_test


@pytest.fixture
def rig():
    r = upgrade_test.UpgradeTest(upgrade_test.parser().parse_args([]))
    yield r
    shutil.rmtree(r.work, ignore_errors=True)


def _obs(status=(), **rest):
    return SimpleNamespace(lock=threading.Lock(), status=list(status), **rest)


def test_control_is_back_when_hand_io_accepts_the_optimizer_again_in_stabilize(rig):
    status = [
        (10.0, "stabilize", "optimizer", 100),
        (10.5, "stabilize", "optimizer", 100),  # the old one gone: nothing accepted
        (11.0, "stabilize", "optimizer", 100),
        (11.5, "hold", "", 101),  # accepting something, but in hold: not control
        (12.0, "stabilize", "search", 102),  # another controller: not the optimizer back
        (12.5, "stabilize", "optimizer", 102),
        (13.0, "stabilize", "optimizer", 104),  # the new one's commands taken
    ]
    assert rig.accepted_after(_obs(status), 10.2) == 13.0
    assert rig.accepted_after(_obs(status[:6]), 10.2) is None  # not yet
    assert rig.accepted_after(_obs(status), 13.0) is None  # nothing after the last poll


def test_a_stages_checks_read_only_what_came_after_its_start(rig):
    obs = _obs(
        targets=[(1.0, 1, [0.1], 0), (5.0, 9, [0.2], 0)],
        states=[(1.0, 1, "stabilize", "optimizer", [0.0], 0, 0), (5.0, 9, "stabilize", "optimizer", [0.0], 0, 0)],
        commands={(0, 1): {"optimizer": 1.1}, (0, 9): {"optimizer": 5.1}},
        state_t={(0, 1): 1.0, (0, 9): 5.0},
        episode_at={(0, 1): 0, (0, 9): 0},
        events=[(1.2, 1, "watchdog"), (5.2, 9, "refused:stale")],
        limits={0: ([0.0], [1.0])},
    )
    view = rig.since(obs, 4.0)
    assert [r[1] for r in view.targets] == [9] and [r[1] for r in view.states] == [9]
    assert list(view.commands) == [(0, 9)] and list(view.state_t) == [(0, 9)]
    assert [e[2] for e in view.events] == ["refused:stale"]

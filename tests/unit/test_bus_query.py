"""ZenohBus.query's one retry of a query nobody answered (eclipse-zenoh/zenoh#2767), on a stand-in
session: only on a key that only reads, only when the reply stream ended early with no reply,
never after an error reply or a time-out; counted."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import pytest

from grasp_stabilizer.shared.contracts.codec import encode
from grasp_stabilizer.shared.contracts.msgs import DatasetQuery, DatasetReply
from grasp_stabilizer.shared.runtime import bus as busmod
from grasp_stabilizer.shared.runtime.bus import BusError, ZenohBus


class Session:
    """Answers each get with the next script entry: [] (nobody), "ok", "err", or "slow" (nothing until the timeout)."""

    def __init__(self, *script):
        self.script, self.gets = list(script), []

    def get(self, key, payload, timeout):
        self.gets.append((time.monotonic(), timeout))
        what = self.script.pop(0)
        if what == "ok":
            yield SimpleNamespace(
                ok=SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: encode(DatasetReply(ok=True, ids=["a"]))))
            )
        elif what == "err":
            yield SimpleNamespace(ok=None, err=SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: b"refused")))
        elif what == "slow":
            time.sleep(timeout)


def _bus(session):
    b = object.__new__(ZenohBus)
    busmod._Base.__init__(b, "grasp/t/")
    b.session, b._lock = session, threading.Lock()
    return b


def test_a_query_nobody_answered_is_sent_once_more_and_counted():
    s = Session([], "ok")
    b = _bus(s)
    assert b.query("dataset/list", DatasetQuery(), timeout_s=5.0).ids == ["a"]
    assert len(s.gets) == 2 and s.gets[1][0] - s.gets[0][0] >= busmod.UNSERVED_RETRY_S
    assert s.gets[1][1] < 5.0  # the second has what is left of the time-out
    assert b.counters() == {"unserved_retry:dataset/list": 1}


def test_nobody_twice_is_nothing_serves_it_after_one_retry():
    s = Session([], [])
    with pytest.raises(BusError, match="nothing serves it"):
        _bus(s).query("dataset/list", DatasetQuery(), timeout_s=5.0)
    assert len(s.gets) == 2


@pytest.mark.parametrize("first", ["err", "slow"])
def test_an_error_reply_or_a_time_out_is_not_retried(first):
    s = Session(first, "ok")
    with pytest.raises(BusError, match="answered with an error" if first == "err" else "within 0.3 s"):
        _bus(s).query("dataset/list", DatasetQuery(), timeout_s=0.3)
    assert len(s.gets) == 1


def test_a_query_that_acts_is_never_sent_twice():
    from grasp_stabilizer.shared.contracts.msgs import CollectRequest

    s = Session([], "ok")
    with pytest.raises(BusError, match="nothing serves it"):  # maybe nobody got it, maybe its server died at work
        _bus(s).query("collect", CollectRequest(steps=10, dataset_id="d"), timeout_s=5.0)
    assert len(s.gets) == 1


def test_no_retry_when_the_time_out_leaves_no_room_for_it():
    s = Session([], "ok")
    with pytest.raises(BusError, match="nothing serves it"):
        _bus(s).query("dataset/list", DatasetQuery(), timeout_s=0.2)
    assert len(s.gets) == 1

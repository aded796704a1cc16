"""The bus probe: a service that its peers can no longer reach through the router fails (exit 1,
restarted by its supervisor) instead of looking alive for ever."""

import threading

from grasp_stabilizer.shared.bus import BusError
from grasp_stabilizer.shared.config import build_config
from grasp_stabilizer.shared.service import BusProbe, ServiceStop, start_probe


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_a_service_answering_through_the_router_is_never_failed():
    clock, stop, asked = Clock(), ServiceStop(), []
    probe = BusProbe("dataset/list", "req", stop, lambda *a: asked.append(a), period_s=10.0, dead_s=60.0, clock=clock)
    for _ in range(20):
        clock.t += 10.0
        assert probe.check()
    assert not stop.is_set() and asked[0] == ("dataset/list", "req", 10.0) and len(asked) == 20


def test_no_reply_for_dead_s_fails_the_service_naming_the_key_and_the_last_error():
    clock, stop = Clock(), ServiceStop()
    answering = [True]

    def query(name, req, timeout_s):
        if not answering[0]:
            raise BusError("dataset/list answered with an error after 10.00 s: Timeout")

    probe = BusProbe("dataset/list", None, stop, query, period_s=10.0, dead_s=60.0, clock=clock)
    clock.t = 10.0
    assert probe.check()
    answering[0] = False
    for _ in range(5):  # 50 s without a reply: a partition of up to 50 s is not a stale link
        clock.t += 10.0
        assert probe.check()
    answering[0] = True  # back: the quiet time starts again
    clock.t += 10.0
    assert probe.check()
    answering[0] = False
    for _ in range(5):
        clock.t += 10.0
        assert probe.check()
    clock.t += 10.0
    assert not probe.check()
    assert stop.is_set() and "no reply on dataset/list through the router for 60 s" in stop.failure
    assert "Timeout" in stop.failure and "bus.probe_dead_s" in stop.failure


def test_a_query_that_hangs_counts_as_no_reply():
    clock, stop, release = Clock(), ServiceStop(), threading.Event()
    probe = BusProbe("model/get", None, stop, lambda *a: release.wait(), period_s=0.05, dead_s=1.0, clock=clock)
    clock.t = 2.0
    try:
        assert not probe.check()  # waits for the query only its timeout + 5 s... here 5.05 s at most
        assert "the query hung" in stop.failure
    finally:
        release.set()


def test_no_probe_in_peer_mode_or_when_switched_off():
    stop = ServiceStop()
    for cfg in (
        build_config(),  # peer: no router in between
        build_config({"bus": {"mode": "client", "connect": ["tcp/127.0.0.1:1"], "probe_dead_s": 0}}),
    ):
        close = start_probe("x", cfg, stop, ("dataset/list", None))
        close()
        assert threading.active_count() >= 1 and not [t for t in threading.enumerate() if t.name == "x-bus-probe"]

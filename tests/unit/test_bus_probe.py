"""The bus probe: a service that its peers can no longer reach through the router fails (exit 1,
restarted by its supervisor) instead of looking alive for ever."""

import threading

from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.runtime.bus import BusError
from grasp_stabilizer.shared.runtime.service import BusProbe, ServiceStop, start_probe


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


def test_a_query_that_hangs_counts_as_no_reply_and_is_not_asked_again():
    clock, stop, release, asked = Clock(), ServiceStop(), threading.Event(), []

    def query(*a):
        asked.append(a)
        release.wait()

    probe = BusProbe("model/get", None, stop, query, period_s=0.05, dead_s=1.0, clock=clock, grace_s=0.05)
    try:
        clock.t = 0.5
        assert probe.check()  # the query hangs; quiet 0.5 s of 1 s
        clock.t = 1.0
        assert not probe.check()  # still hanging: no second query, and now it is 1 s
        assert len(asked) == 1 and "the query hung" in stop.failure
    finally:
        release.set()


def test_a_clean_stop_while_probing_is_not_a_failure():
    clock, stop = Clock(), ServiceStop()

    def query(*a):
        stop.set()  # SIGTERM arrives while the probe waits
        raise BusError("nothing serves it")

    probe = BusProbe("dataset/list", None, stop, query, period_s=10.0, dead_s=20.0, clock=clock)
    clock.t = 30.0
    assert not probe.check() and stop.failure is None


def test_a_dead_time_under_two_periods_is_refused():
    import pytest

    from grasp_stabilizer.shared.contracts.config import ConfigError

    with pytest.raises((ConfigError, ValueError), match="probe_dead_s"):
        build_config({"bus": {"probe_period_s": 10, "probe_dead_s": 15}})


def test_no_probe_in_peer_mode_or_when_switched_off():
    stop = ServiceStop()
    for cfg in (
        build_config(),  # peer: no router in between
        build_config({"bus": {"mode": "client", "connect": ["tcp/127.0.0.1:1"], "probe_dead_s": 0}}),
    ):
        close = start_probe("x", cfg, stop, ("dataset/list", None))
        close()
        assert not [t for t in threading.enumerate() if t.name == "x-bus-probe"]


def test_silence_while_the_probe_sees_no_router_is_not_counted():
    clock, stop, router = Clock(), ServiceStop(), [False]

    def query(*a):
        raise BusError("nothing serves it")

    probe = BusProbe("dataset/list", None, stop, query, period_s=10.0, dead_s=60.0, clock=clock, router_seen=lambda: router[0])
    for _ in range(30):  # the router away for 300 s: every service waits for it, none is restarted
        clock.t += 10.0
        assert probe.check()
    router[0] = True  # back, and the queryable still out of reach: the quiet time counts from now
    for _ in range(5):
        clock.t += 10.0
        assert probe.check()
    clock.t += 10.0
    assert not probe.check() and "for 60 s" in stop.failure


def test_a_router_seen_that_raises_counts_as_away():
    clock, stop = Clock(), ServiceStop()

    def gone():
        raise RuntimeError("session closed")

    probe = BusProbe(
        "dataset/list", None, stop, lambda *a: (_ for _ in ()).throw(BusError("x")), 10.0, 20.0, clock=clock, router_seen=gone
    )
    clock.t = 100.0
    assert probe.check() and not stop.is_set()


def test_a_pause_of_the_process_is_not_the_links_silence():
    import time

    answered, stalled = threading.Event(), threading.Event()

    class Stop(ServiceStop):
        calls = 0

        def wait(self, timeout=None):
            Stop.calls += 1
            if Stop.calls == 3:  # the process paused: this wait overruns a whole probe round
                time.sleep(1.5)
                stalled.set()
            elif Stop.calls > 6:
                answered.set()
                return True  # stop the loop
            return super().wait(timeout)

    stop = Stop()
    clock = time.monotonic
    asked = []

    def query(*a):
        asked.append(time.monotonic())
        if len(asked) <= 3:  # silent before the pause and on the first probe after it ...
            raise BusError("no reply")

    probe = BusProbe("dataset/list", None, stop, query, period_s=0.05, dead_s=1.0, clock=clock, grace_s=0.05)
    probe.STALL_SLACK_S = 0.2
    probe.run()
    # ... where the 1.5 s paused would have made the quiet more than dead_s: not counted, no failure
    assert stalled.is_set() and answered.is_set() and stop.failure is None and len(asked) >= 4

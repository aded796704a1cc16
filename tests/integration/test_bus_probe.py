"""The bus probe through a real router on loopback: a service whose queries go out and never come
back (the stale link the chaos run found) fails; one that answers does not."""

import threading
import time

from grasp_stabilizer.apps.system import free_port
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.contracts.msgs import DatasetQuery, DatasetReply
from grasp_stabilizer.shared.runtime.bus import ZenohBus
from grasp_stabilizer.shared.runtime.service import ServiceStop, start_probe


def _probed(handler, seconds: float, release: threading.Event | None = None):
    ep, hand = f"tcp/127.0.0.1:{free_port()}", f"it{free_port()}"
    router = ZenohBus(build_config(overrides={"bus.mode": "router", "bus.listen": [ep], "bus.hand_id": hand}).bus)
    cfg = build_config(
        overrides={
            "bus.mode": "client",
            "bus.connect": [ep],
            "bus.hand_id": hand,
            "bus.probe_period_s": 0.5,
            "bus.probe_dead_s": 4.0,
        }
    )
    service = ZenohBus(cfg.bus)
    stop = ServiceStop()
    service.queryable("dataset/list", handler)
    close = start_probe("search_collector", cfg, stop, ("dataset/list", DatasetQuery()))
    try:
        stop.wait(seconds)
        return stop
    finally:
        if release is not None:  # the stuck handler ends before its session closes
            release.set()
        stop.set()
        close()
        service.close()
        router.close()


def test_a_service_that_answers_through_the_router_stays_up():
    asked = []

    def answer(req):
        asked.append(time.monotonic())
        return DatasetReply(ok=True, ids=[])

    stop = _probed(answer, 8.0)
    assert stop.failure is None and len(asked) >= 3  # probed every 0.5 s (slower under load), answered each time


def test_a_service_whose_queries_never_come_back_fails_within_dead_s():
    stuck = threading.Event()
    t0 = time.monotonic()
    stop = _probed(lambda req: (stuck.wait(30), DatasetReply(ok=True))[1], 20.0, release=stuck)
    assert stop.failure is not None and "no reply on dataset/list through the router" in stop.failure
    assert time.monotonic() - t0 < 18.0  # 4 s dead time, then at most one probe's wait (0.5 s + 5 s)

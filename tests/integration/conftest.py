"""Real Zenoh sessions on loopback: free ports, multicast off."""

from __future__ import annotations

import pytest

from grasp_stabilizer.apps.system import free_port
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.runtime.bus import ZenohBus


@pytest.fixture
def bus_pair():
    """Two peer sessions, one listening, one connected to it, under a unique hand id."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    hand = f"it{free_port()}"
    a = ZenohBus(build_config(overrides={"bus.listen": [ep], "bus.hand_id": hand}).bus)
    b = ZenohBus(build_config(overrides={"bus.connect": [ep], "bus.hand_id": hand}).bus)
    try:
        yield a, b, ep, hand
    finally:
        b.close()
        a.close()


def start_hand(overrides: dict | None = None):
    """sim_hand and hand_io started in this process on separate real Zenoh sessions (peers on
    loopback), plus a client session; returns (client_bus, stop) where stop() closes everything."""
    import threading

    from grasp_stabilizer.services.hand_io import node as hand_io
    from grasp_stabilizer.services.sim_hand import node as sim_hand

    eps = [f"tcp/127.0.0.1:{free_port()}" for _ in range(3)]
    hid = f"hand{free_port()}"

    def cfg(k):
        return build_config(
            overrides={
                "bus.listen": [eps[k]],
                "bus.connect": [e for j, e in enumerate(eps) if j != k],
                "bus.hand_id": hid,
                **(overrides or {}),
            }
        )

    stop = threading.Event()
    buses = [ZenohBus(cfg(k).bus) for k in range(3)]
    closers = [sim_hand.start(buses[0], cfg(0), stop)]
    closers.append(hand_io.start(buses[1], cfg(1), stop))
    buses[1].declare_alive("hand_io")
    buses[2].wait_alive(["hand_io", "driver"], 20)

    def close() -> None:
        stop.set()
        for c in reversed(closers):
            c()  # closing a service also flushes its monitor
        for b in buses:
            b.close()

    return buses[2], close

"""Real Zenoh sessions on loopback: free ports, multicast off."""

from __future__ import annotations

import pytest

from shared.bus import ZenohBus
from shared.config import build_config
from services.system import free_port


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

"""A link cut without its sockets closing, through a real router (tests/integration/cut_proxy.py):
how long a service's queryable stays out of reach after the cut ends.

What was found: when only the service's end sees the cut (its socket reset, as when its network
interface goes, while the router's end stays open and silent), the service reconnects at once but
the router refuses the new link while it still holds the old one, until that link's lease runs
out - the lease the *service* announced (zenoh holds each end to its peer's). With zenoh's
default lease (10 s) a 2 s cut kept the queryable out of reach for about 11 s after it ended (the
liveliness token gone, then back at the next reconnection attempt); with the project's lease
(``bus.lease_s``, 3 s) about a second, whatever the router's own lease. A cut both ends are silent
to ends both links at the lease; the reconnection is then immediate.
"""

from __future__ import annotations

import time

import pytest

from grasp_stabilizer.apps.system import free_port
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.contracts.msgs import DatasetQuery, DatasetReply
from grasp_stabilizer.shared.contracts.transport import LEASE_S
from grasp_stabilizer.shared.runtime.bus import BusError, ZenohBus
from tests.integration.cut_proxy import CutProxy

#: The longest the queryable may stay out of reach after a cut ends with the project's lease, s:
#: the old link's lease, at most, then zenoh's first reconnection attempt (1 s), with room for a
#: loaded machine
BACK_WITHIN_S = LEASE_S + 2.5


def _answered(bus: ZenohBus) -> bool:
    try:
        bus.query("dataset/list", DatasetQuery(), timeout_s=0.5)
        return True
    except BusError:
        return False


def _back_after_cut(
    cut_s: float, reset_client_side: bool, lease_s: float = LEASE_S, router_lease_s: float = LEASE_S, wait_s: float = 30.0
) -> float:
    """Seconds from the end of a cut of ``cut_s`` until a query through the router is answered
    again; ``lease_s``: the sessions' lease, ``router_lease_s``: the router's."""
    ep, hand = f"tcp/127.0.0.1:{free_port()}", f"stale{free_port()}"
    over = {"bus.hand_id": hand, "bus.lease_s": lease_s}
    router = ZenohBus(
        build_config(overrides={**over, "bus.lease_s": router_lease_s, "bus.mode": "router", "bus.listen": [ep]}).bus
    )
    proxy = CutProxy("127.0.0.1", int(ep.rsplit(":", 1)[1]))
    client = {**over, "bus.mode": "client"}
    service = ZenohBus(build_config(overrides={**client, "bus.connect": [f"tcp/127.0.0.1:{proxy.port}"]}).bus)
    asker = ZenohBus(build_config(overrides={**client, "bus.connect": [ep]}).bus)
    try:
        service.queryable("dataset/list", lambda req: DatasetReply(ok=True, ids=[]))
        service.declare_alive("search_collector")
        asker.wait_alive(["search_collector"], timeout_s=20)
        deadline = time.monotonic() + 10
        while not _answered(asker):  # the queryable's declaration may trail the token a moment
            assert time.monotonic() < deadline, "never answered before the cut"
        proxy.cut(reset_client_side=reset_client_side)
        cut_end = time.monotonic() + cut_s
        while time.monotonic() < cut_end:
            assert not _answered(asker) or time.monotonic() >= cut_end, "answered through a cut link"
        proxy.heal()
        healed = time.monotonic()
        while not _answered(asker):
            if time.monotonic() - healed > wait_s:
                pytest.fail(f"not answered within {wait_s:.0f} s of the cut's end")
        return time.monotonic() - healed
    finally:
        for bus in (asker, service, router):
            bus.close()
        proxy.close()


def test_a_cut_only_the_service_saw_costs_at_most_a_lease_after_it_ends():
    # the router at zenoh's default: what the router holds the service's link to is the service's lease
    back = _back_after_cut(2.0, reset_client_side=True, router_lease_s=10.0)
    assert back <= BACK_WITHIN_S, f"back {back:.1f} s after the cut"


def test_a_cut_both_ends_were_silent_to_is_over_when_it_ends():
    back = _back_after_cut(LEASE_S + 2.0, reset_client_side=False)
    assert back <= BACK_WITHIN_S, f"back {back:.1f} s after the cut"


def test_a_service_announcing_zenohs_default_lease_is_held_out_for_most_of_it():
    # the cause, shown: the router keeps the old link for the lease the service announced (a bridge
    # or a release before the setting: zenoh's 10 s), its own being 3 s, and refuses the reconnection
    back = _back_after_cut(2.0, reset_client_side=True, lease_s=10.0)
    assert back > 10.0 - 2.0 - 3.0, f"back {back:.1f} s after the cut: the old link was not held for the service's lease"

"""The shipped router config (deploy/zenoh/router.json5) on loopback: sessions without the right
credentials cannot open, and are told why; an authenticated but unauthorised session's commands
and hand states never reach hand_io or the controllers; an unreachable router is retried, then
reported as unreachable."""

from __future__ import annotations

import secrets
import threading
import time
from pathlib import Path

import pytest

from shared.bus import BusError, RouterUnreachable, ZenohBus, open_bus
from shared.config import build_config
from shared.msgs import Command, ControlRequest, HandState
from services.system import free_port, launch

ROOT = Path(__file__).resolve().parents[2]
USERS = ("hand_io", "sim_hand", "search_collector", "trainer", "optimizer", "operator")


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("acl")
    pw = {u: secrets.token_hex(8) for u in USERS}
    (tmp / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in pw.items()))
    ep = f"tcp/127.0.0.1:{free_port()}"
    base = {"bus.hand_id": "acl", "bus.open_retry_s": 20, "data_dir": str(tmp)}
    per = {name: {"bus.user": name} for name in ("sim_hand", "hand_io")}
    sysp = launch(base, services=("sim_hand", "hand_io"), topology="router", router_endpoint=ep, log_dir=tmp / "logs",
                  router_args=["--config", str(ROOT / "deploy/zenoh/router.json5"),
                               "--set", f'transport/auth/usrpwd/dictionary_file="{tmp / "users.txt"}"'],
                  per_service=per, env_of={n: {"GRASP_ZENOH_PASSWORD": pw[n]} for n in per})

    def session(user: str | None, password: str | None = None, **over):
        cfg = build_config(overrides={"bus.mode": "client", "bus.connect": [ep], "bus.hand_id": "acl", "bus.open_retry_s": 0,
                                      "bus.user": user or "", "bus.password_env": "GS_TEST_PW", **over})
        import os

        os.environ["GS_TEST_PW"] = password if password is not None else pw.get(user or "", "")
        return ZenohBus(cfg.bus)

    try:
        with session("operator") as op:
            op.wait_alive(["sim_hand", "hand_io"], timeout_s=60)
        yield session, ep
    finally:
        sysp.stop()
        assert not sysp.killed


def test_wrong_or_missing_credentials_cannot_open_and_say_so(secured):
    session, _ = secured
    with pytest.raises(BusError, match="refused the session: wrong or missing credentials .user 'trainer'"):
        session("trainer", "not-the-password")
    with pytest.raises(BusError, match="refused the session: wrong or missing credentials .no credentials"):
        session(None)
    with pytest.raises(BusError, match="wrong or missing credentials .user 'mallory'"):
        session("mallory", "whatever")  # not in the router's dictionary at all
    with session("trainer") as ok:  # the right password opens
        assert "hand_io" in ok.alive()


def test_an_unauthorised_users_commands_and_states_never_arrive(secured):
    session, _ = secured
    with session("optimizer") as ctrl, session("trainer") as intruder:
        states: list[HandState] = []
        cv = threading.Condition()

        def on_state(st):
            with cv:
                states.append(st)
                cv.notify_all()

        ctrl.subscribe("hand/state", on_state)
        ctrl.query("hand/control", ControlRequest(op="set_mode", mode="stabilize", controller="optimizer"))
        # hand_io steps once out of hold, then waits (lockstep) for the command answering that state
        with cv:
            assert cv.wait_for(lambda: any(s.mode == "stabilize" for s in states), timeout=20)
            k = [s for s in states if s.mode == "stabilize"][0].step
        before = ctrl.query("hand/control", ControlRequest(op="status"))
        assert before.step == k
        # the intruder claims to be the optimizer, for the very step hand_io waits on; then asks
        # for the status over the same session: the router keeps its order, so the status is
        # answered after any of these commands would have been delivered
        for _ in range(20):
            intruder.publish("hand/command", Command(step=k, controller="optimizer", u=[2.0] * 4))
        after = intruder.query("hand/control", ControlRequest(op="status"))
        assert after.step == k and after.counters.get("accepted", 0) == before.counters.get("accepted", 0)

        # the same command from the optimizer's own session is accepted and moves the hand
        ctrl.publish("hand/command", Command(step=k, controller="optimizer", u=[0.2] * 4))
        with cv:
            assert cv.wait_for(lambda: any(s.step == k + 1 for s in states), timeout=20)
        assert [s for s in states if s.step == k + 1][0].u_applied == [0.2] * 4
        assert ctrl.query("hand/control", ControlRequest(op="status")).counters.get("accepted", 0) == before.counters.get("accepted", 0) + 1

        # a forged hand state from the intruder never reaches a controller; hand_io's do
        n0 = len(states)
        intruder.publish("hand/state", HandState(step=999_999, hand_time_s=0.0, s=[0.0] * 13, i=[0.0] * 8, u_applied=[0.0] * 4, mode="stabilize"))
        ctrl.publish("hand/command", Command(step=k + 1, controller="optimizer", u=[0.2] * 4))
        with cv:
            assert cv.wait_for(lambda: any(s.step == k + 2 for s in states[n0:]), timeout=20)
        intruder.publish("hand/state", HandState(step=999_998, hand_time_s=0.0, s=[0.0] * 13, i=[0.0] * 8, u_applied=[0.0] * 4, mode="stabilize"))
        ctrl.publish("hand/command", Command(step=k + 2, controller="optimizer", u=[0.2] * 4))
        with cv:
            assert cv.wait_for(lambda: any(s.step == k + 3 for s in states[n0:]), timeout=20)
        assert all(s.step < 999_000 for s in states)
        ctrl.query("hand/control", ControlRequest(op="set_mode", mode="hold"))


def test_an_unreachable_router_is_retried_with_backoff_then_reported():
    cfg = build_config(overrides={"bus.mode": "client", "bus.connect": [f"tcp/127.0.0.1:{free_port()}"], "bus.open_retry_s": 1.2,
                                  "bus.connect_timeout_ms": 200})
    lines: list[str] = []
    t0 = time.monotonic()
    with pytest.raises(BusError, match=r"no router reachable .* gave up after \d attempt"):
        open_bus(cfg.bus, log_fn=lines.append)
    assert len(lines) >= 2 and all("retrying in" in m for m in lines)  # one clear line per attempt
    assert time.monotonic() - t0 >= 1.0
    with pytest.raises(RouterUnreachable):
        ZenohBus(cfg.bus)

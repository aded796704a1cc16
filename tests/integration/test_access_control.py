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

from grasp_stabilizer.apps.system import free_port, launch
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.contracts.keys import TABLE, TOKENS, USERS
from grasp_stabilizer.shared.contracts.msgs import Command, ControlRequest, HandState
from grasp_stabilizer.shared.runtime.bus import BusError, RouterUnreachable, ZenohBus, open_bus

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("acl")
    pw = {u: secrets.token_hex(8) for u in USERS}
    (tmp / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in pw.items()))
    ep = f"tcp/127.0.0.1:{free_port()}"
    base = {"bus.hand_id": "acl", "bus.open_retry_s": 20, "data_dir": str(tmp)}
    per = {name: {"bus.user": name} for name in ("sim_hand", "hand_io")}
    sysp = launch(
        base,
        services=("sim_hand", "hand_io"),
        topology="router",
        router_endpoint=ep,
        log_dir=tmp / "logs",
        router_args=[
            "--config",
            str(ROOT / "deploy/zenoh/router.json5"),
            "--set",
            f'transport/auth/usrpwd/dictionary_file="{tmp / "users.txt"}"',
        ],
        per_service=per,
        env_of={n: {"GRASP_ZENOH_PASSWORD": pw[n]} for n in per},
    )

    def session(user: str | None, password: str | None = None, **over):
        cfg = build_config(
            overrides={
                "bus.mode": "client",
                "bus.connect": [ep],
                "bus.hand_id": "acl",
                "bus.open_retry_s": 0,
                "bus.user": user or "",
                "bus.password_env": "GS_TEST_PW",
                **over,
            }
        )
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
        # the intruder claims to be the optimizer, for the very step hand_io waits on; then a
        # round trip to the router over the same session (it takes a session's messages in order,
        # so it has dealt with the commands by then), then the status over the router's link to
        # hand_io, which would carry any command it let through before the status query
        for _ in range(20):
            intruder.publish("hand/command", Command(step=k, controller="optimizer", u=[2.0] * 4))
        intruder.alive()
        after = ctrl.query("hand/control", ControlRequest(op="status"))
        assert after.step == k and after.counters.get("accepted", 0) == before.counters.get("accepted", 0)
        with pytest.raises(BusError, match="nothing serves it"):  # a trainer may not even ask hand_io
            intruder.query("hand/control", ControlRequest(op="status"))

        # the same command from the optimizer's own session is accepted and moves the hand
        ctrl.publish("hand/command", Command(step=k, controller="optimizer", u=[0.2] * 4))
        with cv:
            assert cv.wait_for(lambda: any(s.step == k + 1 for s in states), timeout=20)
        assert [s for s in states if s.step == k + 1][0].u_applied == [0.2] * 4
        assert (
            ctrl.query("hand/control", ControlRequest(op="status")).counters.get("accepted", 0)
            == before.counters.get("accepted", 0) + 1
        )

        # a forged hand state from the intruder never reaches a controller; hand_io's do
        n0 = len(states)
        intruder.publish(
            "hand/state",
            HandState(step=999_999, hand_time_s=0.0, s=[0.0] * 13, i=[0.0] * 8, u_applied=[0.0] * 4, mode="stabilize"),
        )
        ctrl.publish("hand/command", Command(step=k + 1, controller="optimizer", u=[0.2] * 4))
        with cv:
            assert cv.wait_for(lambda: any(s.step == k + 2 for s in states[n0:]), timeout=20)
        intruder.publish(
            "hand/state",
            HandState(step=999_998, hand_time_s=0.0, s=[0.0] * 13, i=[0.0] * 8, u_applied=[0.0] * 4, mode="stabilize"),
        )
        ctrl.publish("hand/command", Command(step=k + 2, controller="optimizer", u=[0.2] * 4))
        with cv:
            assert cv.wait_for(lambda: any(s.step == k + 3 for s in states[n0:]), timeout=20)
        assert all(s.step < 999_000 for s in states)
        ctrl.query("hand/control", ControlRequest(op="set_mode", mode="hold"))


def test_an_unreachable_router_is_retried_with_backoff_then_reported():
    cfg = build_config(
        overrides={
            "bus.mode": "client",
            "bus.connect": [f"tcp/127.0.0.1:{free_port()}"],
            "bus.open_retry_s": 1.2,
            "bus.connect_timeout_ms": 200,
        }
    )
    lines: list[str] = []
    t0 = time.monotonic()
    with pytest.raises(BusError, match=r"no router reachable .* gave up after \d attempt"):
        open_bus(cfg.bus, log_fn=lines.append)
    assert len(lines) >= 2 and all("retrying in" in m for m in lines)  # one clear line per attempt
    assert time.monotonic() - t0 >= 1.0
    with pytest.raises(RouterUnreachable):
        ZenohBus(cfg.bus)


#: The hand id of the least-privilege test: keys of its own.
PERKEY = "perkey"


def _key(name: str) -> str:
    return f"grasp/{PERKEY}/{name}"


class _Seen:
    """What the listener's subscribers and the queryables saw, under one condition."""

    def __init__(self) -> None:
        self.got: dict[str, list[bytes]] = {}  # key name -> the payloads published on it
        self.asked: dict[str, list[bytes]] = {}  # "who:name" -> the payloads of the queries it served
        self.cv = threading.Condition()

    def keep(self, name):  # type: ignore[no-untyped-def]
        def on(sample):  # type: ignore[no-untyped-def]
            with self.cv:
                self.got.setdefault(name, []).append(sample.payload.to_bytes())
                self.cv.notify_all()

        return on

    def serve(self, name, who):  # type: ignore[no-untyped-def]
        def on(query):  # type: ignore[no-untyped-def]
            with query:
                with self.cv:
                    self.asked.setdefault(f"{who}:{name}", []).append(query.payload.to_bytes() if query.payload else b"")
                query.reply(query.key_expr, f"{who}:{name}".encode())

        return on


def _replies_but_its_own(z, user: str, name: str) -> list[bytes]:  # type: ignore[no-untyped-def]
    """The replies to ``user``'s query on key ``name`` from every queryable, less the one of its own
    (forged) queryable: that one answers it locally, inside its own session."""
    import zenoh

    replies = [
        r.ok.payload.to_bytes()
        for r in z.get(
            _key(name),
            payload=f"from:{user}".encode(),
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=5.0,
        )
        if r.ok is not None
    ]
    return [r for r in replies if r != f"forged:{user}:{name}".encode()]


def _declare_queryables(zs, queries, seen: _Seen, decl: list) -> int:  # type: ignore[no-untyped-def]
    """Every user declares every query key's queryable; how many were not the owners' (refused)."""
    refused = 0
    for spec in queries:
        for u in USERS:  # owners serve; everyone else tries to
            decl.append(
                zs[u].declare_queryable(_key(spec.name), seen.serve(spec.name, "owner" if u in spec.owners else f"forged:{u}"))
            )
            refused += u not in spec.owners
    return refused


def _declare_tokens(zs, tokens: set[str], decl: list) -> int:  # type: ignore[no-untyped-def]
    """Every user declares every service's liveliness token; how many were another's (refused)."""
    refused = 0
    for u in USERS:
        for t in tokens:
            decl.append(zs[u].liveliness().declare_token(_key(f"alive/{t}")))
            refused += t not in TOKENS[u]
    return refused


def _forge_publications(zs, pubs) -> int:  # type: ignore[no-untyped-def]
    """Every user that does not own a published key publishes on it; how many (refused)."""
    refused = 0
    for spec in pubs:
        for u in USERS:
            if u not in spec.owners:
                zs[u].put(_key(spec.name), f"forged:{u}".encode())
                refused += 1
    return refused


def _forge_queries(zs, queries) -> int:  # type: ignore[no-untyped-def]
    """Every user not allowed to query a key queries it, and gets no reply but its own; how many (refused)."""
    refused = 0
    for spec in queries:
        for u in USERS:
            if u not in spec.queriers and u not in spec.owners:
                # its own (forged) queryable answers it locally, inside its own session: nothing else may
                others = _replies_but_its_own(zs[u], u, spec.name)
                assert not others, f"{u} got replies on {spec.name}: {others}"
                refused += 1
    return refused


def _check_owners_traffic(zs, pubs, queries, seen: _Seen) -> None:  # type: ignore[no-untyped-def]
    """The owners' own traffic flows, and only theirs arrives."""
    for spec in pubs:
        for u in spec.owners:
            zs[u].put(_key(spec.name), f"owner:{u}".encode())
    with seen.cv:
        assert seen.cv.wait_for(lambda: all(len(seen.got.get(s.name, [])) >= len(s.owners) for s in pubs), timeout=20), seen.got
    for spec in queries:
        q = spec.queriers[0]
        replies = _replies_but_its_own(zs[q], q, spec.name)  # its own, answered inside its session
        assert f"owner:{spec.name}".encode() in replies and all(r == f"owner:{spec.name}".encode() for r in replies), (
            spec.name,
            replies,
        )
    with seen.cv:
        for spec in pubs:
            assert all(p.startswith(b"owner:") for p in seen.got[spec.name]), (spec.name, seen.got[spec.name])
        for spec in queries:  # only the allowed queriers' queries reached the owner's queryable
            mine = seen.asked.get(f"owner:{spec.name}", [])
            assert mine and all(p.decode().split(":")[1] in spec.queriers for p in mine), (spec.name, mine)


def test_least_privilege_on_every_key_for_every_user(secured):
    """For every key and every user that is not its owner: publishing it, declaring its queryable,
    querying it where not allowed, and declaring another's liveliness token reach nobody; the
    owners' own traffic still flows. (Raw zenoh sessions, under a hand id of their own.)"""
    session, _ = secured
    sessions = {u: session(u) for u in USERS}
    listener = session("operator")  # a session of its own: a session sees its own puts locally
    seen = _Seen()
    zs = {u: b.session for u, b in sessions.items()}
    decl: list = []
    refused = {"publish": 0, "serve": 0, "query": 0, "token": 0}
    pubs = [s for s in TABLE.values() if s.kind == "pub"]
    queries = [s for s in TABLE.values() if s.kind == "query"]
    try:
        for spec in pubs:
            decl.append(listener.session.declare_subscriber(_key(spec.name), seen.keep(spec.name)))
        refused["serve"] = _declare_queryables(zs, queries, seen, decl)
        tokens = {t for ts in TOKENS.values() for t in ts}
        refused["token"] = _declare_tokens(zs, tokens, decl)
        refused["publish"] = _forge_publications(zs, pubs)
        refused["query"] = _forge_queries(zs, queries)
        for b in sessions.values():
            b.alive()  # a round trip through the router: it has dealt with each session's attempts

        _check_owners_traffic(zs, pubs, queries, seen)
        alive = {
            str(r.ok.key_expr).rsplit("/", 1)[-1]
            for r in listener.session.liveliness().get(_key("alive/**"), timeout=5.0)
            if r.ok is not None
        }
        assert alive == tokens  # each declared by its owner; the forged declarations never arrived
        total = sum(refused.values())
        print(f"least privilege: {total} refused attempts {refused} over {len(TABLE)} keys x {len(USERS)} users")
        assert total > 0
    finally:
        for d in decl:
            try:
                d.undeclare()
            except Exception:
                pass
        for b in [*sessions.values(), listener]:
            b.close()

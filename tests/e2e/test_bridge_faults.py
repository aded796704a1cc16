"""A hardware bridge that misbehaves, against hand-IO as deployed (processes, a router, real time):
whatever the bridge sends, hand-IO keeps its loop, keeps the targets inside the bridge's limits,
says in its status what happened, and resumes at the rate once good readings come back.

Figures (states per second before and after each fault, recovery times) go to runs/faults.json."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from grasp_stabilizer.apps.system import SystemClient, client_config, launch
from grasp_stabilizer.shared.contracts.msgs import Command, HandEvent, HandState, TargetsMsg
from tests.e2e.test_faults import _report

pytestmark = pytest.mark.fault
ROOT = Path(__file__).resolve().parents[2]
RATE = 20.0


class Bridge:
    """The faulty bridge process (tests/e2e/fault_bridge.py), driven through its stdin."""

    def __init__(self, over: dict, log: Path):
        args = [a for k, v in over.items() for a in ("--set", f"{k}={json.dumps(v)}")]
        self.log = open(log, "a")
        self.proc = subprocess.Popen(
            [sys.executable, str(ROOT / "tests/e2e/fault_bridge.py"), *args],
            stdin=subprocess.PIPE,
            stdout=self.log,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )

    def send(self, word: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(word + "\n")
        self.proc.stdin.flush()

    def kill(self) -> None:
        import os
        import signal

        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()


def test_a_misbehaving_bridge_never_stops_or_steers_hand_io(tmp_path):
    base = {"control.rate_hz": RATE, "bus.hand_id": "bridgefault", "data_dir": str(tmp_path), "bus.open_retry_s": 30}
    sysp = launch(base, services=("hand_io",), topology="router", log_dir=tmp_path / "logs")
    over = {**base, **sysp.client_overrides, "bus.listen": []}
    bridges = [Bridge(over, tmp_path / "logs" / "bridge.log")]
    client = SystemClient(client_config(sysp, base))
    states: list[tuple[float, HandState]] = []
    events: list[tuple[float, HandEvent]] = []
    targets: list[TargetsMsg] = []
    cv = threading.Condition()
    rng = np.random.default_rng(0)

    def on_state(st: HandState) -> None:
        with cv:
            states.append((time.monotonic(), st))
            cv.notify_all()
        if st.mode == "stabilize":  # a wild controller: hand-IO must clamp every one of these
            client.bus.publish("hand/command", Command(step=st.step, controller="optimizer", u=rng.uniform(-50, 50, 4).tolist()))

    def on_event(ev: HandEvent) -> None:
        with cv:
            events.append((time.monotonic(), ev))
            cv.notify_all()

    def wait_states(n: int, timeout_s: float = 20.0) -> float:
        """Until ``n`` more states arrive; their rate (states/s)."""
        with cv:
            k = len(states)
            assert cv.wait_for(lambda: len(states) >= k + n, timeout=timeout_s), f"only {len(states) - k} of {n} states"
            window = states[k + 1 : k + n]
        return (len(window) - 1) / (window[-1][0] - window[0][0])

    def wait_event(kind: str, after: float, timeout_s: float = 20.0) -> float:
        with cv:
            assert cv.wait_for(lambda: any(e.kind == kind and t > after for t, e in events), timeout=timeout_s), (
                f"no {kind} event; got {[e.kind for _, e in events]}"
            )
            return next(t for t, e in events if e.kind == kind and t > after)

    def first_state_after(t: float, timeout_s: float = 20.0) -> float:
        with cv:
            assert cv.wait_for(lambda: any(ts > t for ts, _ in states), timeout=timeout_s)
            return next(ts for ts, _ in states if ts > t)

    def status():  # type: ignore[no-untyped-def]
        return client.control(op="status")

    figures: dict = {}
    try:
        client.bus.subscribe("hand/state", on_state)
        client.bus.subscribe("hand/events", on_event)
        client.bus.subscribe("hand/raw/targets", lambda m: targets.append(m))
        raw_at: list[float] = []

        def on_raw(_m) -> None:  # type: ignore[no-untyped-def]
            with cv:
                raw_at.append(time.monotonic())
                cv.notify_all()

        client.bus.subscribe("hand/raw/sensors", on_raw)
        client.wait_up(("hand_io",), timeout_s=60)
        client.control(op="set_mode", mode="stabilize", controller="optimizer")
        before = wait_states(40)

        # one bad reading of each kind: refused, counted, reported; the loop goes on at the rate
        for word, kind, counter in (
            ("shape5", "reading:shape", "reading:shape"),
            ("nan", "decode:invalid", "dropped:hand/raw/sensors:invalid"),
            ("backwards", "reading:step_backwards", "reading:step_backwards"),
        ):
            t0 = time.monotonic()
            bridges[-1].send(word)
            t_ev = wait_event(kind, t0)
            after = wait_states(40)
            st = status()
            assert st.counters.get(counter) == 1, st.counters
            assert st.driver_present
            figures[word] = {
                "states_per_s_before": round(before, 2),
                "states_per_s_after": round(after, 2),
                "recovery_s": round(first_state_after(t_ev) - t0, 3),
            }
            assert after > 0.8 * RATE

        # a restart in place, counter at 0: detected, info read again, control resumes
        t0 = time.monotonic()
        bridges[-1].send("restart")
        wait_event("driver_restart", t0)
        after = wait_states(40)
        assert status().counters.get("driver:restart", 0) >= 1
        assert states[-1][1].step < 100  # the new counter is followed, not ignored until it passes the old one
        figures["restart"] = {"states_per_s_after": round(after, 2), "recovery_s": round(first_state_after(t0) - t0, 3)}

        # a restart that declares 5 load cells: refused naming the field, hand-IO holds and says so
        bridges[-1].send("info5")
        t_refused = wait_event("driver_refused", t0)
        st = status()
        assert not st.driver_present and "n_loadcells" in st.driver_error, st
        with cv:  # the refused bridge goes on publishing: 20 of its readings (1 s) go by unanswered
            assert cv.wait_for(lambda: sum(t > t_refused for t in raw_at) >= 20, timeout=20)
        t0 = time.monotonic()
        with cv:  # hand-IO published nothing while it held (a state in flight at the refusal aside)
            held = [ts for ts, _ in states if t_refused + 2 / RATE < ts < t0]
        assert not held
        bridges[-1].send("fix")
        wait_event("driver_restart", t0)
        after = wait_states(40)
        assert status().driver_present
        figures["info5"] = {
            "driver_error": st.driver_error,
            "held_s": round(t0 - t_refused, 3),
            "states_while_refused": len(held),
            "states_per_s_after_fix": round(after, 2),
            "recovery_s": round(first_state_after(t0) - t0, 3),
        }

        # silence: the bridge killed - an event, driver_present=false; a new bridge process: resumes
        t_kill = time.monotonic()
        bridges[-1].kill()
        t_lost = wait_event("driver_lost", t_kill)
        st = status()
        assert not st.driver_present and "driver lost" in st.driver_error
        assert st.counters.get("driver:lost") == 1
        t_new = time.monotonic()
        bridges.append(Bridge(over, tmp_path / "logs" / "bridge2.log"))
        wait_event("driver_back", t_new, timeout_s=60)
        after = wait_states(40)
        assert status().driver_present
        figures["silence"] = {
            "lost_reported_after_s": round(t_lost - t_kill, 3),
            "states_per_s_after": round(after, 2),
            "recovery_s_after_new_bridge": round(first_state_after(t_new) - t_new, 3),
        }

        # nothing outside the bridge's limits ever reached it (the fake hand's: 0.100 .. 0.140 m)
        assert targets and all(0.100 - 1e-9 <= t <= 0.140 + 1e-9 for m in targets for t in m.target_length_m)
        figures["targets_checked"] = len(targets)
        assert sysp.procs["hand_io"].poll() is None  # the same process all along
        _report("bridge_faults", figures)
    finally:
        client.close()
        for b in bridges:
            if b.proc.poll() is None:
                b.kill()
        sysp.stop()

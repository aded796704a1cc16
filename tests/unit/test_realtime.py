"""Real-time scheduling of the control path: asked only when configured, refused with a clear
word (never a service that will not start), inherited by the threads started afterwards."""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import pytest

from grasp_stabilizer.shared.contracts.config import ConfigError, build_config
from grasp_stabilizer.shared.runtime import realtime


def _in_thread(fn):  # noqa: ANN001, ANN202
    """Run ``fn`` on a fresh thread (a policy change must never leak into pytest's own thread)."""
    out: dict[str, object] = {}

    def run() -> None:
        try:
            out["value"] = fn()
        except BaseException as err:  # re-raised on the caller's thread
            out["error"] = err

    t = threading.Thread(target=run)
    t.start()
    t.join(timeout=10)
    if "error" in out:
        raise out["error"]  # type: ignore[misc]
    return out.get("value")


def test_zero_asks_for_nothing(monkeypatch):
    called = []
    monkeypatch.setattr(os, "sched_setscheduler", lambda *a: called.append(a), raising=False)
    assert realtime.enter_realtime(0, "hand_io") is False
    assert called == []


def test_out_of_range_priority_is_an_error():
    with pytest.raises(ValueError, match="1..98"):
        realtime.enter_realtime(99, "hand_io")


def test_refused_says_why_and_how_to_allow(monkeypatch):
    if not realtime.supported():
        pytest.skip("no SCHED_FIFO on this platform")

    def refuse(*_):  # noqa: ANN002
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    said: list[str] = []
    assert realtime.enter_realtime(50, "optimizer", warn=said.append) is False
    assert len(said) == 1
    assert "optimizer" in said[0] and "50" in said[0] and "CAP_SYS_NICE" in said[0] and "normal scheduling" in said[0]


def test_unsupported_platform_says_so(monkeypatch):
    monkeypatch.setattr(realtime, "supported", lambda: False)
    said: list[str] = []
    assert realtime.enter_realtime(10, "router", warn=said.append) is False
    assert "no SCHED_FIFO" in said[0]


def test_priority_is_taken_and_inherited_by_threads_started_after():
    if not realtime.supported():
        pytest.skip("no SCHED_FIFO on this platform")

    def body() -> tuple[bool, int, int]:
        said: list[str] = []
        took = realtime.enter_realtime(7, "test", warn=said.append, whole_process=False)
        if not took:
            return False, 0, 0
        child = _in_thread(realtime.current_priority)
        return True, realtime.current_priority(), int(child)  # type: ignore[arg-type]

    took, mine, child = _in_thread(body)  # type: ignore[misc]
    if not took:
        pytest.skip("this user may not use SCHED_FIFO (no CAP_SYS_NICE, rtprio limit 0)")
    assert (mine, child) == (7, 7)
    assert realtime.current_priority() == 0  # pytest's thread never changed


def test_config_bounds():
    assert build_config().control.realtime_priority == 0  # off unless asked
    assert build_config(overrides={"control.realtime_priority": 50}).control.realtime_priority == 50
    with pytest.raises(ConfigError):
        build_config(overrides={"control.realtime_priority": 99})


def test_router_refuses_a_priority_out_of_range():
    r = subprocess.run(
        [sys.executable, "-m", "grasp_stabilizer.shared.runtime.router", "--realtime-priority", "99"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert "--realtime-priority is 0..98" in r.stderr


def test_whole_process_takes_the_threads_started_before():
    if not realtime.supported():
        pytest.skip("no SCHED_FIFO on this platform")
    code = (
        "import os, threading, time\n"
        "from grasp_stabilizer.shared.runtime import realtime\n"
        "ev = threading.Event(); t = threading.Thread(target=ev.wait); t.start()  # a thread from before\n"
        "took = realtime.enter_realtime(5, 'test', warn=lambda m: None)\n"
        "pol = {os.sched_getscheduler(int(x)) for x in os.listdir('/proc/self/task')}\n"
        "ev.set(); t.join()\n"
        "print(took, sorted(pol) == [os.SCHED_FIFO])\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    took, all_fifo = r.stdout.split()
    if took != "True":
        pytest.skip("this user may not use SCHED_FIFO (no CAP_SYS_NICE, rtprio limit 0)")
    assert all_fifo == "True"

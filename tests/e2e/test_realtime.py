"""The control path at a real-time priority, as deployed (services as processes behind a router):
every thread of hand-IO, the optimizer and the router runs at ``SCHED_FIFO`` - zenoh's own threads
included, since they inherit it - while the simulated hand and the trainer stay at normal
scheduling; and the real-time loop closes."""

from __future__ import annotations

import os
import threading
from pathlib import Path

import pytest

from grasp_stabilizer.apps.system import SystemClient, client_config, launch
from grasp_stabilizer.lab.bench.system import measure_stabilized
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.model.predictive_model import ModelHeader
from grasp_stabilizer.shared.model.torch_model import save_model
from grasp_stabilizer.shared.runtime import realtime
from tests.conftest import random_model

PRIO = 20
SERVICES = ("sim_hand", "hand_io", "trainer", "optimizer")


def _may_use_fifo() -> bool:
    out: list[bool] = []
    t = threading.Thread(target=lambda: out.append(realtime.enter_realtime(1, "probe", warn=lambda _: None, whole_process=False)))
    t.start()
    t.join()
    return bool(out and out[0])


def _policies(pid: int) -> dict[int, tuple[int, int]]:
    """(policy, priority) of every thread of a process."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            out[int(tid)] = (os.sched_getscheduler(int(tid)), os.sched_getparam(int(tid)).sched_priority)
        except OSError:  # a thread that ended meanwhile
            pass
    return out


@pytest.mark.skipif(not realtime.supported(), reason="no SCHED_FIFO on this platform")
def test_control_path_runs_real_time_and_the_loop_closes(tmp_path: Path):
    if not _may_use_fifo():
        pytest.skip("this user may not use SCHED_FIFO (no CAP_SYS_NICE, rtprio limit 0)")
    base = {
        "control.rate_hz": 20.0,
        "sim_hand.clock": "realtime",
        "data_dir": str(tmp_path),
        "bus.hand_id": "rt1",
        "control.realtime_priority": PRIO,
    }
    cfg = build_config(overrides=base)
    save_model(tmp_path / "models" / "rt.safetensors", random_model(cfg), ModelHeader.from_config(cfg, version="rt"))
    with launch(base, services=SERVICES, topology="router", log_dir=tmp_path / "logs") as sysp:
        client = SystemClient(client_config(sysp, base))
        try:
            client.wait_up(SERVICES)
            client.wait_model("rt")
            for name in ("router", "hand_io", "optimizer"):
                pol = _policies(sysp.procs[name].pid)
                assert len(pol) > 3, f"{name}: expected zenoh's threads too, got {len(pol)} threads"
                assert set(pol.values()) == {(os.SCHED_FIFO, PRIO)}, f"{name}: threads not all at FIFO {PRIO}: {pol}"
            for name in ("sim_hand", "trainer"):  # heavy work never at it
                pol = _policies(sysp.procs[name].pid)
                assert {p for p, _ in pol.values()} == {os.SCHED_OTHER}, f"{name}: {pol}"
            rep = measure_stabilized(client, 40, timeout_s=60)
            assert rep["steps"] >= 40
            assert rep["commands_accepted"] >= 30  # the optimizer's commands reach the hand in real time
            log = (tmp_path / "logs" / "hand_io.log").read_text()
            assert f"real-time priority {PRIO} (SCHED_FIFO)" in log
        finally:
            client.close()

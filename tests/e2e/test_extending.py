"""docs/extending.md's recipes, done exactly as written: a controller and a task in one plug-in
module (tests/plugins/toy.py) named in the config, run through the experiment harness in quick
mode over the services as deployed; and a hand: the example bridge's one file, served on the bus."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from grasp_stabilizer.apps.system import SystemClient, client_config, launch
from grasp_stabilizer.lab.experiment import make_plan, run_experiment
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.contracts.msgs import HandState

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def clean_registries():
    """A plug-in registers into process-wide registries: put them back as they were, so that no
    later test in this process sees the toy controller or task."""
    import sys

    from grasp_stabilizer.services.sim_hand import tasks
    from grasp_stabilizer.shared.contracts import controllers

    saved = dict(controllers.REGISTRY), dict(tasks.TASKS)
    yield
    controllers.REGISTRY.clear()
    controllers.REGISTRY.update(saved[0])
    tasks.TASKS.clear()
    tasks.TASKS.update(saved[1])
    sys.modules.pop("tests.plugins.toy", None)  # imported again (and registered again) by the next test that asks


def test_a_plugin_controller_and_task_run_through_the_experiment_harness(tmp_path, clean_registries):
    base = {"plugins": ["tests.plugins.toy"], "bus.hand_id": "extending"}
    cfg = build_config(overrides=base)  # loads the plug-in here too: this process knows its names
    plan = make_plan(
        "tap", trials=1, seconds=3.0, seed=0, conditions="none,squeeze,squeeze:4,reactive", quick=True, tool={"plate_gap_m": 0.03}
    )
    res = run_experiment(plan, cfg, tmp_path / "cache", log=lambda *_: None)
    rows = res["experiments"]["tap"]["conditions"]
    assert set(rows) == {"none", "squeeze", "squeeze:4", "reactive"}
    for cond, (row,) in rows.items():
        assert row["error"] is None, (cond, row["error"])
    # the toy controller really commanded: 2 mm tighter throughout, where feedforward held u = 0
    assert res["experiments"]["tap"]["task"]["name"] == "tap"
    assert res["experiments"]["tap"]["tool"]["plate_gap_m"] == 0.03  # the task's own tool parameter reached the simulator
    series = res["experiments"]["tap"]["series"]
    assert series["squeeze"][0]["l_eval_ma"][-1] != series["none"][0]["l_eval_ma"][-1]
    assert rows["squeeze"][0]["tool_slide_mm"] != rows["none"][0]["tool_slide_mm"]
    # its settings reached it: squeeze:4 (controllers.squeeze.squeeze_mm = 4) pulls harder than the default 2 mm
    assert rows["squeeze:4"][0]["mean_tension_n"] > rows["squeeze"][0]["mean_tension_n"] > rows["none"][0]["mean_tension_n"]


def test_a_hand_is_one_driver_file_served_by_the_kit(tmp_path):
    base = {"bus.hand_id": "onefile", "control.rate_hz": 20.0, "bus.open_retry_s": 30}
    sysp = launch(base, services=("hand_io",), topology="router", log_dir=tmp_path / "logs")
    sets = [a for k, v in {**base, **sysp.client_overrides}.items() for a in ("--set", f"{k}={json.dumps(v)}")]
    bridge = subprocess.Popen(
        [sys.executable, str(ROOT / "examples/fake_serial_bridge.py"), *sets],
        start_new_session=True,
        stdout=open(tmp_path / "logs" / "bridge.log", "w"),
        stderr=subprocess.STDOUT,
    )
    client = SystemClient(client_config(sysp, base))
    try:
        client.wait_up(("hand_io",), timeout_s=60)
        got: list[HandState] = []
        ev = threading.Event()
        client.bus.subscribe("hand/state", lambda s: (got.append(s), len(got) >= 5 and ev.set()))
        assert ev.wait(20)
        st = client.control(op="status")
        assert st.driver == "fake-serial" and st.driver_present
    finally:
        client.close()
        os.killpg(bridge.pid, signal.SIGINT)
        bridge.wait(timeout=20)
        sysp.stop()

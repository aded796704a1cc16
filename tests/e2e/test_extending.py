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
from tests.conftest import SOURCE_TREE

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.xdist_group(SOURCE_TREE)  # reads or writes the source tree while it runs (tests/conftest.py)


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


IN_TREE_CONTROLLER = '''"""A controller added in-tree by one file (tests/e2e/test_extending.py writes it, runs it, removes it)."""

from __future__ import annotations

import time

import numpy as np

from grasp_stabilizer.services.optimizer.engine.core import StepResult
from grasp_stabilizer.shared.contracts.controllers import ControllerSpec

CONTROLLER = ControllerSpec(
    name="one-file-squeeze",
    impl="OneFileSqueeze",
    summary="1.5 mm tighter than the grasp, throughout; no model",
    needs_model=False,
    conditions={"one-file-squeeze": None},
)


class OneFileSqueeze:
    """1.5 mm tighter than the grasp posture on every channel the hand has."""

    def __init__(self, cfg):
        self.m = cfg.hand.n_muscles

    def reset(self):
        pass

    def step(self, s_t, i_t, s_keep, u_sent=None):
        return StepResult.model_free(np.full(self.m, -0.15), time.perf_counter())
'''


def _git_status() -> list[str] | None:
    try:
        r = subprocess.run(["git", "status", "--porcelain", "--untracked-files=all"], cwd=ROOT, capture_output=True, text=True)
    except FileNotFoundError:
        return None
    return sorted(r.stdout.splitlines()) if r.returncode == 0 else None


def test_an_in_tree_controller_is_one_file_and_nothing_else(tmp_path):
    """docs/extending.md's in-tree recipe: one file in services/optimizer/controllers/, nothing
    else touched, and every process knows it: the experiment runs it over the services."""
    before = _git_status()
    if before is None:
        pytest.skip("not a git checkout: cannot show that nothing else changed")
    path = ROOT / "services" / "optimizer" / "controllers" / "one_file_squeeze.py"
    assert not path.exists()
    path.write_text(IN_TREE_CONTROLLER)
    try:
        assert _git_status() == sorted(before + [f"?? {path.relative_to(ROOT).as_posix()}"])
        out = tmp_path / "r.json"
        cmd = [sys.executable, "-m", "grasp_stabilizer.apps.cli", "experiment", "hammer", "--quick", "--seconds", "2"]
        cmd += ["--conditions", "none,one-file-squeeze", "--cache", str(tmp_path / "cache"), "--json", str(out)]
        cmd += ["--doc", str(tmp_path / "r.md"), "--plots", str(tmp_path / "plots")]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-3000:]
        rows = json.loads(out.read_text())["experiments"]["hammer"]["conditions"]
        assert all(row["error"] is None for rs in rows.values() for row in rs), rows
        assert rows["one-file-squeeze"][0]["mean_tension_n"] > rows["none"][0]["mean_tension_n"]  # it really squeezed
    finally:
        path.unlink()
    assert _git_status() == before

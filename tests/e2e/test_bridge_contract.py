"""A bridge written from docs/bridge.md alone (tests/e2e/contract_bridge.py: plain zenoh + msgpack,
no project imports) carries the whole workflow of a real hand: collect -> train -> stabilize, with
no simulator on the bus, through the router, in real time. The guide is kept true by this test."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np

from grasp_stabilizer.apps.system import SystemClient, client_config, launch
from grasp_stabilizer.shared.contracts.msgs import HandState

ROOT = Path(__file__).resolve().parents[2]
RATE = 50.0


def test_a_bridge_from_the_documented_contract_runs_collect_train_stabilize(tmp_path):
    src = (ROOT / "tests/e2e/contract_bridge.py").read_text()
    assert (
        "from shared" not in src and "import grasp_stabilizer.shared" not in src and "services" not in src
    )  # the contract alone
    base = {
        "control.rate_hz": RATE,
        "bus.hand_id": "contract",
        "data_dir": str(tmp_path),
        "train.epochs": 10,
        "bus.open_retry_s": 30,
    }
    sysp = launch(
        base, services=("hand_io", "search_collector", "trainer", "optimizer"), topology="router", log_dir=tmp_path / "logs"
    )
    ep = sysp.client_overrides["bus.connect"][0]
    bridge = subprocess.Popen(
        [sys.executable, str(ROOT / "tests/e2e/contract_bridge.py"), ep, "contract", str(RATE)],
        stdout=open(tmp_path / "logs" / "bridge.log", "w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    client = SystemClient(client_config(sysp, base))
    try:
        client.wait_up(("hand_io", "search_collector", "trainer", "optimizer"), timeout_s=90)
        assert not client.has_simulator()
        ds = client.collect(300, seed=4, dataset_id="contract")
        st = client.control(op="status")
        assert st.driver == "contract" and st.driver_present and st.mode == "hold"
        assert st.u_applied == [0.0] * 4  # collect left the hand at its grasp posture
        # ... and the hand sits there: hold keeps sending the grasp posture's targets
        got: list[HandState] = []
        ev = threading.Event()
        sub = client.bus.subscribe("hand/state", lambda s: (got.append(s), len(got) >= 3 and ev.set()))
        assert ev.wait(10)
        sub.undeclare()
        assert all(s.u_applied == [0.0] * 4 for s in got)

        version = client.train([ds], epochs=10)
        client.wait_model(version)
        sets = [a for k, v in {**base, **sysp.client_overrides}.items() for a in ("--set", f"{k}={json.dumps(v)}")]
        r = subprocess.run(
            [sys.executable, "-m", "grasp_stabilizer.apps.cli", "stabilize", "--seconds", "4", *sets],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode == 0, r.stderr + r.stdout
        assert "no simulator on the bus" in r.stderr  # said to the operator; stdout stays the JSON
        out = json.loads(r.stdout)
        assert out["hand"] == "real" and out["steps"] == 4 * RATE + 1
        assert out["model_versions"] == [version]
        assert out["counters"]["accepted"] >= out["steps"] - 5  # the optimizer answered (nearly) every state
        assert np.isfinite(out["l_eval_ma_0s"]) and out["mean_tension_n"] > 0
        assert client.control(op="status").mode == "hold"
    finally:
        client.close()
        os.killpg(bridge.pid, signal.SIGINT)
        bridge.wait(timeout=20)
        sysp.stop()

"""Monitoring: a short run over real Zenoh recorded by two services into one recording, merged,
and read back - the expected entities, one row per control step for the state."""

from __future__ import annotations

import threading

from grasp_stabilizer.apps.plots import read_recording
from grasp_stabilizer.shared.contracts.msgs import Command, ControlRequest, HandState
from grasp_stabilizer.shared.monitor import merge_parts, new_recording_id
from tests.conftest import start_process_group, stop_process_group
from tests.integration.conftest import start_hand


def _rows_by_entity(path):
    return {entity: [step for step, _ in rows] for entity, rows in read_recording(path).items()}


def test_a_run_is_recorded_into_one_rrd_with_a_row_per_step(tmp_path):
    rrd = tmp_path / "run.rrd"
    client, close = start_hand({"monitor.sink": "file", "monitor.path": str(rrd), "monitor.recording_id": new_recording_id()})
    seen: list[int] = []
    enough = threading.Event()

    def on_state(st: HandState) -> None:
        if st.mode == "stabilize" and not enough.is_set():
            seen.append(st.step)
            client.publish("hand/command", Command(step=st.step, controller="test", u=[-0.1] * 4))
            if len(seen) >= 25:
                enough.set()

    try:
        client.subscribe("hand/state", on_state)
        client.query("hand/control", ControlRequest(op="capture_keep", keep_s=0.4), timeout_s=30)
        client.query("hand/control", ControlRequest(op="set_mode", mode="stabilize", controller="test"))
        assert enough.wait(30)
        client.query("hand/control", ControlRequest(op="set_mode", mode="hold"))
    finally:
        close()
    merge_parts(rrd)
    assert rrd.exists() and not list(tmp_path.glob("run.*.rrd"))
    rows = _rows_by_entity(rrd)
    for entity in (
        "/hand/F",
        "/hand/C",
        "/hand/l",
        "/hand/l_dot",
        "/command/u",
        "/keep/C",
        "/loss/L_eval",
        "/sim/hand/boxes",
        "/sim/hand/capsules",
        "/sim/tool/capsules",
        "/sim/tool/boxes",
        "/sim/contact_forces",
        "/truth/tool_slide_mm",
        "/events",
    ):
        assert entity in rows, f"{entity} missing; recorded: {sorted(rows)}"
    state_steps = rows["/hand/C"]
    assert len(state_steps) == len(set(state_steps))  # one row per control step
    assert state_steps == list(range(state_steps[0], state_steps[0] + len(state_steps)))
    assert set(seen) <= set(state_steps)
    assert len(rows["/command/u"]) == len(state_steps)
    assert set(rows["/sim/tool/capsules"]) & set(seen)  # the 3D scene on the same step timeline (at <= 10 Hz)

    from grasp_stabilizer.apps.plots import plot_recording  # the still picture reads the same file

    png = plot_recording(rrd, tmp_path / "r.png", last_steps=30)
    assert png.stat().st_size > 10_000


def test_a_viewer_that_comes_up_later_is_attached_and_gets_the_blueprint_again(monkeypatch):
    import subprocess
    import sys
    import time
    from pathlib import Path

    import grasp_stabilizer.shared.monitor as monitor
    from grasp_stabilizer.apps.system import free_port
    from grasp_stabilizer.shared.monitor import Monitor, MonitorConfig

    monkeypatch.setattr(monitor, "VIEWER_RETRY_S", 0.05)
    port = free_port()
    m = Monitor(MonitorConfig(sink="grpc", url=f"rerun+http://127.0.0.1:{port}/proxy"), "x")
    sent = []
    m.submit(lambda rr, rec: sent.append("blueprint"), sticky=True)
    m.scalars("a", [0.0], 0)
    # the viewer comes up: a real Rerun gRPC server (the viewer's proxy), started after the service
    srv = start_process_group(
        [str(Path(sys.executable).with_name("rerun")), "--serve-grpc", "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 60
        k = 1
        while not m.attached_late and time.monotonic() < deadline:
            m.scalars("a", [float(k)], k)
            k += 1
            time.sleep(0.01)
        assert m.attached_late, "the monitor never attached to the viewer that came up"
        m.close()
    finally:
        stop_process_group(srv)  # the script and the server it started
    assert sent == ["blueprint"]  # dropped while the viewer was down, sent again on attach
    assert m.dropped >= 1 and m.logged >= 1

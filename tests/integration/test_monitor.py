"""Monitoring: a short run over real Zenoh recorded by two services into one recording, merged,
and read back - the expected entities, one row per control step for the state."""

from __future__ import annotations

import threading
import warnings

import numpy as np
import pytest

from shared.bus import ZenohBus
from shared.config import build_config
from shared.monitor import merge_parts, new_recording_id
from shared.msgs import Command, ControlRequest, HandState
from services.hand_io import node as hand_io
from services.sim_hand import node as sim_hand
from services.system import free_port


def _rows_by_entity(path):
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for chunk in RrdReader(str(path)).stream().to_chunks():
            if chunk.is_static:
                continue
            batch = chunk.to_record_batch()
            steps = batch.column("step").to_pylist() if "step" in batch.schema.names else [None] * chunk.num_rows
            out.setdefault(str(chunk.entity_path), []).extend(steps)
    return out


def test_a_run_is_recorded_into_one_rrd_with_a_row_per_step(tmp_path):
    rrd = tmp_path / "run.rrd"
    eps = [f"tcp/127.0.0.1:{free_port()}" for _ in range(3)]
    hid = f"mon{free_port()}"
    rid = new_recording_id()

    def cfg(k):
        return build_config(overrides={"bus.listen": [eps[k]], "bus.connect": [e for j, e in enumerate(eps) if j != k],
                                       "bus.hand_id": hid, "monitor.sink": "file", "monitor.path": str(rrd), "monitor.recording_id": rid})

    stop = threading.Event()
    buses = [ZenohBus(cfg(k).bus) for k in range(3)]
    closers = [sim_hand.start(buses[0], cfg(0), stop)]
    buses[0].declare_alive("driver")
    closers.append(hand_io.start(buses[1], cfg(1), stop))
    buses[1].declare_alive("hand_io")
    client = buses[2]
    seen: list[int] = []
    enough = threading.Event()

    def on_state(st: HandState) -> None:
        if st.mode == "stabilize" and not enough.is_set():
            seen.append(st.step)
            client.publish("hand/command", Command(step=st.step, controller="test", u=[-0.1] * 4))
            if len(seen) >= 25:
                enough.set()

    try:
        client.wait_alive(["hand_io", "driver"], 20)
        client.subscribe("hand/state", on_state)
        client.query("hand/control", ControlRequest(op="capture_keep", keep_s=0.4), timeout_s=30)
        client.query("hand/control", ControlRequest(op="set_mode", mode="stabilize", controller="test"))
        assert enough.wait(30)
        client.query("hand/control", ControlRequest(op="set_mode", mode="hold"))
    finally:
        stop.set()
        for c in reversed(closers):
            c()  # closing a service flushes its monitor
        for b in buses:
            b.close()
    merge_parts(rrd)
    assert rrd.exists() and not list(tmp_path.glob("run.*.rrd"))
    rows = _rows_by_entity(rrd)
    for entity in ("/hand/F", "/hand/C", "/hand/l", "/hand/l_dot", "/command/u", "/keep/C", "/loss/L_eval",
                   "/sim/boxes", "/sim/capsules", "/sim/contact_forces", "/truth/tool_slide_mm", "/events"):
        assert entity in rows, f"{entity} missing; recorded: {sorted(rows)}"
    state_steps = rows["/hand/C"]
    assert len(state_steps) == len(set(state_steps))  # one row per control step
    assert state_steps == list(range(state_steps[0], state_steps[0] + len(state_steps)))
    assert set(seen) <= set(state_steps)
    assert len(rows["/command/u"]) == len(state_steps)
    assert set(rows["/sim/boxes"]) & set(seen)  # the 3D scene on the same step timeline (at <= 10 Hz)

    from services.plots import plot_recording

    png = plot_recording(rrd, tmp_path / "r.png", last_steps=30)
    assert png.stat().st_size > 10_000

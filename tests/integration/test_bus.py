"""The bus over real Zenoh: every message type round-trips, queryables answer, bad payloads are
dropped and counted, liveliness tokens come and go with their service."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from grasp_stabilizer.shared.contracts import msgs
from grasp_stabilizer.shared.contracts.keys import TABLE
from grasp_stabilizer.shared.runtime.bus import BusError

F4 = [0.1, -0.2, 0.3, 0.0]

EXAMPLES: dict[type, msgs.Message] = {
    msgs.RawSensorsMsg: msgs.RawSensorsMsg(
        step=1, episode=2, hand_time_s=0.2, muscle_length_m=F4, muscle_velocity_m_s=F4, muscle_tension_n=F4, loadcell_n=[1.0] * 9
    ),
    msgs.TargetsMsg: msgs.TargetsMsg(step=1, target_length_m=F4),
    msgs.InfoQuery: msgs.InfoQuery(),
    msgs.DriverInfo: msgs.DriverInfo(
        driver="sim",
        min_length_m=F4,
        max_length_m=F4,
        max_tension_n=F4,
        n_loadcells=9,
        rate_hz=5.0,
        clock="lockstep",
        grasp_posture_m=F4,
        step=3,
    ),
    msgs.HandState: msgs.HandState(
        step=4, hand_time_s=0.8, s=[0.5] * 13, i=[9.0] * 8, u_applied=F4, mode="stabilize", s_keep=[0.5] * 13, keep_id=1
    ),
    msgs.Command: msgs.Command(step=4, controller="optimizer", u=F4, model_version="m1"),
    msgs.ControlRequest: msgs.ControlRequest(op="set_mode", mode="search", controller="search_collector"),
    msgs.ControlReply: msgs.ControlReply(ok=True, mode="search", controller="search_collector", step=4, counters={"accepted": 3}),
    msgs.HandEvent: msgs.HandEvent(step=4, kind="watchdog", detail="quiet"),
    msgs.ReflexRecord: msgs.ReflexRecord(
        step=4, reading=40, at_s=1767000000.5, reflex_mm=1.5, source="hand_io", shortfall_n=12.0
    ),
    msgs.SimRequest: msgs.SimRequest(op="reset", task="broom", seed=3, tool={"mass_kg": 0.5}),
    msgs.SimReply: msgs.SimReply(ok=True, step=4, task="broom", tool_slide_mm=1.5, released_at_s=None),
    msgs.SimTruth: msgs.SimTruth(step=4, episode=1, tool_slide_mm=-2.5, tool_rot_deg=3.0, released_at_s=12.5),
    msgs.ArmPlan: msgs.ArmPlan(
        step=4, episode=1, hand_time_s=0.8, period_s=0.2, features=["amplitude_m", "offset_m"], values=[0.08, 0.02, 0.0, 0.0]
    ),
    msgs.CollectRequest: msgs.CollectRequest(steps=10, mode="constant", seed=1),
    msgs.CollectReply: msgs.CollectReply(ok=True, dataset_id="ds1"),
    msgs.Progress: msgs.Progress(job="ds1", done=5, total=10, train_loss=0.1, test_loss=0.2),
    msgs.DatasetQuery: msgs.DatasetQuery(dataset_id="ds1"),
    msgs.DatasetReply: msgs.DatasetReply(ok=True, ids=["ds1"], rows=3, parquet=b"\x00\x01PAR1"),
    msgs.TrainRequest: msgs.TrainRequest(dataset_ids=["ds1", "ds2"], epochs=3),
    msgs.TrainReply: msgs.TrainReply(ok=True, run_id="m1"),
    msgs.FinetuneRequest: msgs.FinetuneRequest(base_version="m1", s=[[0.5] * 13] * 3, i=[[9.0] * 8] * 3, u=[F4] * 3, seed=2),
    msgs.FinetuneReply: msgs.FinetuneReply(
        ok=True, accepted=True, version="m1+a1", artifact=b"\x08" * 100, base_error=0.02, new_error=0.01, seconds=0.4
    ),
    msgs.ModelAnnouncement: msgs.ModelAnnouncement(version="m1", data_id="ds1", test_loss=0.01),
    msgs.ModelQuery: msgs.ModelQuery(version="latest"),
    msgs.ModelReply: msgs.ModelReply(ok=True, version="m1", artifact=b"\x08" * 1000),
    msgs.OptimizerQuery: msgs.OptimizerQuery(),
    msgs.OptimizerControl: msgs.OptimizerControl(algorithm="mppi", model_version="m1", seed=3),
    msgs.OptimizerReply: msgs.OptimizerReply(model_version="m1", steps=3),
    msgs.OptimizerStats: msgs.OptimizerStats(step=4, latency_ms=0.5, opt_ms=0.4, l_opt=1.2, model_version="m1"),
    msgs.GripForecast: msgs.GripForecast(
        step=4,
        hand_time_s=0.8,
        period_s=0.2,
        model_version="m1",
        quantities=["cop_along_mm", "net_x_n", "net_z_n", "tilt_x_nm", "tilt_z_nm"],
        values=[1.0, 0.5, -0.5, 0.01, 0.02] * 2,
        deviation=[0.5, -0.5, 0.01, 0.02] * 2,
        band=[-1.0, 1.0] * 4,
        margin=0.5,
        holds=True,
    ),
}


def test_examples_cover_every_message_type():
    assert set(EXAMPLES) == set(msgs.ALL_MESSAGES)


@pytest.mark.parametrize("name", [n for n, k in TABLE.items() if k.kind == "pub"])
def test_every_published_type_round_trips(bus_pair, name):
    a, b, *_ = bus_pair
    got: list = []
    ev = threading.Event()
    b.subscribe(name, lambda m: (got.append(m), ev.set()))
    b.declare_alive("listener")  # declared after the subscriber: when a sees it, the subscriber is known
    a.wait_alive(["listener"], timeout_s=10)
    sample = EXAMPLES[TABLE[name].msg]
    a.publish(name, sample)
    assert ev.wait(10) and got == [sample]


@pytest.mark.parametrize("name", [n for n, k in TABLE.items() if k.kind == "query"])
def test_every_queryable_answers_with_its_reply_type(bus_pair, name):
    a, b, *_ = bus_pair
    spec = TABLE[name]
    seen = []
    a.queryable(name, lambda req: (seen.append(req), EXAMPLES[spec.reply])[1])
    a.declare_alive("server")
    b.wait_alive(["server"], timeout_s=10)
    reply = b.query(name, EXAMPLES[spec.msg], timeout_s=5)
    assert reply == EXAMPLES[spec.reply] and seen == [EXAMPLES[spec.msg]]


def test_a_failing_handler_answers_with_an_error_not_a_timeout(bus_pair):
    a, b, *_ = bus_pair

    def boom(req):
        raise RuntimeError("kaput")

    a.queryable("train", boom)
    a.declare_alive("server")
    b.wait_alive(["server"], timeout_s=10)
    t0 = time.monotonic()
    with pytest.raises(BusError, match=r"train answered with an error after 0\.\d\d s: RuntimeError: kaput"):
        b.query("train", EXAMPLES[msgs.TrainRequest], timeout_s=30)
    assert time.monotonic() - t0 < 10  # at once, not after the time-out


def test_a_query_nobody_serves_says_so_at_once_with_the_owner(bus_pair):
    _, b, *_ = bus_pair
    t0 = time.monotonic()
    with pytest.raises(BusError, match=r"no reply on sim/control after \d+\.\d\d s: nothing serves it \(is sim_hand up"):
        b.query("sim/control", EXAMPLES[msgs.SimRequest], timeout_s=30)
    assert time.monotonic() - t0 < 10
    with pytest.raises(
        BusError, match=r"services not up within 0.3 s: nobody \(waited for the liveliness token grasp/.*/alive/nobody; x.y sets"
    ):
        b.wait_alive(["nobody"], timeout_s=0.3, setting="x.y")


def test_malformed_and_wrong_schema_payloads_are_dropped_and_counted(bus_pair):
    a, b, *_ = bus_pair
    good = threading.Event()
    got: list = []
    drops: list = []
    b.on_drop(lambda name, reason, detail: drops.append((name, reason)))
    b.subscribe("hand/command", lambda m: (got.append(m), good.set()))
    b.declare_alive("listener")
    a.wait_alive(["listener"], timeout_s=10)
    from grasp_stabilizer.shared.contracts.codec import encode

    for _ in range(3):
        a.publish_raw("hand/command", b"\x00garbage")
        a.publish_raw("hand/command", encode(EXAMPLES[msgs.HandState]))  # a state on the command key
    a.publish("hand/command", EXAMPLES[msgs.Command])  # same link, same order: it arrives last
    assert good.wait(10)
    assert got == [EXAMPLES[msgs.Command]]
    assert b.dropped[("hand/command", "malformed")] == 3 and b.dropped[("hand/command", "schema")] == 3
    assert drops == [("hand/command", "malformed"), ("hand/command", "schema")]  # reported once per kind


def test_a_newer_minor_is_read_and_counted_and_a_newer_major_refused_over_zenoh(bus_pair):
    from typing import ClassVar

    from pydantic import Field

    from grasp_stabilizer.shared.contracts.codec import encode

    class CommandNextMinor(msgs.Command):
        MINOR: ClassVar[int] = msgs.Command.MINOR + 1
        urgency: float = Field(0.0, description="A field of a later release.")

    class CommandNextMajor(msgs.Command):
        SCHEMA: ClassVar[str] = "grasp.Command/2"

    a, b, *_ = bus_pair
    cmd = EXAMPLES[msgs.Command]
    got: list = []
    done = threading.Event()
    drops: list = []
    b.on_drop(lambda name, reason, detail: drops.append((name, reason, detail)))
    b.subscribe("hand/command", lambda m: (got.append(m), len(got) == 3 and done.set()))
    b.declare_alive("listener")
    a.wait_alive(["listener"], timeout_s=10)
    a.publish_raw("hand/command", encode(CommandNextMinor(**cmd.model_dump(), urgency=1.0)))
    a.publish_raw("hand/command", encode(CommandNextMajor(**cmd.model_dump())))
    a.publish_raw("hand/command", encode(CommandNextMinor(**cmd.model_dump(), urgency=2.0)))
    a.publish("hand/command", cmd)  # same link, same order: it arrives last
    assert done.wait(10)
    assert got == [cmd, cmd, cmd]
    assert b.counters() == {"ignored_field:hand/command:urgency": 2, "dropped:hand/command:newer_major": 1}
    assert [d[:2] for d in drops] == [("hand/command", "newer_major")]
    assert "grasp.Command/2" in drops[0][2] and "grasp.Command/1.0" in drops[0][2] and "upgrade this service" in drops[0][2]


def test_liveliness_token_appears_and_disappears_with_its_service(bus_pair, tmp_path):
    a, _, ep, hand = bus_pair
    events: list = []
    up, down = threading.Event(), threading.Event()

    def on(service, alive):
        if service == "search_collector":
            events.append(alive)
            (up if alive else down).set()

    a.watch_alive(on)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "grasp_stabilizer.services.search_collector",
            "--set",
            f'bus.connect=["{ep}"]',
            "--set",
            f'bus.hand_id="{hand}"',
            "--set",
            f'data_dir="{tmp_path}"',
        ],
        # to a file: a pipe nobody reads fills up and blocks the service's writes (and its shutdown)
        stdout=open(tmp_path / "collector.log", "w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        assert up.wait(30), "token never appeared"
        assert "search_collector" in a.alive()
        os.killpg(proc.pid, signal.SIGINT)
        assert down.wait(30), "token never went away; its log: " + (tmp_path / "collector.log").read_text()[-2000:]
        assert proc.wait(timeout=15) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert events[:2] == [True, False]

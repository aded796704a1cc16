"""The simulated arm that listens to the grip forecast, over real Zenoh: a forecast on
``grip/forecast`` that says the grip will not hold slows the next strokes (``sim/truth``'s
stroke_scale and the arm's plan say so), and an arm that does not listen ignores it."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.contracts.holding import NAMES
from grasp_stabilizer.shared.contracts.msgs import (
    ArmPlan,
    Command,
    ControlRequest,
    GripForecast,
    HandState,
    SimRequest,
    SimTruth,
)
from tests.integration.conftest import start_hand


@pytest.fixture(scope="module")
def hand():
    bus, close = start_hand()
    try:
        yield bus
    finally:
        close()


def _warning(step: int) -> GripForecast:
    q = len(NAMES)
    return GripForecast(
        step=step,
        hand_time_s=0.0,
        period_s=0.05,
        model_version="test",
        quantities=list(NAMES),
        values=[0.0] * q,
        deviation=[0.0] * (q - 1),
        band=[-1.0, 1.0] * (q - 1),
        margin=2.0,
        holds=False,
    )


def _strokes_with_warnings(bus, listens: bool, steps: int = 70) -> tuple[list[float], list[float]]:
    """Every state answered by a controller that holds the grasp (u = 0), and after it a forecast
    that warns; (stroke_scale per step, planned amplitude per step) from the task's start."""
    tool = {"amplitude_jitter": 0.0, "tempo_jitter": 0.0, "arm_listens": 1.0 if listens else 0.0}
    rep = bus.query("sim/control", SimRequest(op="reset", task="hammer", seed=5, tool=tool), timeout_s=60)
    assert rep.ok, rep.error
    first = 10**9  # the task's first step, once known
    scales: dict[int, float] = {}
    amps: dict[int, float] = {}
    done = threading.Event()

    def on_state(st: HandState) -> None:
        if st.mode == "stabilize":
            bus.publish("hand/command", Command(step=st.step, controller="test", u=[0.0] * len(st.u_applied)))
            bus.publish("grip/forecast", _warning(st.step))

    def on_truth(t: SimTruth) -> None:
        if t.step >= first:
            scales[t.step] = t.stroke_scale
            if len(scales) >= steps:
                done.set()

    def on_plan(p: ArmPlan) -> None:
        amps[p.step] = p.values[p.features.index("amplitude_m")]

    subs = [bus.subscribe("hand/state", on_state), bus.subscribe("sim/truth", on_truth), bus.subscribe("arm/plan", on_plan)]
    try:
        assert bus.query("hand/control", ControlRequest(op="capture_keep", keep_s=0.2), timeout_s=30).ok
        first = bus.query("sim/control", SimRequest(op="truth")).step + 1
        assert bus.query("sim/control", SimRequest(op="start_task", at_step=first)).ok
        assert bus.query("hand/control", ControlRequest(op="set_mode", mode="stabilize", controller="test")).ok
        assert done.wait(60), f"{len(scales)} of {steps} readings"
    finally:
        bus.query("hand/control", ControlRequest(op="set_mode", mode="hold"))
        for s in subs:
            s.undeclare()
    ks = sorted(scales)[:steps]
    return [scales[k] for k in ks], [amps.get(k, float("nan")) for k in ks]


def test_an_arm_that_listens_slows_its_next_strokes_when_the_forecast_warns(hand):
    cfg = build_config()
    per_stroke = round(cfg.control.rate_hz * 1.0)  # the hammer's stroke is 1 s (no jitter here)
    lis = cfg.sim_hand.listening
    scales, amps = _strokes_with_warnings(hand, listens=True, steps=per_stroke * 8)
    # once a stroke, x down_factor, to min_scale (the defaults: 1, 0.8, 0.64, 0.512, 0.5)
    changes = [k for k in range(1, len(scales)) if scales[k] != scales[k - 1]]
    assert scales[0] == 1.0 and len(changes) == 4, scales
    d = lis.down_factor
    assert [scales[k] for k in changes] == pytest.approx([d, d**2, d**3, lis.min_scale])
    assert set(np.diff(changes)) == {per_stroke}
    # each drawn stroke is planned at its scale: the last at min_scale
    assert amps[-1] == pytest.approx(0.08 * lis.min_scale, rel=1e-6), amps


def test_an_arm_that_does_not_listen_ignores_the_forecast(hand):
    scales, amps = _strokes_with_warnings(hand, listens=False)
    assert set(scales) == {1.0}
    assert amps[-1] == pytest.approx(0.08, rel=1e-6)

"""The simulated arm that slows: uniformly (a tool's ``arm_scale``) or listening to the grip
forecast (``arm_listens``; services/sim_hand/arm.py), and the task's work from the arm's path."""

from __future__ import annotations

import numpy as np
import pytest

from grasp_stabilizer.lab.experiment.plan import split_arm
from grasp_stabilizer.services.sim_hand import tasks
from grasp_stabilizer.services.sim_hand.arm import ListeningArm
from grasp_stabilizer.services.sim_hand.scene import tool_params
from grasp_stabilizer.services.sim_hand.sim import HandSim, SimParams


def test_the_listening_arm_slows_fast_on_a_warning_and_comes_back_slowly():
    arm = ListeningArm(min_scale=0.5, down_factor=0.8, up_step=0.05)
    assert arm.hear(None) == 1.0 and arm.heard == 0  # uncalibrated: nothing heard, nothing changes
    assert arm.hear(False) == pytest.approx(0.8)
    assert arm.hear(False) == pytest.approx(0.64)
    for _ in range(5):
        arm.hear(False)
    assert arm.scale == 0.5  # never below min_scale
    assert arm.hear(True) == pytest.approx(0.55)
    for _ in range(20):
        arm.hear(True)
    assert arm.scale == 1.0  # never above 1
    assert (arm.heard, arm.warned) == (28, 7)


def _run(task: str, tool: dict, periods: int, scale_at=None) -> tuple[HandSim, list[float]]:
    """A feedforward trial of ``periods`` control periods; ``scale_at(sim)``: the stroke scale set
    where a stroke is drawn (what the listening arm does), None: left alone."""
    sim = HandSim(task, tool_params(task, **tool), seed=3, params=SimParams(rate_hz=20.0))
    sim.grasp()
    sim.start_task()
    amps = []
    for _ in range(periods):  # in the simulated hand node's order: the arm listens, plans, moves
        if scale_at is not None and sim.draws_next_period():
            sim.stroke_scale = scale_at(sim)
        amps.append(float(sim.plan(1)[0, 0]))
        sim.step(sim.l_target_0_m)
    return sim, amps


@pytest.mark.parametrize("task", ["hammer", "vacuum"])
def test_a_uniformly_slowed_arm_does_the_scaled_work(task):
    full, _ = _run(task, {}, 80)
    slow, _ = _run(task, {"arm_scale": 0.6}, 80)
    assert full.arm_path_m > 0
    # the path is the strokes' amplitude: 0.6 of it (the fade-in and the jitter are the same draws)
    assert slow.arm_path_m == pytest.approx(0.6 * full.arm_path_m, rel=1e-6)
    spec = tasks.get(task)
    assert spec.work_m(slow.arm_path_m) / spec.work_m(full.arm_path_m) == pytest.approx(0.6, rel=1e-6)


def test_the_hammers_work_is_its_strokes_amplitude_summed():
    tool = {"amplitude_jitter": 0.0, "tempo_jitter": 0.0}
    faded, _ = _run("hammer", tool, 20)  # the first stroke of 1 s fades in
    sim, _ = _run("hammer", tool, 20 * 6)  # ... and five full ones of 8 cm follow
    work = tasks.get("hammer").work_m
    assert 0 < work(faded.arm_path_m) < 0.08
    assert work(sim.arm_path_m) - work(faded.arm_path_m) == pytest.approx(5 * 0.08, rel=1e-3)


def test_a_stroke_drawn_at_a_lower_scale_is_smaller_and_the_plan_says_so():
    tool = {"amplitude_jitter": 0.0, "tempo_jitter": 0.0}
    draws = []

    def halve(sim):
        draws.append(sim.time_s)
        return 0.5 if len(draws) >= 2 else 1.0

    sim, amps = _run("hammer", tool, 20 * 5, scale_at=halve)
    assert len(draws) >= 4  # once a stroke
    # each stroke is drawn when the one before it starts (the plan carries it a stroke ahead): the
    # first draw, at 1 s, is the third stroke's; the second, at 2 s, the fourth's, from 3 s on
    assert amps[55] == pytest.approx(0.08, rel=1e-6) and amps[65] == pytest.approx(0.04, rel=1e-6)
    # the plan beyond the drawn strokes assumes the arm's scale too
    assert sim.plan(80)[-1, 0] == pytest.approx(0.04, rel=1e-6)


def test_an_arm_condition_names_the_controllers_condition_and_the_tool_overrides():
    assert split_arm("anticipatory") == ("anticipatory", {})
    assert split_arm("anticipatory@listen") == ("anticipatory", {"arm_listens": 1.0})
    assert split_arm("firm:2.5@arm:0.75") == ("firm:2.5", {"arm_scale": 0.75})
    for bad in ("anticipatory@fly", "anticipatory@arm:x", "anticipatory@arm:1.5", "anticipatory@arm:0"):
        with pytest.raises(ValueError, match="anticipatory"):
            split_arm(bad)
    assert tool_params("vacuum", **split_arm("x@listen")[1]).arm_listens is True
    assert np.isclose(tool_params("vacuum").arm_scale, 1.0) and not tool_params("vacuum").arm_listens

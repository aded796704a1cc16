"""The arm's plan as a real arm's controller gives it (services/sim_hand/plan_errors.py): the plan
differs from the motion by the stated errors while the motion itself - and the trial's physics -
stays exactly that of the trial without them."""

from __future__ import annotations

import numpy as np
import pytest

from grasp_stabilizer.lab.experiment.plan import PLAN_ERRORS, split_arm
from grasp_stabilizer.services.sim_hand.plan_errors import LatePlans
from grasp_stabilizer.services.sim_hand.scene import tool_params
from grasp_stabilizer.services.sim_hand.sim import HandSim, SimParams

BOUTS = {"bout_work_s": 3.0, "bout_rest_s": 2.0}


def _run(tool: dict, periods: int) -> tuple[HandSim, np.ndarray, list[np.ndarray]]:
    """A feedforward hammer trial at 10 Hz: the plan at each period (row 0: its first period)."""
    sim = HandSim("hammer", tool_params("hammer", **tool), seed=5, params=SimParams(rate_hz=10.0))
    sim.grasp()
    sim.start_task()
    plans, poses = [], []
    for _ in range(periods):
        plans.append(sim.plan(8))
        sim.step(sim.l_target_0_m)
        poses.append((sim.tool_pose().slide_mm, sim.tool_pose().rot_deg, sim.arm_path_m))
    return sim, np.array(poses), plans


def test_plan_errors_change_what_is_announced_never_the_motion():
    exact, p0, plans0 = _run(BOUTS, 60)
    off, p1, plans1 = _run({**BOUTS, "plan_amp_error": 0.2, "plan_time_error_ms": 100.0}, 60)
    assert np.array_equal(p0, p1)  # the same physics, bit for bit
    a0 = np.array([p[0, 0] for p in plans0])
    a1 = np.array([p[0, 0] for p in plans1])
    assert not np.allclose(a0, a1)
    working = a0 > 0.2 * a0.max()
    # each announced stroke is off by at most 1 / (1 - 0.2) in amplitude, and the timing error
    # moves it by at most 100 ms (one period at 10 Hz): never beyond the neighbouring periods' range
    lo = np.minimum.reduce([np.roll(a0, s) for s in (-1, 0, 1)]) / 1.25
    hi = np.maximum.reduce([np.roll(a0, s) for s in (-1, 0, 1)]) / 0.8
    assert np.all(a1[working][1:-1] >= lo[working][1:-1] - 1e-9) and np.all(a1[working][1:-1] <= hi[working][1:-1] + 1e-9)


def test_an_unannounced_bout_is_not_in_the_plan_before_it_starts():
    _, _, plans = _run(BOUTS, 80)
    _, _, quiet = _run({**BOUTS, "plan_unannounced": 1.0}, 80)
    ahead = np.array([p[:, 0].max() for p in plans])
    ahead_u = np.array([p[:, 0].max() for p in quiet])
    now = np.array([p[0, 0] for p in plans])
    # at rest, the exact plan already shows the coming bout; the unannounced one shows only rest
    resting = now == 0.0
    assert np.any(ahead[resting] > 0)
    assert np.all(ahead_u[resting] == 0.0)


def test_late_plans_are_the_newest_arrived_shifted_to_the_step():
    late = LatePlans(0.2, 0.2, np.random.default_rng(0))  # up to one period late at 5 Hz
    rows = lambda k: np.arange(k, k + 4, dtype=float)[:, None]  # noqa: E731 - plan k's rows: steps k.. k+3
    assert np.all(late.pass_on(0, rows(0)) == 0.0)  # nothing has arrived at step 0
    for k in range(1, 6):
        got = late.pass_on(k, rows(k))
        # the plan of step k - 1 arrived (< 200 ms late), shifted one row: the same steps as plan k's
        assert got[:3, 0].tolist() == rows(k)[:3, 0].tolist() and got[3, 0] == rows(k - 1)[3, 0]


@pytest.mark.parametrize("name", list(PLAN_ERRORS))
def test_each_plan_error_is_a_condition_suffix(name):
    base, tool = split_arm(f"anticipatory@plan:{name}")
    assert base == "anticipatory" and tool == PLAN_ERRORS[name]
    tool_params("hammer", **tool)  # valid tool fields
    with pytest.raises(ValueError, match="unknown plan"):
        split_arm("anticipatory@plan:wrong")

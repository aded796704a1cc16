"""The MuJoCo hand: it holds a tool at rest, hammering changes the grip through the physics,
a firmer command helps, runs are deterministic, and bad input is refused."""

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from grasp_stabilizer.apps.sim_run import run_feedforward
from grasp_stabilizer.services.sim_hand.driver import SimHandDriver
from grasp_stabilizer.services.sim_hand.scene import HAND_XML, ToolError, tool_params
from grasp_stabilizer.services.sim_hand.sim import HandSim, SimParams, SimulationDiverged, TargetError
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.hand.driver import HandDriver, SimulatedHand


@pytest.fixture(scope="module")
def cfg():
    return build_config()


def test_hand_model_loads_on_its_own():
    m = mujoco.MjModel.from_xml_path(str(HAND_XML))
    assert m.ntendon == 4 and m.nu == 4
    assert [m.sensor(k).name for k in range(m.nsensor)][-9:] == [
        "C_index",
        "C_middle",
        "C_ring",
        "C_little",
        "C_thumb",
        "C_palm0",
        "C_palm1",
        "C_palm2",
        "C_palm3",
    ]
    # a movable pulley: muscle 1's length is the mean of its index and middle branches
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    l_open = d.ten_length.copy()
    for j in ("index_mcp", "index_pip"):
        d.qpos[m.joint(j).qposadr[0]] = 0.6
    mujoco.mj_forward(m, d)
    one = l_open - d.ten_length
    for j in ("middle_mcp", "middle_pip"):
        d.qpos[m.joint(j).qposadr[0]] = 0.6
    mujoco.mj_forward(m, d)
    both = l_open - d.ten_length
    assert one[0] > 0.002 and both[0] == pytest.approx(2 * one[0], rel=1e-6)
    assert np.allclose(both[1:], 0.0)  # the other muscles do not see the index and middle


def test_static_holding_moves_the_tool_less_than_1mm():
    sim = HandSim("hammer", seed=0)
    raw = sim.grasp()
    assert np.all(raw.loadcell_n > 0.5), "every load cell touches the handle after the grasp"
    for _ in range(50):  # 10 s at 5 Hz, no task motion
        sim.step(sim.l_target_0_m)
    pose = sim.tool_pose()
    assert abs(pose.slide_mm) < 1.0 and pose.distance_m < 0.01
    assert not sim.released


def test_a_tool_at_rest_does_not_creep():
    """Soft contacts let a loaded grip creep (friction is a regularised constraint); the hand model
    holds friction stiff (impratio) so that a head-heavy hammer at rest stops turning once it has
    settled. Measured 0.27 deg at 10 s and 0.29 at 30 s; the contact model before (impratio 10 with
    two noslip iterations) turned 0.66 and 1.11 deg, and impratio 10 alone 1.31 and 1.70."""
    sim = HandSim("hammer", seed=0)
    sim.grasp()
    turn = []
    for k in range(150):  # 30 s at 5 Hz, no task motion
        sim.step(sim.l_target_0_m)
        if k + 1 in (50, 150):
            turn.append(sim.tool_pose().rot_deg)
    assert turn[1] < 0.6, f"the tool turned {turn[1]:.2f} deg in 30 s at rest"
    assert abs(turn[1] - turn[0]) < 0.2, f"still turning after 10 s at rest: {turn}"


def test_hammering_changes_the_grip_and_a_firmer_grasp_reduces_the_slide(cfg):
    ff = run_feedforward(cfg, "hammer", 60.0, seed=0)
    firm = run_feedforward(cfg, "hammer", 60.0, seed=0, u_model=np.full(4, -0.4))
    assert ff["l_eval_ma_60s"] > 10 * max(ff["l_eval_ma_0s"], 0.05)
    assert abs(ff["tool_slide_mm"]) > 2.0 or ff["tool_rot_deg"] > 5.0
    assert abs(firm["tool_slide_mm"]) < 0.5 * abs(ff["tool_slide_mm"])
    assert firm["tool_rot_deg"] < 0.5 * ff["tool_rot_deg"]


def test_broom_is_released_within_60s_for_some_seeds(cfg):
    released = [run_feedforward(cfg, "broom", 60.0, seed=s)["released_at_s"] for s in range(5)]
    assert any(r is not None and r < 60.0 for r in released), released


def _trajectory(seed, steps=15):
    sim = HandSim("hammer", seed=seed)
    sim.grasp()
    sim.start_task()
    out = []
    for _ in range(steps):
        raw = sim.step(sim.l_target_0_m)
        out.append(np.concatenate([sim.d.qpos.copy(), raw.loadcell_n]))
    return np.array(out)


def test_same_seed_same_trajectory_bit_for_bit_different_seeds_differ():
    a, b, c = _trajectory(3), _trajectory(3), _trajectory(4)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_the_truth_record_samples_the_tools_pose_and_load_as_tool_pose_and_the_contact_forces_say():
    """The per-sample truth (pose_samples, load_n) is a lean path for speed; it must say what the
    full readers say at the same instant, bit for bit."""
    sim = HandSim("hammer", seed=2, params=SimParams(record_load=True))
    sim.grasp()
    sim.start_task()
    for _ in range(15):  # into the motion: the tool turns and slides
        sim.step(sim.l_target_0_m)
    assert len(sim.pose_samples) and len(sim.load_n)
    pose = sim.tool_pose()
    slide_mm, turn_deg = sim._slide_turn()
    assert (slide_mm, turn_deg) == (pose.slide_mm, pose.rot_deg)
    assert turn_deg > 0 and slide_mm != 0
    # the last sample of the period is the physics step just taken
    assert sim._substeps % sim.params.load_every == 0
    assert sim.pose_samples[-1, 1:].tolist() == [pose.slide_mm, pose.rot_deg]
    # the load: the hand's contacts on the tool, summed in the world frame by MuJoCo's own reader
    m, d = sim.m, sim.d
    tool = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "tool")
    hand = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "hand")
    total, f6 = np.zeros(3), np.zeros(6)
    side = lambda b: "tool" if b == tool else "hand" if m.body_rootid[b] == hand else ""  # noqa: E731
    for k in range(d.ncon):
        side1, side2 = (side(m.geom_bodyid[g]) for g in d.contact.geom[k])
        if {side1, side2} != {"tool", "hand"}:
            continue
        mujoco.mj_contactForce(m, d, k, f6)  # on geom2 from geom1, in the contact frame
        world = d.contact.frame[k].reshape(3, 3).T @ f6[:3]
        total += world if side1 == "hand" else -world
    assert total.any() and sim.load_n[-1] == pytest.approx(float(np.linalg.norm(total)), rel=1e-9)


@pytest.mark.parametrize(
    "field, value, name",
    [("mass_kg", -1.0, "mass_kg"), ("handle_radius_m", 0.0, "handle_radius_m"), ("friction", -0.1, "friction")],
)
def test_unphysical_tool_overrides_are_refused_with_the_field_named(field, value, name):
    with pytest.raises(ToolError, match=name):
        tool_params("hammer", **{field: value})


def test_invalid_targets_are_refused_by_the_driver():
    with SimHandDriver("hammer", seed=0) as hand:
        assert isinstance(hand, HandDriver) and isinstance(hand, SimulatedHand)
        lim = hand.limits()
        l0 = hand.grasp_posture_m()
        assert np.all(lim.min_length_m < l0 - 0.005) and np.all(l0 + 0.02 < lim.max_length_m)
        for bad in ([np.nan, 0.1, 0.05, 0.01], [np.inf, 0.1, 0.05, 0.01], [0.1, 0.1, 0.05], l0 + 1.0):
            with pytest.raises(TargetError):
                hand.write(np.array(bad, dtype=float))
        applied = hand.write(l0)
        assert np.array_equal(applied, l0)


def test_a_diverged_simulation_stops_with_the_step_named():
    sim = HandSim("hammer", seed=0)
    sim.grasp()
    sim.step(sim.l_target_0_m)
    sim.d.qvel[:] = 1e12  # an explosion, as a bad model parameter would cause
    with pytest.raises(SimulationDiverged, match=r"control step \d+"):
        sim.step(sim.l_target_0_m)


def test_realtime_clock_delivers_readings_at_the_control_rate():
    import time

    with SimHandDriver("hammer", seed=0, clock="realtime") as hand:
        t0 = time.monotonic()
        times = [hand.read(timeout_s=2.0).hand_time_s for _ in range(5)]
        wall = time.monotonic() - t0
    assert np.allclose(np.diff(times), 0.2, atol=1e-6)
    assert 0.6 < wall < 2.0  # ~4-5 periods of 0.2 s on the wall clock


@settings(max_examples=200, deadline=None)
@given(after=st.floats(0.0, 1e6), period=st.floats(0.001, 1.0), phase=st.floats(0.0, 0.999))
def test_real_time_ticks_fall_on_the_hands_phase_grid(after, period, phase):
    from grasp_stabilizer.services.sim_hand.driver import next_tick

    t = next_tick(after, period, phase)
    assert after < t <= after + period * (1 + 1e-9) + 1e-9
    k = (t - phase * period) / period
    assert abs(k - round(k)) < 1e-6 * max(1.0, abs(k))

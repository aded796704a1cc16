"""MyoSuite's MyoHand behind the same driver as the project's hand: its sizes come from its
settings, it holds a tool at rest, hammering degrades its grip and a firmer grasp helps, and bad
settings are refused by name."""

import mujoco
import numpy as np
import pytest

from grasp_stabilizer.apps.sim_run import run_feedforward
from grasp_stabilizer.services.sim_hand import hands
from grasp_stabilizer.services.sim_hand.driver import SimHandDriver
from grasp_stabilizer.services.sim_hand.hands.myohand import MYO_SIM_VERSION
from grasp_stabilizer.services.sim_hand.sim import HandSim
from grasp_stabilizer.services.sim_hand.viz import part_of_geoms, scene_arrays
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.hand.driver import HandDriver, SimulatedHand


@pytest.fixture(scope="module")
def cfg():
    return build_config(None, hands.preset("myohand"))


def test_the_pinned_myo_sim_is_installed():
    from importlib.metadata import version

    assert version("myo-sim") == MYO_SIM_VERSION


def test_the_driver_declares_the_sizes_and_names_of_the_hands_settings(cfg):
    with SimHandDriver("hammer", seed=0, hand="myohand") as hand:
        assert isinstance(hand, HandDriver) and isinstance(hand, SimulatedHand)
        lim = hand.limits()
        assert lim.n_muscles == cfg.hand.n_muscles == 4 and lim.n_loadcells == cfg.hand.n_loadcells == 19
        assert lim.channel_names == ("index_middle_flexion", "ring_little_flexion", "thumb_flexion", "thumb_opposition")
        assert len(lim.loadcell_names) == 19
        l0 = hand.grasp_posture_m()
        assert np.all(lim.min_length_m > 0) and np.all(lim.min_length_m < l0) and np.all(l0 + 0.02 < lim.max_length_m)
        raw = hand.read()
        assert raw.muscle_length_m.shape == (4,) and raw.loadcell_n.shape == (19,)
        assert np.sum(raw.loadcell_n > 0.5) >= 6, "the grasp presses several segments and the palm on the handle"


def test_other_channels_change_every_size():
    """Five channels (the thumb's extensor as its own): the preset's sizes, the driver's readings
    and limits follow, and hand-IO accepts the driver under the config the preset made."""
    from grasp_stabilizer.services.hand_io.core import check_info
    from grasp_stabilizer.shared.contracts.msgs import DriverInfo

    settings = hands.get("myohand").settings({}).model_dump()
    settings["channels"]["thumb_extension"] = ["EPL_r"]
    del settings["tone"]["EPL_r"]
    cfg = build_config(None, {"hands.myohand": settings})
    cfg = build_config(None, {"hands.myohand": settings, **hands.preset("myohand", cfg.hands)})
    assert (cfg.hand.n_muscles, cfg.hand.n_loadcells) == (5, 19)
    with SimHandDriver("hammer", seed=0, hand="myohand", hand_settings=cfg.hands["myohand"]) as hand:
        lim, raw = hand.limits(), hand.read()
        assert (
            raw.muscle_tension_n.shape == (5,) and lim.min_length_m.shape == (5,) and lim.channel_names[-1] == "thumb_extension"
        )
        info = DriverInfo(
            driver="sim",
            min_length_m=lim.min_length_m.tolist(),
            max_length_m=lim.max_length_m.tolist(),
            max_tension_n=lim.max_tension_n.tolist(),
            n_loadcells=lim.n_loadcells,
            rate_hz=lim.rate_hz,
            clock="lockstep",
            grasp_posture_m=hand.grasp_posture_m().tolist(),
            step=0,
            channel_names=list(lim.channel_names),
            loadcell_names=list(lim.loadcell_names),
        )
        check_info(cfg, info)


@pytest.mark.parametrize(
    "change, says",
    [
        ({"channels": {"a": ["NOPE_r"]}}, "hands.myohand.channels.a: MyoHand has no muscle 'NOPE_r'"),
        ({"channels": {"a": ["FPL_r"], "b": ["FPL_r"]}}, "muscle 'FPL_r' is in two channels"),
        ({"loadcells": ["no_such_geom"]}, "hands.myohand.loadcells: MyoHand has no geom 'no_such_geom'"),
        ({"servo_stiffness_n_per_m": -1}, "servo_stiffness_n_per_m"),
        ({"tone": {"EPL_r": 1.5}}, "an excitation lies in [0, 1]"),
        ({"channels": {}}, "channels"),
    ],
)
def test_bad_settings_are_refused_naming_the_setting(change, says):
    with pytest.raises(ValueError, match="".join("\\" + c if c in ".()[]" else c for c in says)):
        HandSim("hammer", seed=0, hand="myohand", hand_settings=change)


def test_a_tool_at_rest_does_not_creep_in_myohand():
    """The project hand's at-rest test on MyoHand: the hammer held still for 30 s. Measured 0.11
    deg at 10 s and 0.20 at 30 s (impratio 100 without noslip turned 0.20 and 0.97, still turning)."""
    sim = HandSim("hammer", seed=0, hand="myohand")
    sim.grasp()
    turn = []
    for k in range(150):
        sim.step(sim.l_target_0_m)
        if k + 1 in (50, 150):
            turn.append(sim.tool_pose().rot_deg)
    assert turn[1] < 0.6, f"the tool turned {turn[1]:.2f} deg in 30 s at rest"
    assert abs(turn[1] - turn[0]) < 0.2, f"still turning after 10 s at rest: {turn}"
    assert abs(sim.tool_pose().slide_mm) < 1.0 and not sim.released


def test_hammering_degrades_myohands_grip_and_a_firmer_grasp_reduces_it(cfg):
    """30 s of hammering (the 60 s figures over 5 seeds are on docs/results-myohand.md)."""
    ff = run_feedforward(cfg, "hammer", 30.0, seed=0)
    firm = run_feedforward(cfg, "hammer", 30.0, seed=0, u_model=np.full(4, -0.4))
    assert ff["l_eval_ma_30s"] > 10 * max(ff["l_eval_ma_0s"], 0.05)
    assert abs(ff["tool_slide_mm"]) > 2.0 or ff["tool_rot_deg"] > 5.0
    assert firm["l_eval_ma_30s"] < 0.5 * ff["l_eval_ma_30s"]
    assert firm["tool_rot_deg"] < ff["tool_rot_deg"] and abs(firm["tool_slide_mm"]) < abs(ff["tool_slide_mm"])


def test_the_3d_view_draws_myohands_collision_capsules():
    sim = HandSim("hammer", seed=0, hand="myohand")
    parts = part_of_geoms(sim.m)
    arrays = scene_arrays(sim.m, sim.d, parts)
    caps = arrays["hand"]["capsules"]
    n_coll = sum(1 for g in range(sim.m.ngeom) if parts[g] == "hand" and sim.m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE)
    assert len(caps["radii"]) == n_coll >= 24  # the bones' capsules (the forearm's too)
    assert len(arrays["tool"]["capsules"]["radii"]) == 1  # the handle

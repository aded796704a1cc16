"""A task may declare tool parameters of its own (docs/extending.md's recipe: the toy plug-in's tap
and its ``plate_gap_m``): given like any tool field, validated by the task's model, refused with
the field named, and used by the task's scene."""

from __future__ import annotations

import importlib
import sys

import numpy as np
import pytest

from grasp_stabilizer.services.sim_hand import tasks
from grasp_stabilizer.services.sim_hand.scene import ToolError, build_scene, tool_params


@pytest.fixture
def toy():
    saved = dict(tasks.TASKS)
    from grasp_stabilizer.shared.contracts import controllers

    saved_c = dict(controllers.REGISTRY)
    sys.modules.pop("tests.plugins.toy", None)
    importlib.import_module("tests.plugins.toy")
    yield
    tasks.TASKS.clear()
    tasks.TASKS.update(saved)
    controllers.REGISTRY.clear()
    controllers.REGISTRY.update(saved_c)
    sys.modules.pop("tests.plugins.toy", None)


def test_a_tasks_own_tool_parameter_has_its_default_and_takes_an_override(toy):
    assert tool_params("tap").task_params == {"plate_gap_m": 0.02}
    tp = tool_params("tap", plate_gap_m=0.05, mass_kg=0.4)
    assert tp.task_params == {"plate_gap_m": 0.05} and tp.mass_kg == 0.4
    assert tp.resolved()["plate_gap_m"] == 0.05  # reported with the tool's other fields


def test_a_bad_or_unknown_tool_parameter_is_refused_with_its_name(toy):
    with pytest.raises(ToolError, match=r"plate_gap_m: Input should be less than or equal to 0.1"):
        tool_params("tap", plate_gap_m=0.5)
    with pytest.raises(ToolError, match=r"plate_gap: Extra inputs are not permitted"):
        tool_params("tap", plate_gap=0.05)
    with pytest.raises(ToolError, match=r"plate_gap_m: not a parameter of the hammer's tool"):
        tool_params("hammer", plate_gap_m=0.05)  # the hammer declares none


def test_the_task_builds_its_scene_from_its_own_parameter(toy):
    import mujoco

    def plate_z(gap: float) -> float:
        scene = build_scene("tap", tool_params("tap", plate_gap_m=gap))
        m = scene.model
        return float(m.geom_pos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "plate")][2])

    assert np.isclose(plate_z(0.05) - plate_z(0.02), 0.03)

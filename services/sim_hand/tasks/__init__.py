"""The simulator's task registry: a task is one object - its tool, its scene, its motion, its phase,
its release rule - in one file of this package (found and registered at import), or in a plug-in
module named in the config's ``plugins``.

A :class:`Task` answers, for the simulator:

* ``tool``: the default tool (:class:`~grasp_stabilizer.services.sim_hand.scene.ToolParams` fields);
* ``layout(tool)``: the hand's orientation, where the handle runs along the tool's axis, and
  whether the tool's head rests on the floor;
* ``build(spec, body, tool, grip_world, hand_quat, span, contact)``: the head and the fixtures;
* ``motion(arm, other, amp, phase)``: the arm's (and a second hand's) positions over one period;
* ``phase_mark``: the phase of the motion cycle (radians) at which a grip is compared between
  cycles (the top of a hammer stroke, a reversal of a sweep);
* ``released(sim, raw)``: whether the tool has left the hand (default: every load cell near zero,
  or the handle out of the fist);
* ``holding``: when a condition holds this tool (default: mean |slide| <= 1 mm, mean |turn| <=
  15 deg, kept in every trial); a task may declare its own, with the reason;

and for the experiments: ``trial_s``, the paper's trial length, and ``work_m(arm_path_m)``, the
task's work from the arm's path (default: the path itself, m), with its name ``work_name``.
"""

from __future__ import annotations

import importlib
import pkgutil
from typing import Any

import numpy as np

from grasp_stabilizer.shared.contracts.registry import Registry
from grasp_stabilizer.shared.model.evaluation import HoldingRule

STICK_TILT_DEG = 35.0  # how steeply a stick (vacuum, broom) points down to the floor from the hand, degrees


class Task:
    """Base of every task (see the module doc); subclasses set the class attributes."""

    name: str = ""
    tool: dict[str, float] = {}
    trial_s: float = 60.0
    phase_mark: float = 0.0  # radians in the motion cycle
    order: int = 100  # where it is listed (the paper's tasks first, in the paper's order)
    holding: HoldingRule = HoldingRule()  # when a condition holds this tool (one rule for every condition)
    #: the task's own tool parameters beyond ToolParams' (a pydantic model with defaults, in its
    #: task file): given like any tool field (``--tool NAME=VALUE``), found in ``tool.task_params``
    own_tool: Any = None
    work_name: str = "the arm's path, m"  # what work_m measures

    def work_m(self, arm_path_m: float) -> float:
        """The task's work in a trial whose arm travelled ``arm_path_m`` (an arm that slows does less)."""
        return float(arm_path_m)

    def layout(self, tool: Any) -> tuple[np.ndarray, tuple[float, float], bool]:
        """(hand quaternion (w, x, y, z), handle span (y_lo, y_hi) along the tool's axis, m, head on the floor)."""
        raise NotImplementedError

    def build(
        self,
        spec: Any,
        body: Any,
        tool: Any,
        grip_world: np.ndarray,
        hand_quat: np.ndarray,
        span: tuple[float, float],
        contact: dict[str, Any],
    ) -> None:
        """Add the tool's head and the task's fixtures to the MjSpec."""
        raise NotImplementedError

    def motion(self, arm: np.ndarray, other: np.ndarray | None, amp: np.ndarray, phase: np.ndarray) -> None:
        """Move ``arm`` (and ``other``, a second hand, if the scene has one) in place, per physics step."""
        raise NotImplementedError

    def released(self, sim: Any, raw: Any) -> bool:
        """Whether the tool is out of the hand now (it must persist for ``release_hold_s`` to count)."""
        p = sim.params
        return bool(np.all(raw.loadcell_n < p.release_force_n)) or sim.tool_pose().distance_m > p.release_distance_m


_TASKS: Registry[Task] = Registry("task", lambda a, b: type(a) is type(b), order=lambda t: (t.order, t.name))
TASKS = _TASKS.items  # name -> task, for reading
register, get, names = _TASKS.register, _TASKS.get, _TASKS.names


def default() -> str:
    """The task a command runs when none is named: the first by order (the paper's hammering)."""
    return names()[0]


# every module of this package is a task file: importing it registers its task
for _mod in sorted(m.name for m in pkgutil.iter_modules(__path__)):
    importlib.import_module(f"{__name__}.{_mod}")

"""What the stick tasks (vacuum, broom) share: a long handle pointing down to the floor, its head
flat on it, pushed and pulled along the floor (a leading underscore: not a task itself)."""

from __future__ import annotations

from typing import Any

import numpy as np

from grasp_stabilizer.services.sim_hand.tasks import STICK_TILT_DEG, Task
from grasp_stabilizer.services.sim_hand.tasks._geometry import quat_about_x


class StickTask(Task):
    grip_from_butt_m = 0.15  # where along the handle the hand holds it
    head_half_width_m = 0.10
    phase_mark = np.pi / 2  # a reversal of the sweep (the arm at its farthest)
    work_name = "the sweep's length (the arm's path), m"

    def layout(self, tool: Any) -> tuple[np.ndarray, tuple[float, float], bool]:
        L = tool.handle_length_m
        return quat_about_x(-STICK_TILT_DEG), (-self.grip_from_butt_m, L - self.grip_from_butt_m), True

    def build(self, spec, body, tool, grip_world, hand_quat, span, contact) -> None:  # type: ignore[no-untyped-def]
        import mujoco

        m_head = tool.mass_kg * tool.head_fraction
        body.add_geom(
            name="head",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[self.head_half_width_m, 0.03, 0.02],
            pos=[0, span[1], 0],
            quat=quat_about_x(STICK_TILT_DEG),  # flat on the floor
            mass=m_head,
            friction=[tool.friction, 0.01, 0.001],
            rgba=[0.3, 0.3, 0.35, 1],
            condim=3,
            contype=1,
            conaffinity=1,
            solref=[0.005, 1.0],
            solimp=[0.9, 0.95, 0.001, 0.5, 2.0],
        )
        spec.geom("floor").friction = [tool.friction, 0.01, 0.001]

    def motion(self, arm, other, amp, phase) -> None:  # type: ignore[no-untyped-def]
        # push and pull along the floor, in the stick's forward direction (world y)
        arm[:, 1] += amp * np.sin(phase)

"""Hammering: a claw hammer swung down onto a plate once a second."""

from __future__ import annotations

from typing import Any

import numpy as np

from grasp_stabilizer.services.sim_hand.tasks import Task, register


class Hammer(Task):
    name = "hammer"
    # 0.35 kg, 70 % in the head
    tool = dict(
        mass_kg=0.35, handle_radius_m=0.014, handle_length_m=0.30, friction=0.6, amplitude_m=0.08, head_fraction=0.7, period_s=1.0
    )
    order = 0
    trial_s = 60.0
    phase_mark = 0.0  # the top of the stroke (the strike is at pi)
    work_name = "the strokes' amplitude summed, m"

    def work_m(self, arm_path_m: float) -> float:
        return float(arm_path_m) / 2.0  # each stroke goes up and comes down its amplitude

    def layout(self, tool: Any) -> tuple[np.ndarray, tuple[float, float], bool]:
        L = tool.handle_length_m
        return np.array([1.0, 0, 0, 0]), (-0.09, L - 0.09), False  # grip 9 cm from the butt

    def build(self, spec, body, tool, grip_world, hand_quat, span, contact) -> None:  # type: ignore[no-untyped-def]
        import mujoco

        GEOM = mujoco.mjtGeom
        m_head = tool.mass_kg * tool.head_fraction
        y_hi = span[1]
        body.add_geom(
            name="head",
            type=GEOM.mjGEOM_BOX,
            size=[0.014, 0.016, 0.05],
            pos=[0, y_hi + 0.016, -0.015],
            mass=m_head,
            friction=[tool.friction, 0.01, 0.001],
            rgba=[0.4, 0.4, 0.45, 1],
            **contact,
        )
        # the plate: its top plate_gap_m (8 mm) above the head's lowest point at the bottom of the stroke
        head_bottom = grip_world[2] + (-0.015 - 0.05)
        spec.worldbody.add_geom(
            name="plate",
            type=GEOM.mjGEOM_BOX,
            size=[0.08, 0.08, 0.01],
            pos=[grip_world[0], grip_world[1] + y_hi + 0.016, head_bottom + self.plate_gap_m(tool) - 0.01],
            friction=[tool.friction, 0.01, 0.001],
            rgba=[0.6, 0.45, 0.3, 1],
            **contact,
        )

    def plate_gap_m(self, tool: Any) -> float:
        """How far the plate's top sits above the head's lowest point at the bottom of the stroke, m."""
        return 0.008

    def motion(self, arm, other, amp, phase) -> None:  # type: ignore[no-untyped-def]
        # raise and bring down: the bottom of the stroke (phase = pi) is the strike
        arm[:, 2] += amp * 0.5 * (1 + np.cos(phase))


register(Hammer())

"""Sweeping: a broom, its top held by the other hand, swept along the floor every 1.5 s."""

from __future__ import annotations

import numpy as np

from grasp_stabilizer.services.sim_hand.tasks import HoldingRule, register
from grasp_stabilizer.services.sim_hand.tasks._geometry import rotate
from grasp_stabilizer.services.sim_hand.tasks._stick import StickTask


class Broom(StickTask):
    name = "broom"
    tool = dict(
        mass_kg=0.6, handle_radius_m=0.013, handle_length_m=1.20, friction=0.7, amplitude_m=0.135, head_fraction=0.5, period_s=1.5
    )
    order = 2
    trial_s = 60.0
    grip_from_butt_m = 0.45
    head_half_width_m = 0.12
    # the other hand holds the stick's top, so the stick pivots in the grip with every sweep: its
    # turn there is the motion itself, not a loss of grip. Holding the broom is keeping it (the paper's measure).
    holding = HoldingRule(
        slide_mm=None,
        turn_deg=None,
        why="the broom pivots in the grip with every sweep: keeping it is holding it, as in the paper",
    )

    def build(self, spec, body, tool, grip_world, hand_quat, span, contact) -> None:  # type: ignore[no-untyped-def]
        import mujoco

        super().build(spec, body, tool, grip_world, hand_quat, span, contact)
        y_lo = span[0]
        body.add_site(name="stick_top", pos=[0, y_lo, 0])
        top_world = grip_world + rotate(hand_quat, np.array([0.0, y_lo, 0.0]))
        spec.worldbody.add_body(name="other_hand", mocap=True, pos=top_world)
        spec.add_equality(
            name="other_hand_grip",
            type=mujoco.mjtEq.mjEQ_CONNECT,
            name1="other_hand",
            name2="tool",
            objtype=mujoco.mjtObj.mjOBJ_BODY,
            solref=[0.03, 1.0],  # anchor: the other hand's origin
        )

    def motion(self, arm, other, amp, phase) -> None:  # type: ignore[no-untyped-def]
        super().motion(arm, other, amp, phase)
        if other is not None:
            # the other hand sweeps in phase with a smaller stroke and a sideways wobble: the stick
            # pivots about it and levers in the grip
            other[:, 1] += 0.6 * amp * np.sin(phase)
            other[:, 0] += 0.3 * amp * np.sin(phase + 0.5)


register(Broom())

"""Vacuuming: a stick vacuum whose head drags on the floor, pushed and pulled every 2 s."""

from __future__ import annotations

from grasp_stabilizer.services.sim_hand.tasks import register
from grasp_stabilizer.services.sim_hand.tasks._stick import StickTask


class Vacuum(StickTask):
    name = "vacuum"
    tool = dict(
        mass_kg=1.2,
        handle_radius_m=0.014,
        handle_length_m=0.95,
        friction=0.5,
        amplitude_m=0.04,
        head_fraction=0.75,
        period_s=2.0,
        grip_friction=1.0,
    )
    order = 1
    trial_s = 70.0  # the paper's vacuuming trials
    grip_from_butt_m = 0.15


register(Vacuum())

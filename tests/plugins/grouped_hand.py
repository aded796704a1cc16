"""A hand plug-in whose channels are weighted groups of muscles: MyoHand with three grip
directions (the fingers' flexors, the deep ones weighted heavier; the thumb's flexion; its
opposition) instead of its four. Named in the config's ``plugins``; chosen with ``--hand myohand-grouped``."""

from __future__ import annotations

from typing import Any

from grasp_stabilizer.services.sim_hand.hands import register
from grasp_stabilizer.services.sim_hand.hands.myohand import MyoHand, Settings

CHANNELS: dict[str, Any] = {
    "fingers": {**{f"FDS{k}_r": 1.0 for k in (2, 3, 4, 5)}, **{f"FDP{k}_r": 1.5 for k in (2, 3, 4, 5)}},
    "thumb_flexion": ["FPL_r"],
    "thumb_opposition": {"OP_r": 1.0},
}


class GroupedMyoHand(MyoHand):
    """MyoHand with three weighted channels (the module doc)."""

    name = "myohand-grouped"
    order = 90
    description = "MyoHand with three weighted channels of muscles: the fingers, thumb flexion, thumb opposition"

    def settings(self, hands_cfg: dict[str, Any] | None = None) -> Settings:
        return Settings(**{"channels": CHANNELS, **(hands_cfg or {}).get(self.name, {})})


register(GroupedMyoHand())

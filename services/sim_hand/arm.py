"""The simulated arm that listens to the grip forecast (``grip/forecast``): an option of the
simulated task, off by default (the tool's ``arm_listens``).

Pure: no bus, no physics. Once per stroke - when the simulator draws the next stroke - the arm
hears the latest forecast. A forecast that says the grip will not hold over its horizon scales the
next stroke's amplitude down (multiplied by ``down_factor``, to at least ``min_scale``); one that
says it holds brings it back up (``up_step`` a stroke, to at most 1). Down fast and up slowly, as
a congestion controller does: a stroke lost to a slipping grip costs more than a stroke done
gently. An uncalibrated forecast (``holds`` None) or none at all leaves the scale where it is.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class ListeningArm:
    """The stroke scale of an arm that listens (see the module doc); ``scale`` multiplies each
    next stroke's planned amplitude."""

    min_scale: float = 0.5
    down_factor: float = 0.8
    up_step: float = 0.05
    scale: float = 1.0
    heard: int = 0  # strokes at which a calibrated forecast was heard
    warned: int = 0  # ... of which it said the grip will not hold

    @classmethod
    def from_settings(cls, settings: object) -> "ListeningArm":
        """From the config's ``sim_hand.listening`` section."""
        return cls(
            min_scale=float(settings.min_scale),  # type: ignore[attr-defined]
            down_factor=float(settings.down_factor),  # type: ignore[attr-defined]
            up_step=float(settings.up_step),  # type: ignore[attr-defined]
        )

    def hear(self, holds: bool | None) -> float:
        """The scale of the next stroke, given the latest forecast's ``holds``."""
        if holds is None:
            return self.scale
        self.heard += 1
        if holds:
            self.scale = min(1.0, self.scale + self.up_step)
        else:
            self.warned += 1
            self.scale = max(self.min_scale, self.scale * self.down_factor)
        return self.scale

"""The simulated hands: each is one object in one file of this package (found and registered at
import), or in a plug-in module named in the config's ``plugins``.

A :class:`SimHandModel` gives the simulator the hand in its world and how to talk to it:

* ``spec()``: an ``MjSpec`` holding the physics options, a ``floor`` plane, a mocap body ``arm``
  (the scripted arm) and the hand under a free body ``hand`` welded compliantly to it. The hand
  frame is the same for every hand: the palm faces +x, the fingers point +z when open, the hand's
  width (the handle's axis in a power grasp) is y. The tasks place their tools in that frame.
* ``grip_point_hand``: where the handle's axis crosses the palm, hand frame (m).
* ``bind(model)``: a :class:`HandBinding` on the compiled model: the channels' readings (length,
  velocity, tension, SI), the load cells (touch sensors, declared consecutively), the target range,
  and how a channel's target length becomes actuator controls (once a control period for a
  position actuator, or every physics step for a muscle servo).
* ``sizes(settings)``: its channels and load cells with these settings; ``loadcell_pos_mm(settings)``
  where its load cells sit around the handle at the grasp (the holding quantities' layout); with ``preset`` (every limit
  that differs from the defaults, each with its reason) the config overrides ``--hand NAME``
  applies (:func:`preset`).

The default hand is the first by ``order``: the project's own (``flexible``).
"""

from __future__ import annotations

import importlib
import pkgutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from grasp_stabilizer.shared.contracts.registry import Registry


@dataclass
class HandBinding:
    """A simulated hand's signals on one compiled model (SI units)."""

    channels: tuple[str, ...]  # the controllable inputs u, in order
    loadcells: tuple[str, ...]  # the touch sensors, in order
    ctrl_min_m: NDArray[np.float64]  # the target range each channel accepts
    ctrl_max_m: NDArray[np.float64]
    max_tension_n: NDArray[np.float64]  # what each channel can pull
    loadcell_slice: slice  # the touch sensors in sensordata
    length_m: Callable[[Any], NDArray[np.float64]]  # (data) -> each channel's length, m
    velocity_m_s: Callable[[Any], NDArray[np.float64]]  # (data) -> each channel's length velocity, m/s
    tension_n: Callable[[Any], NDArray[np.float64]]  # (data) -> each channel's tension, N (pulling positive)
    apply: Callable[[Any, NDArray[np.float64]], None]  # (data, target_m): targets -> controls
    #: True: ``apply`` runs before every physics step (a servo in the driver); False: once a period
    servo_each_step: bool = False


class SimHandModel:
    """Base of every simulated hand (see the module doc); subclasses set the class attributes."""

    name: str = ""
    order: int = 100
    description: str = ""
    grip_point_hand: NDArray[np.float64] = np.zeros(3)
    #: contact attributes every tool geom touching this hand takes beyond the scene's own
    tool_contact: dict[str, Any] = {}
    #: config overrides of ``--hand NAME`` beyond its sizes (``section.field`` -> value); a hand
    #: whose sizes do not depend on its settings may give them here (``hand.n_muscles``, ``hand.n_loadcells``)
    preset: dict[str, Any] = {}
    #: modules the hand needs beyond mujoco (checked before a command starts, with the pip extra)
    needs: tuple[str, ...] = ()
    #: the grasp: the targets close at this speed until each channel pulls the tool's grasp tension
    #: for ``grasp_hold_s`` (0: the first step it does)
    grasp_rate_m_s: float = 0.05
    grasp_hold_s: float = 0.0

    def settings(self, hands_cfg: dict[str, Any] | None = None) -> Any:
        """The hand's own settings from the config's ``hands.<name>`` section (default: none)."""
        return None

    def sizes(self, settings: Any = None) -> tuple[int, int]:
        """(channels, load cells) with ``settings`` (default: the preset's ``hand`` sizes)."""
        return int(self.preset["hand.n_muscles"]), int(self.preset["hand.n_loadcells"])

    def loadcell_pos_mm(self, settings: Any = None) -> list[list[float]] | None:
        """Each load cell's place at a power grasp, hand frame, mm from ``grip_point_hand`` (the
        layout the holding quantities come from: shared/contracts/holding.py); None: not declared."""
        return None

    def spec(self, settings: Any = None) -> Any:
        """The hand in its world, an uncompiled ``mujoco.MjSpec`` (see the module doc)."""
        raise NotImplementedError

    def bind(self, model: Any, settings: Any = None) -> HandBinding:
        """The hand's signals on a compiled model of its ``spec()`` with a tool."""
        raise NotImplementedError

    def before_grasp(self, model: Any, data: Any, settings: Any = None) -> None:
        """Put the hand in its pre-grasp posture (default: as built)."""

    def placement_weld(self, eq: Any) -> None:
        """Adjust the weld that holds the tool in place during the grasp (default: as MjSpec makes it)."""

    def digest(self) -> bytes:
        """What the hand's physics is made of, for :func:`~grasp_stabilizer.services.sim_hand.scene.physics_digest`
        (default: this file)."""
        import inspect

        return Path(inspect.getfile(type(self))).read_bytes()


_HANDS: Registry[SimHandModel] = Registry("hand", lambda a, b: type(a) is type(b), order=lambda h: (h.order, h.name))
HANDS = _HANDS.items
register, get, names = _HANDS.register, _HANDS.get, _HANDS.names


def default() -> str:
    """The hand a command simulates when none is named: the first by order (the project's hand)."""
    return names()[0]


def preset(name: str, hands_cfg: dict[str, Any] | None = None) -> dict[str, Any]:
    """``--hand NAME``'s config overrides: its preset, its sizes with the settings of the config's
    ``hands`` sections (``hands_cfg``), and ``sim_hand.hand`` itself."""
    hand = get(name)
    settings = hand.settings(hands_cfg or {})
    n, n_cells = hand.sizes(settings)
    out = {**hand.preset, "hand.n_muscles": n, "hand.n_loadcells": n_cells, "sim_hand.hand": name}
    layout = hand.loadcell_pos_mm(settings)
    return out if layout is None else {**out, "hand.loadcell_pos_mm": layout}


# every module of this package is a hand file: importing it registers its hand
for _mod in sorted(m.name for m in pkgutil.iter_modules(__path__)):
    if not _mod.startswith("_"):
        importlib.import_module(f"{__name__}.{_mod}")

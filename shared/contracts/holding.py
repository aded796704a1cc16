"""What the load cells say about how a tool sits in the grip: the holding quantities.

A load cell reads the normal force of the contact inside its zone, nothing about where the tool is.
But the cells sit at known places around the handle, so their readings together say where the
grip's pressure is and whether it balances:

* ``cop_along_mm``: the centre of pressure along the handle (the hand frame's y), mm from the grip
  point. A tool that slides or tips along its axis moves it.
* ``net_x_n``, ``net_z_n``: the net normal force across the handle, N. Each cell pushes the tool
  towards the handle's axis; a squeeze that balances sums to the tool's load, one that does not
  pushes the tool out of the fist (a squeeze can eject a tool).
* ``tilt_x_nm``, ``tilt_z_nm``: the moment of those forces about the grip point, N m: the grip's
  pull to turn the tool about an axis across the handle.

All but the centre of pressure are linear in the cells (``H = W C``), so the stabilizer's search
can price them in its objective as exactly as ``L_grasp`` (services/optimizer/engine/holding.py);
the centre of pressure is their ratio to the summed cells, for people and the forecast.

The layout is the hand's (``hand.loadcell_pos_mm``: each cell's place in the hand frame, mm from
the grip point, at the grasp): a simulated hand declares it in its preset, a real hand in its
config. The hand frame is the same for every hand: the palm faces +x, the fingers point +z when
open, the handle's axis in a power grasp is y (docs/hands.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from grasp_stabilizer.shared.contracts.units import loadcell_model_to_n

#: the linear holding quantities, in the order of ``HoldingLayout.W``'s rows
LINEAR: Final[tuple[str, ...]] = ("net_x_n", "net_z_n", "tilt_x_nm", "tilt_z_nm")
#: every holding quantity a :class:`HoldingLayout` computes, in order
NAMES: Final[tuple[str, ...]] = ("cop_along_mm", *LINEAR)


@dataclass(frozen=True)
class HoldingLayout:
    """The hand's load cells around the handle, and the holding quantities they give (module doc).

    ``pos_mm (n_c, 3)``: each cell's place in the hand frame, mm from the grip point. A cell on the
    handle's axis (no direction across it) pushes no way: its net-force row is zero.
    """

    pos_mm: NDArray[np.float64]

    def __post_init__(self) -> None:
        p = np.asarray(self.pos_mm, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0 or not np.all(np.isfinite(p)):
            raise ValueError(f"a load-cell layout is one finite (x, y, z) in mm per cell, got shape {p.shape}")
        object.__setattr__(self, "pos_mm", p)

    @classmethod
    def from_config(cls, hand: object) -> "HoldingLayout | None":
        """The layout of the config's ``hand`` section (None when it declares none)."""
        pos = getattr(hand, "loadcell_pos_mm", None)
        return None if pos is None else cls(np.asarray(pos, dtype=np.float64))

    @property
    def n_cells(self) -> int:
        return int(len(self.pos_mm))

    @property
    def inward(self) -> NDArray[np.float64]:
        """``(n_c, 2)``: the unit direction (x, z) in which each cell pushes the tool: towards the
        handle's axis."""
        r = self.pos_mm[:, [0, 2]]
        norm = np.linalg.norm(r, axis=1, keepdims=True)
        return np.where(norm > 1e-9, -r / np.maximum(norm, 1e-9), 0.0)

    @property
    def W(self) -> NDArray[np.float64]:
        """``(4, n_c)``: the linear quantities (:data:`LINEAR`) per newton on each cell: the net
        force across the handle (N per N) and its moment about the grip point (N m per N)."""
        n = self.inward
        y_m = self.pos_mm[:, 1] * 1e-3
        # r x f for f along (n_x, 0, n_z): (y n_z, z n_x - x n_z, -y n_x); a push towards the axis has
        # no moment about the axis itself, so the two across it are what turns the tool
        return np.stack([n[:, 0], n[:, 1], y_m * n[:, 1], -y_m * n[:, 0]])

    def quantities(self, loadcell_n: ArrayLike) -> NDArray[np.float64]:
        """The holding quantities (:data:`NAMES`) of readings ``(..., n_c)`` in N: ``(..., 5)``. The
        centre of pressure of a grip that touches nothing is the grip point's (0)."""
        c = np.asarray(loadcell_n, dtype=np.float64)
        if c.shape[-1] != self.n_cells:
            raise ValueError(f"{c.shape[-1]} load cells given, the layout has {self.n_cells}")
        total = c.sum(axis=-1)
        moment = c @ self.pos_mm[:, 1]
        cop = np.where(total > 1e-9, moment / np.where(total > 1e-9, total, 1.0), 0.0)
        lin = c @ self.W.T
        return np.concatenate([cop[..., None], lin], axis=-1)

    def of_states(self, s: ArrayLike, n_muscles: int) -> NDArray[np.float64]:
        """The holding quantities of contact states ``s (..., n_muscles + n_c)`` in model units
        (tensions, then the load cells in N/10): what the trainer and the forecast read them from."""
        return self.quantities(loadcell_model_to_n(np.asarray(s, dtype=np.float64)[..., n_muscles:]))


def holding_band(
    layout: HoldingLayout, episodes_loadcell_n: Sequence[ArrayLike], percentiles: tuple[float, float] = (0.5, 99.5)
) -> list[tuple[float, float]] | None:
    """The range in which the linear holding quantities (:data:`LINEAR`) moved in recorded task
    data: each quantity's change from its episode's first reading (the grasp the episode starts
    from), between the two ``percentiles`` over every step of every episode, widened to hold 0
    (the grasp itself). The grip forecast calls a predicted grip inside it one like those
    recorded. The steps are not labelled: an episode ends where the hand lost the tool, but the
    tool may have slid before that, and the band then holds sliding too. None without a reading."""
    dev = [layout.quantities(np.asarray(c, dtype=np.float64))[:, 1:] for c in episodes_loadcell_n if len(c)]
    dev = [d - d[:1] for d in dev]
    if not dev:
        return None
    lo, hi = np.percentile(np.concatenate(dev), percentiles, axis=0)
    return [(min(float(a), 0.0), max(float(b), 0.0)) for a, b in zip(lo, hi)]


def band_margin(deviation: ArrayLike, band: Sequence[tuple[float, float]]) -> float:
    """How much of the band ``deviation (..., 4)`` of the linear quantities uses at most: 0 at the
    grasp's, 1 on an edge, above 1 outside (each side against its own edge)."""
    d = np.asarray(deviation, dtype=np.float64)
    lo = np.array([b[0] for b in band])
    hi = np.array([b[1] for b in band])
    eps = 1e-9
    use = np.where(d >= 0, d / np.maximum(hi, eps), d / np.minimum(lo, -eps))
    return float(np.max(use)) if use.size else 0.0


def check_layout(pos_mm: Sequence[Sequence[float]] | None, n_loadcells: int) -> None:
    """Refuse a layout that does not give one (x, y, z) per load cell (a config check)."""
    if pos_mm is None:
        return
    p = np.asarray(pos_mm, dtype=np.float64)
    if p.shape != (n_loadcells, 3):
        raise ValueError(
            f"hand.loadcell_pos_mm must give (x, y, z) mm for each of the {n_loadcells} load cells, got shape {p.shape}"
        )
    HoldingLayout(p)

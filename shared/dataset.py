"""Recorded sequences: the contract between the search collector and the trainer.

One :class:`Episode` is a run of consecutive control steps, all in model units:
``s[t]`` the contact state measured at step t, ``i[t]`` the control state, and ``u[t]`` the command
in effect from step t to step t+1 (what the controller chose after seeing step t-1, applied with
the paper's one-step delay). Windows for training never cross episodes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Episode:
    """Consecutive steps ``s (N, contact_dim)``, ``i (N, control_dim)``, ``u (N, n_muscles)``."""

    s: NDArray[np.float64]
    i: NDArray[np.float64]
    u: NDArray[np.float64]
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.s)
        if not (len(self.i) == len(self.u) == n):
            raise ValueError(f"episode arrays differ in length: s {len(self.s)}, i {len(self.i)}, u {len(self.u)}")
        for name in ("s", "i", "u"):
            a = getattr(self, name)
            if a.ndim != 2:
                raise ValueError(f"episode {name} must be 2-D (steps, dim), got shape {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"episode {name} holds non-finite values")

    def __len__(self) -> int:
        return len(self.s)

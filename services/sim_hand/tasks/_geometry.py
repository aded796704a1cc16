"""Small rotation helpers the task files share (a leading underscore: not a task)."""

from __future__ import annotations

import numpy as np


def quat_about_x(deg: float) -> np.ndarray:
    a = np.radians(deg) / 2
    return np.array([np.cos(a), np.sin(a), 0.0, 0.0])


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    import mujoco

    out = np.zeros(3)
    mujoco.mju_rotVecQuat(out, np.asarray(v, dtype=np.float64), np.asarray(q, dtype=np.float64))
    return out

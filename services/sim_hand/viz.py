"""What the 3D view shows of the simulation, as plain arrays (no rerun here): every box and
capsule with its world pose, and the contact forces as arrows. Extracted on the sim's thread
once per control step; turned into Rerun archetypes by the monitor's worker."""

from __future__ import annotations

from typing import Any

import numpy as np

ARROW_M_PER_N = 0.004  # 1 N of contact force is drawn as 4 mm


def _quats_xyzw(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (n, 3, 3) -> unit quaternions (n, 4) as x, y, z, w (vectorised)."""
    w = np.sqrt(np.maximum(0.0, 1.0 + R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2])) / 2
    x = np.sqrt(np.maximum(0.0, 1.0 + R[:, 0, 0] - R[:, 1, 1] - R[:, 2, 2])) / 2
    y = np.sqrt(np.maximum(0.0, 1.0 - R[:, 0, 0] + R[:, 1, 1] - R[:, 2, 2])) / 2
    z = np.sqrt(np.maximum(0.0, 1.0 - R[:, 0, 0] - R[:, 1, 1] + R[:, 2, 2])) / 2
    x = np.copysign(x, R[:, 2, 1] - R[:, 1, 2])
    y = np.copysign(y, R[:, 0, 2] - R[:, 2, 0])
    z = np.copysign(z, R[:, 1, 0] - R[:, 0, 1])
    return np.stack([x, y, z, w], axis=1)


def scene_arrays(m: Any, d: Any) -> dict[str, Any]:
    import mujoco

    G = mujoco.mjtGeom
    R = d.geom_xmat.reshape(-1, 3, 3)
    box = np.flatnonzero(m.geom_type == G.mjGEOM_BOX)
    cap = np.flatnonzero(m.geom_type == G.mjGEOM_CAPSULE)
    half = m.geom_size[cap, 1]
    boxes = {"centers": d.geom_xpos[box].copy(), "half_sizes": m.geom_size[box].copy(), "quaternions": _quats_xyzw(R[box])}
    # Rerun's capsule starts at its translation and runs +z for its length
    caps = {
        "translations": d.geom_xpos[cap] - R[cap][:, :, 2] * half[:, None],
        "lengths": 2 * half,
        "radii": m.geom_size[cap, 0].copy(),
        "quaternions": _quats_xyzw(R[cap]),
    }
    origins, vectors = [], []
    f6 = np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        mujoco.mj_contactForce(m, d, i, f6)
        if f6[0] > 0.05:
            origins.append(c.pos.copy())
            vectors.append(c.frame[:3] * f6[0] * ARROW_M_PER_N)
    return {"boxes": boxes, "capsules": caps, "contacts": (origins, vectors)}


def log_scene(rr: Any, rec: Any, arrays: dict[str, Any]) -> None:
    b, c = arrays["boxes"], arrays["capsules"]
    if len(b["centers"]):
        rec.log("sim/boxes", rr.Boxes3D(centers=b["centers"], half_sizes=b["half_sizes"], quaternions=b["quaternions"], fill_mode="solid"))
    if len(c["translations"]):
        rec.log("sim/capsules", rr.Capsules3D(translations=c["translations"], lengths=c["lengths"], radii=c["radii"], quaternions=c["quaternions"]))
    origins, vectors = arrays["contacts"]
    rec.log("sim/contact_forces", rr.Arrows3D(origins=origins or np.zeros((0, 3)), vectors=vectors or np.zeros((0, 3)), colors=[[255, 80, 40]]))

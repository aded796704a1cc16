"""What the 3D view shows of the simulation, as plain arrays (no rerun here): every box and
capsule with its world pose, and the contact forces as arrows. Extracted on the sim's thread
once per control step; turned into Rerun archetypes by the monitor's worker."""

from __future__ import annotations

from typing import Any

import numpy as np

ARROW_M_PER_N = 0.01  # 1 N of contact force is drawn as 1 cm: the few-newton contacts read at a glance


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


#: What the 3D view draws, by part: each its own entity (sim/hand, sim/tool, sim/world), so the
#: viewer can hide one; the hand in one cool colour, the tool in its model colours (warm), the
#: contact forces bright red and thick enough to read at a glance.
HAND_RGBA = (120, 160, 215, 255)
CONTACT_RGBA = (230, 20, 60, 255)
CONTACT_RADIUS_M = 0.0025
PARTS = ("hand", "tool", "world")


def part_of_geoms(m: Any) -> np.ndarray:
    """Each geom's part: the tool's free body, the hand's free body, or the world (the target, the floor)."""
    import mujoco

    root = m.body_rootid[m.geom_bodyid]
    tool = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "tool")
    hand = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "hand")
    return np.where(root == tool, "tool", np.where(root == hand, "hand", "world"))


def _colours(m: Any, idx: np.ndarray, part: str) -> np.ndarray:
    if part == "hand":
        return np.tile(np.array(HAND_RGBA, dtype=np.uint8), (len(idx), 1))
    return np.clip(m.geom_rgba[idx] * 255, 0, 255).astype(np.uint8)


def scene_arrays(m: Any, d: Any, parts: np.ndarray | None = None) -> dict[str, Any]:
    """The scene at this instant: boxes and capsules per part with their world poses and colours,
    and every contact force above 0.05 N as an arrow (``ARROW_M_PER_N``). ``parts``: from
    :func:`part_of_geoms` (computed once per model by the caller; here when not given)."""
    import mujoco

    G = mujoco.mjtGeom
    if parts is None:
        parts = part_of_geoms(m)
    R = d.geom_xmat.reshape(-1, 3, 3)
    out: dict[str, Any] = {}
    for part in PARTS:
        box = np.flatnonzero((m.geom_type == G.mjGEOM_BOX) & (parts == part))
        cap = np.flatnonzero((m.geom_type == G.mjGEOM_CAPSULE) & (parts == part))
        half = m.geom_size[cap, 1]
        out[part] = {
            "boxes": {
                "centers": d.geom_xpos[box].copy(),
                "half_sizes": m.geom_size[box].copy(),
                "quaternions": _quats_xyzw(R[box]),
                "colors": _colours(m, box, part),
            },
            # Rerun's capsule starts at its translation and runs +z for its length
            "capsules": {
                "translations": d.geom_xpos[cap] - R[cap][:, :, 2] * half[:, None],
                "lengths": 2 * half,
                "radii": m.geom_size[cap, 0].copy(),
                "quaternions": _quats_xyzw(R[cap]),
                "colors": _colours(m, cap, part),
            },
        }
    origins, vectors = [], []
    f6 = np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        mujoco.mj_contactForce(m, d, i, f6)
        if f6[0] > 0.05:
            origins.append(c.pos.copy())
            vectors.append(c.frame[:3] * f6[0] * ARROW_M_PER_N)
    out["contacts"] = (origins, vectors)
    return out


def log_scene(rr: Any, rec: Any, arrays: dict[str, Any]) -> None:
    for part in PARTS:
        b, c = arrays[part]["boxes"], arrays[part]["capsules"]
        if len(b["centers"]):
            rec.log(
                f"sim/{part}/boxes",
                rr.Boxes3D(
                    centers=b["centers"],
                    half_sizes=b["half_sizes"],
                    quaternions=b["quaternions"],
                    colors=b["colors"],
                    fill_mode="solid",
                ),
            )
        if len(c["translations"]):
            rec.log(
                f"sim/{part}/capsules",
                rr.Capsules3D(
                    translations=c["translations"],
                    lengths=c["lengths"],
                    radii=c["radii"],
                    quaternions=c["quaternions"],
                    colors=c["colors"],
                    fill_mode="solid",
                ),
            )
    origins, vectors = arrays["contacts"]
    rec.log(
        "sim/contact_forces",
        rr.Arrows3D(
            origins=origins or np.zeros((0, 3)),
            vectors=vectors or np.zeros((0, 3)),
            colors=[CONTACT_RGBA],
            radii=[CONTACT_RADIUS_M],
        ),
    )

"""A still picture of a recording, for where the Rerun viewer cannot render (no GPU, no display):
the 3D scene at one step beside the time series the viewer's default blueprint shows. Reads the
``.rrd`` itself (``rerun.chunk.RrdReader``), so it shows exactly what was recorded."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np


def read_recording(path: str | Path) -> dict[str, list[tuple[int, Any]]]:
    """Entity -> [(step, {component: value})] for every non-static row on the ``step`` timeline."""
    from rerun.chunk import RrdReader

    out: dict[str, list[tuple[int, Any]]] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for chunk in RrdReader(str(path)).stream().to_chunks():
            if chunk.is_static:
                continue
            batch = chunk.to_record_batch()
            names = batch.schema.names
            if "step" not in names:
                continue
            comps = [n for n in names if ":" in n]
            cols = {n: batch.column(n).to_pylist() for n in comps}
            for r, step in enumerate(batch.column("step").to_pylist()):
                out.setdefault(str(chunk.entity_path), []).append((int(step), {n.split(":", 1)[1]: cols[n][r] for n in comps}))
    for rows in out.values():
        rows.sort(key=lambda x: x[0])
    return out


def _series(rec: dict[str, list[tuple[int, Any]]], entity: str, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
    rows = [(s, v["scalars"]) for s, v in rec.get(entity, []) if lo <= s <= hi and v.get("scalars") is not None]
    if not rows:
        return np.zeros(0), np.zeros((0, 1))
    return np.array([r[0] for r in rows]), np.array([r[1] for r in rows], dtype=float)


def _z_axis(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q.T
    return np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=-1)


def plot_recording(path: str | Path, png: str | Path, last_steps: int = 301) -> Path:
    """Render the last ``last_steps`` control steps of a recording (the last trial of a demo)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec = read_recording(path)
    if "/hand/C" not in rec:
        raise ValueError(f"{path} has no /hand/C: not a grasp-stabilizer recording?")
    hi = rec["/hand/C"][-1][0]
    lo = hi - last_steps + 1
    fig = plt.figure(figsize=(15, 8.5))
    gs = fig.add_gridspec(4, 2, width_ratios=[1.0, 1.3])
    ax3 = fig.add_subplot(gs[:, 0], projection="3d")
    scene_rows = [r for r in rec.get("/sim/hand/capsules", []) if lo <= r[0] <= hi]
    if scene_rows:
        step = scene_rows[-1][0]
        t = np.zeros((0, 3))
        for part, colour in (("hand", "#7aa0d7"), ("tool", "#7a4a2a")):
            caps = dict(rec.get(f"/sim/{part}/capsules", [])).get(step)
            if caps is None:
                continue
            tp = np.array(caps["translations"])
            ends = tp + _z_axis(np.array(caps["quaternions"])) * np.array(caps["lengths"])[:, None]
            for a, b, r in zip(tp, ends, caps["radii"]):
                ax3.plot(*zip(a, b), color=colour, linewidth=max(2.0, r * 900), solid_capstyle="round")
            t = np.vstack([t, tp])
        for part, colour in (("hand", "#7aa0d7"), ("tool", "#666670"), ("world", "#a08060")):
            boxes = dict(rec.get(f"/sim/{part}/boxes", [])).get(step)
            if boxes is not None:
                ax3.scatter(*np.array(boxes["centers"]).T, marker="s", s=40, color=colour)
        arrows = dict(rec.get("/sim/contact_forces", []))
        if step in arrows and arrows[step].get("origins"):
            o, v = np.array(arrows[step]["origins"]), np.array(arrows[step]["vectors"])
            ax3.quiver(*o.T, *v.T, color="#ff5028", linewidth=1.5)
        centre = t.mean(axis=0)
        span = 0.12
        ax3.set_xlim(centre[0] - span, centre[0] + span)
        ax3.set_ylim(centre[1] - span, centre[1] + span)
        ax3.set_zlim(centre[2] - span, centre[2] + span)
        ax3.set_title(f"/sim at step {step}: hand, tool, contact forces")
    ax3.set_xlabel("x (m)")
    ax3.set_ylabel("y (m)")

    panels = [
        ("load cells /hand/C vs /keep/C (N/10)", ["/hand/C", "/keep/C"]),
        ("command /command/u (mm/10)", ["/command/u"]),
        ("/loss/L_eval and /loss/L_opt", ["/loss/L_eval", "/loss/L_opt"]),
        ("/timing/latency_ms and /timing/opt_ms", ["/timing/latency_ms", "/timing/opt_ms"]),
    ]
    for row, (title, entities) in enumerate(panels):
        ax = fig.add_subplot(gs[row, 1])
        for e in entities:
            steps, vals = _series(rec, e, lo, hi)
            if not len(steps):
                continue
            style = dict(linestyle="--", linewidth=0.8) if e.startswith("/keep") else dict(linewidth=1.0)
            if vals.shape[1] > 1:
                ax.plot(steps, vals, **style)
            else:
                ax.plot(steps, vals[:, 0], label=e, **style)
        if any(len(_series(rec, e, lo, hi)[0]) and _series(rec, e, lo, hi)[1].shape[1] == 1 for e in entities):
            ax.legend(loc="upper left", fontsize=8)
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    fig.axes[-1].set_xlabel("control step")
    fig.suptitle(f"{Path(path).name}: the last {last_steps} steps, as the viewer's default layout shows them")
    fig.tight_layout()
    out = Path(png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out

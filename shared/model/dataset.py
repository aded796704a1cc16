"""Recorded sequences and their files: the contract between the search collector and the trainer.

One :class:`Episode` is a run of consecutive control steps, all in model units:
``s[t]`` the contact state measured at step t, ``i[t]`` the control state, and ``u[t]`` the command
in effect from step t to step t+1 (what the controller chose after seeing step t-1, applied with
the paper's one-step delay). Windows for training never cross episodes.

On disk a dataset is a folder of Parquet parts, written as the search goes:

``<root>/<dataset_id>/part-00000.parquet, part-00001.parquet, ...`` each a complete Parquet file
of one row group, so a crash loses at most the group being filled; ``meta.json`` holds the
metadata (tool, search mode, rate, units, seed, schema version) and ``done`` marks a finished
recording. Rows are ``(step, hand_time_s, s, i, u)`` in model units; row t's ``u`` is the command in
effect from step t to t+1.
"""

from __future__ import annotations

import io
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from grasp_stabilizer.shared.contracts.units import MODEL_UNITS

#: the ground-truth columns a recording may carry per row (``truth``; optional: a simulator's, or a
#: tracker's on a real hand): the tool's slide along the handle (mm) and its turn (deg) since the grasp
TRUTH_FIELDS = ("slide_mm", "turn_deg")


@dataclass(frozen=True)
class Episode:
    """Consecutive steps ``s (N, contact_dim)``, ``i (N, control_dim)``, ``u (N, n_muscles)``."""

    s: NDArray[np.float64]
    i: NDArray[np.float64]
    u: NDArray[np.float64]
    meta: dict[str, Any] = field(default_factory=dict)
    #: the arm's plan per step ``(N, plan features)``: row t describes the period t -> t+1 (the
    #: first row of the plan published with reading t); None where none was recorded (no motion)
    plan: NDArray[np.float64] | None = None
    #: ground truth of the tool's pose per step ``(N, 2)``: :data:`TRUTH_FIELDS` (slide along the
    #: handle, mm; turn, deg; since the grasp), NaN where none came; None where the hand has none
    #: (a real hand without a tracker). What labels the grip forecast's calibration (docs/holding.md).
    truth: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        n = len(self.s)
        if not (len(self.i) == len(self.u) == n):
            raise ValueError(f"episode arrays differ in length: s {len(self.s)}, i {len(self.i)}, u {len(self.u)}")
        if self.plan is not None and len(self.plan) != n:
            raise ValueError(f"episode plan has {len(self.plan)} rows for {n} steps")
        if self.truth is not None and self.truth.shape != (n, len(TRUTH_FIELDS)):
            raise ValueError(f"episode truth has shape {self.truth.shape}, want ({n}, {len(TRUTH_FIELDS)})")
        for name in ("s", "i", "u") + (("plan",) if self.plan is not None else ()):
            a = getattr(self, name)
            if a.ndim != 2:
                raise ValueError(f"episode {name} must be 2-D (steps, dim), got shape {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"episode {name} holds non-finite values")

    def __len__(self) -> int:
        return len(self.s)


DATASET_SCHEMA = "grasp.dataset/1"
_ID = re.compile(r"^[A-Za-z0-9_.-]{1,80}$")


class DatasetError(ValueError):
    """Unknown, malformed or unreadable dataset."""


def check_id(dataset_id: str) -> str:
    if not _ID.match(dataset_id):
        raise DatasetError(f"invalid dataset id {dataset_id!r}: letters, digits, '_', '-', '.' only")
    return dataset_id


class DatasetWriter:
    """Appends rows and flushes a Parquet part every ``group_steps`` rows."""

    def __init__(self, root: str | Path, dataset_id: str, meta: dict[str, Any], group_steps: int = 50, resume: bool = False):
        import pyarrow  # noqa: F401  (fail early if the extra is missing)
        import pyarrow.parquet as pq

        self.dir = Path(root) / check_id(dataset_id)
        self.group_steps = group_steps
        self._rows: list[tuple[int, float, list[float], list[float], list[float], list[float], list[float]]] = []
        self._parts = 0
        self.rows = 0
        self.written = 0  # rows in whole parts on disk
        if resume and (self.dir / "meta.json").exists():
            # a recording that was cut short: keep every whole part, drop a half-written one,
            # and go on with new parts after them (the old ones are never rewritten)
            if (self.dir / "done").exists():
                raise DatasetError(f"dataset {dataset_id!r} is complete; nothing to resume")
            for tmp in self.dir.glob("part-*.tmp"):
                tmp.unlink()
            parts = sorted(self.dir.glob("part-*.parquet"))
            self._parts = int(parts[-1].stem.split("-")[1]) + 1 if parts else 0
            self.rows = self.written = sum(pq.read_metadata(p).num_rows for p in parts)
            self.meta = json.loads((self.dir / "meta.json").read_text())
            self.meta.setdefault("resumed_at_rows", []).append(self.rows)
        else:
            if self.dir.exists():
                raise DatasetError(f"dataset {dataset_id!r} exists already")
            self.dir.mkdir(parents=True)
            self.meta = {"schema": DATASET_SCHEMA, "units": MODEL_UNITS, **meta}
        tmp_meta = self.dir / "meta.json.tmp"
        tmp_meta.write_text(json.dumps(self.meta, indent=2))
        tmp_meta.replace(self.dir / "meta.json")

    def add(
        self,
        step: int,
        hand_time_s: float,
        s: list[float],
        i: list[float],
        u: list[float],
        plan: list[float] | None = None,
        truth: list[float] | None = None,
    ) -> None:
        """One row; ``plan``: the arm's plan for the period this row's ``u`` is in effect (the first
        row of ``arm/plan`` at this step), or None (no plan came: the reader takes no motion);
        ``truth``: the tool's pose at this step (:data:`TRUTH_FIELDS`), or None (none came)."""
        self._rows.append(
            (
                step,
                hand_time_s,
                list(s),
                list(i),
                list(u),
                [] if plan is None else list(plan),
                [] if truth is None else list(truth),
            )
        )
        self.rows += 1
        if len(self._rows) >= self.group_steps:
            self.flush()

    def flush(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self._rows:
            return
        cols = list(zip(*self._rows))
        table = pa.table(
            {
                "step": pa.array(cols[0], pa.int64()),
                "hand_time_s": pa.array(cols[1], pa.float64()),
                "s": pa.array(cols[2], pa.list_(pa.float64())),
                "i": pa.array(cols[3], pa.list_(pa.float64())),
                "u": pa.array(cols[4], pa.list_(pa.float64())),
                "plan": pa.array(cols[5], pa.list_(pa.float64())),
                "truth": pa.array(cols[6], pa.list_(pa.float64())),
            }
        )
        path = self.dir / f"part-{self._parts:05d}.parquet"
        tmp = path.with_suffix(".tmp")
        try:
            pq.write_table(table, tmp)
        except BaseException:
            tmp.unlink(missing_ok=True)  # a full disk must not keep half a part (and the space)
            raise
        tmp.replace(path)  # a part is either whole or absent
        self._parts += 1
        self.written += len(self._rows)
        self._rows = []

    def close(self) -> None:
        self.flush()
        tmp_meta = self.dir / "meta.json.tmp"  # what was learnt while recording (e.g. a release)
        tmp_meta.write_text(json.dumps(self.meta, indent=2))
        tmp_meta.replace(self.dir / "meta.json")
        (self.dir / "done").write_text(str(self.rows))


def list_datasets(root: str | Path) -> list[str]:
    r = Path(root)
    return sorted(p.name for p in r.iterdir() if (p / "meta.json").exists()) if r.exists() else []


def _read_table(root: str | Path, dataset_id: str) -> Any:
    import pyarrow as pa
    import pyarrow.parquet as pq

    d = Path(root) / check_id(dataset_id)
    if not (d / "meta.json").exists():
        raise DatasetError(f"unknown dataset {dataset_id!r}")
    parts = sorted(d.glob("part-*.parquet"))
    if not parts:
        raise DatasetError(f"dataset {dataset_id!r} has no rows yet")
    table = pa.concat_tables([pq.read_table(p) for p in parts])
    meta = json.loads((d / "meta.json").read_text())
    return table.replace_schema_metadata({"grasp": json.dumps(meta)})


def dataset_bytes(root: str | Path, dataset_id: str) -> tuple[bytes, int]:
    """One Parquet file of the whole dataset (metadata in its schema), and its row count."""
    import pyarrow.parquet as pq

    table = _read_table(root, dataset_id)
    buf = io.BytesIO()
    pq.write_table(table, buf)
    return buf.getvalue(), table.num_rows


def episodes_from_parquet(data: bytes) -> list[Episode]:
    """Read a served dataset back as episodes of consecutive steps (split where a step is missing,
    so that no training window spans a gap)."""
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(io.BytesIO(data))
    except Exception as err:
        raise DatasetError(f"not a readable Parquet dataset: {err}") from None
    raw_meta = (table.schema.metadata or {}).get(b"grasp", b"{}")
    meta = json.loads(raw_meta)
    if meta.get("schema") != DATASET_SCHEMA:
        raise DatasetError(f"dataset schema {meta.get('schema')!r}, this software reads {DATASET_SCHEMA}")
    steps = np.array(table.column("step").to_pylist())
    as2d = lambda name: np.array(table.column(name).to_pylist(), dtype=np.float64)  # noqa: E731
    s, i, u = as2d("s"), as2d("i"), as2d("u")
    plan = None
    names = meta.get("plan_features") or []
    if names and "plan" in table.column_names:  # rows without a plan (none came) are taken as no motion
        rows = table.column("plan").to_pylist()
        plan = np.array([r if r and len(r) == len(names) else [0.0] * len(names) for r in rows], dtype=np.float64)
    truth = None
    if meta.get("truth_fields") == list(TRUTH_FIELDS) and "truth" in table.column_names:
        nan = [float("nan")] * len(TRUTH_FIELDS)
        truth = np.array([r if r and len(r) == len(nan) else nan for r in table.column("truth").to_pylist()], dtype=np.float64)
    cuts = np.flatnonzero(np.diff(steps) != 1) + 1
    bounds = [0, *cuts.tolist(), len(steps)]
    return [
        Episode(
            s=s[a:b],
            i=i[a:b],
            u=u[a:b],
            meta={**meta, "first_step": int(steps[a])},
            plan=None if plan is None else plan[a:b],
            truth=None if truth is None else truth[a:b],
        )
        for a, b in zip(bounds[:-1], bounds[1:])
        if b > a
    ]


def load_episodes(root: str | Path, dataset_id: str) -> list[Episode]:
    data, _ = dataset_bytes(root, dataset_id)
    return episodes_from_parquet(data)

"""The dataset files under faults: what a collector reports written is on disk, whole."""

from __future__ import annotations

import errno

import pytest

from grasp_stabilizer.shared.model import dataset as ds


def _rows(writer: ds.DatasetWriter, n: int, start: int = 0) -> None:
    for k in range(start, start + n):
        writer.add(k, 0.2 * k, [0.1] * 3, [0.2] * 4, [0.0] * 2)


def test_written_counts_rows_in_whole_parts_and_they_read_back(tmp_path):
    w = ds.DatasetWriter(tmp_path, "d1", {"tool": "t"}, group_steps=5)
    _rows(w, 12)
    assert (w.rows, w.written) == (12, 10)  # two parts on disk, two rows in memory
    assert sum(len(e) for e in ds.load_episodes(tmp_path, "d1")) == 10
    w.close()
    assert w.written == 12 and sum(len(e) for e in ds.load_episodes(tmp_path, "d1")) == 12


def test_a_full_disk_leaves_no_half_part_and_the_parts_before_it_whole(tmp_path, monkeypatch):
    import pyarrow.parquet as pq

    w = ds.DatasetWriter(tmp_path, "d2", {}, group_steps=5)
    _rows(w, 5)
    real = pq.write_table

    def full(table, where, **kw):  # type: ignore[no-untyped-def]
        real(table.slice(0, 1), where, **kw)  # some bytes reach the disk, then it is full
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(pq, "write_table", full)
    with pytest.raises(OSError, match="No space left"):
        _rows(w, 5, start=5)
    assert w.written == 5 and not list((tmp_path / "d2").glob("*.tmp"))
    monkeypatch.setattr(pq, "write_table", real)
    resumed = ds.DatasetWriter(tmp_path, "d2", {}, group_steps=5, resume=True)  # space back: it goes on
    assert resumed.written == 5
    _rows(resumed, 5, start=10)
    resumed.close()
    assert sum(len(e) for e in ds.load_episodes(tmp_path, "d2")) == 10


def test_a_full_disk_leaves_no_half_model(tmp_path, monkeypatch):
    from pathlib import Path

    from grasp_stabilizer.shared.contracts.config import build_config
    from grasp_stabilizer.shared.model.predictive_model import ModelHeader
    from grasp_stabilizer.shared.model.torch_model import save_model
    from tests.conftest import random_model

    cfg = build_config()
    real = Path.write_bytes

    def full(self, data):  # type: ignore[no-untyped-def]
        real(self, data[:10])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Path, "write_bytes", full)
    with pytest.raises(OSError, match="No space left"):
        save_model(tmp_path / "m.safetensors", random_model(cfg), ModelHeader.from_config(cfg, version="v1"))
    assert list(tmp_path.iterdir()) == []  # neither the model nor its half-written temp file

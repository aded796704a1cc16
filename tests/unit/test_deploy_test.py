"""make deploy-test where no Docker engine can run: one clear line, exit 0 (nothing built or started)."""

from __future__ import annotations

import shutil

from devtools import deploy_test


def test_without_an_engine_it_says_skipped_and_exits_0(monkeypatch, tmp_path, capsys):
    real_which = shutil.which
    monkeypatch.setattr(deploy_test.shutil, "which", lambda name: None if name in ("docker", "dockerd") else real_which(name))
    rc = deploy_test.main(["--json", str(tmp_path / "s.json")])
    out = capsys.readouterr().out
    assert rc == 0 and "skipped: no Docker engine" in out
    assert "build" not in out  # no stage ran


def test_an_engine_that_does_not_answer_and_cannot_be_started_is_a_skip_too(monkeypatch, tmp_path, capsys):
    class Failed:
        returncode = 1

    monkeypatch.setattr(deploy_test.subprocess, "run", lambda *a, **k: Failed())
    rc = deploy_test.main(["--no-start-engine", "--json", str(tmp_path / "s.json")])
    assert rc == 0 and "skipped: no Docker engine" in capsys.readouterr().out

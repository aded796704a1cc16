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


def test_the_upgrade_test_without_an_engine_is_a_skip_too(monkeypatch, tmp_path, capsys):
    from devtools import upgrade_test

    real_which = shutil.which
    monkeypatch.setattr(deploy_test.shutil, "which", lambda name: None if name in ("docker", "dockerd") else real_which(name))
    rc = upgrade_test.main(["--json", str(tmp_path / "s.json")])
    out = capsys.readouterr().out
    assert rc == 0 and "skipped: no Docker engine" in out and "unpack" not in out


def test_the_upgrade_test_unpacks_the_previous_release_whole_as_its_users_check_it_out(tmp_path):
    import subprocess

    import pytest

    from devtools import skew_test, upgrade_test

    try:
        tree = upgrade_test.unpack_tree(skew_test.PREVIOUS, tmp_path)
    except skew_test.Unavailable as err:
        pytest.skip(str(err))
    for f in ("docker-compose.yml", "deploy/Dockerfile", "deploy/compose.router-python.yml", "shared/contracts/codec.py"):
        want = subprocess.run(
            ["git", "-C", str(deploy_test.ROOT), "show", f"{skew_test.PREVIOUS.commit}:{f}"], capture_output=True, check=True
        ).stdout
        assert (tree / f).read_bytes() == want, f
    assert f"grasp-stabilizer-robot:{skew_test.PREVIOUS.number}" in (tree / "docker-compose.yml").read_text()

"""What the wheel installs, as a user installs it: one top-level import name, and a robot install
(``pip install .``, no extras) with a working CLI and hand-IO - without torch, mujoco or rerun."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _run(*argv: str, **kw) -> subprocess.CompletedProcess:  # type: ignore[no-untyped-def]
    return subprocess.run(list(argv), capture_output=True, text=True, timeout=600, **kw)


def test_the_wheel_has_one_import_name_and_the_robot_install_has_a_working_cli(tmp_path):
    # from a clean copy of the source, as an image build sees it: a stale build/ in the checkout
    # would hand setuptools files the package list forgets
    src = tmp_path / "src"
    for item in ("pyproject.toml", "README.md", "shared", "services", "apps"):
        if (ROOT / item).is_dir():
            shutil.copytree(ROOT / item, src / item, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            src.mkdir(exist_ok=True)
            shutil.copy2(ROOT / item, src / item)
    r = _run(sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path / "wheels"), str(src))
    assert r.returncode == 0, r.stderr
    (wheel,) = (tmp_path / "wheels").glob("grasp_stabilizer-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"grasp_stabilizer"}, top
    assert "grasp_stabilizer/services/hand_io/node.py" in names and "grasp_stabilizer/apps/cli.py" in names
    # every module and data file of the source is in the wheel (an editable install would hide a
    # missing subpackage or asset; the images install the wheel)
    source = {
        f"grasp_stabilizer/{p.relative_to(ROOT).as_posix()}"
        for top in ("shared", "services", "apps")
        for p in (ROOT / top).rglob("*")
        if p.suffix in (".py", ".xml", ".json") and "__pycache__" not in p.parts
    }
    assert source - set(names) == set(), f"not in the wheel: {sorted(source - set(names))}"

    venv = tmp_path / "robot"
    assert _run(sys.executable, "-m", "venv", str(venv)).returncode == 0
    py, cli = venv / "bin" / "python", venv / "bin" / "grasp-stabilizer"
    r = _run(str(py), "-m", "pip", "install", "-q", str(wheel))  # the base dependencies only
    assert r.returncode == 0, r.stderr
    heavy = _run(str(py), "-c", "import importlib.util as u; print([m for m in ('torch', 'mujoco', 'rerun') if u.find_spec(m)])")
    assert heavy.stdout.strip() == "[]", heavy.stdout
    for argv in (
        [str(cli), "--help"],
        [str(cli), "run", "hand_io", "--help"],
        [str(py), "-m", "grasp_stabilizer.services.hand_io", "--help"],
    ):
        r = _run(*argv, cwd=tmp_path)  # not the checkout: only what was installed
        assert r.returncode == 0 and "Traceback" not in r.stderr, (argv, r.stdout, r.stderr)
    assert "hand-IO" in r.stdout
    # a command that needs an extra says which one, in one line
    r = _run(str(cli), "sim", "run", cwd=tmp_path)
    assert r.returncode == 1 and "pip install 'grasp-stabilizer[sim]'" in r.stderr and "Traceback" not in r.stderr, r.stderr
    r = _run(str(cli), "run", "trainer", cwd=tmp_path)
    assert r.returncode == 1 and "grasp-stabilizer[ml]" in r.stderr, r.stderr

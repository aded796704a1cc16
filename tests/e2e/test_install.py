"""The product installs without the lab: the wheel built from this checkout holds the services,
the user CLI and the lab's code but none of the test rigs, and a fresh venv with the base
package only (no extras: no torch, mujoco, rerun or matplotlib) imports every service and runs
the user CLI. The base dependencies come from the package index; without one the test skips."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from tests.conftest import SOURCE_TREE

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.xdist_group(SOURCE_TREE)  # reads or writes the source tree while it runs (tests/conftest.py)
SERVICES = ("hand_io", "optimizer", "search_collector", "sim_hand", "trainer")


def _run(cmd: list[str], timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    # built from a copy: setuptools writes build/ and *.egg-info beside the sources it builds
    src = tmp_path_factory.mktemp("src") / "checkout"
    junk = shutil.ignore_patterns(
        ".git",
        ".venv*",
        "runs",
        "build",
        "*.egg-info",
        "__pycache__",
        ".pytest_cache",
        ".ruff_cache",
        ".hypothesis",
        "MUJOCO_LOG.TXT",
    )
    shutil.copytree(ROOT, src, ignore=junk)
    r = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", out, src])
    assert r.returncode == 0, r.stderr[-3000:]
    (whl,) = out.glob("grasp_stabilizer-*.whl")
    return whl


def test_the_wheel_holds_the_product_and_the_lab_and_no_rig(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    assert not [n for n in names if n.startswith(("devtools/", "tests/", "grasp_stabilizer/devtools"))]
    for must in (
        "grasp_stabilizer/services/hand_io/node.py",
        "grasp_stabilizer/apps/cli/__init__.py",
        "grasp_stabilizer/lab/experiment/run.py",
    ):
        assert must in names, must
    meta = next(n for n in names if n.endswith("METADATA"))
    text = zipfile.ZipFile(wheel).read(meta).decode()
    base = [ln for ln in text.splitlines() if ln.startswith("Requires-Dist:") and "extra ==" not in ln]
    assert not [ln for ln in base if any(h in ln for h in ("torch", "mujoco", "rerun", "matplotlib", "myo"))], base
    assert "Provides-Extra: lab" in text


def test_a_fresh_venv_with_the_base_package_runs_every_service_import_and_the_user_cli(wheel, tmp_path):
    venv = tmp_path / "venv"
    assert _run([sys.executable, "-m", "venv", venv]).returncode == 0
    py, cli = venv / "bin" / "python", venv / "bin" / "grasp-stabilizer"
    r = _run([py, "-m", "pip", "install", "-q", "--disable-pip-version-check", wheel], timeout=900)
    if r.returncode != 0 and any(
        s in r.stderr for s in ("Could not find a version", "No matching distribution", "Network", "connection")
    ):
        pytest.skip(f"no package index for the base dependencies: {r.stderr.strip().splitlines()[-1]}")
    assert r.returncode == 0, r.stderr[-3000:]
    code = (
        "import importlib, importlib.util\n"
        f"for s in {SERVICES!r}:\n"
        "    importlib.import_module(f'grasp_stabilizer.services.{s}')\n"
        "import grasp_stabilizer.services.hand_io.node, grasp_stabilizer.apps.cli\n"
        "missing = [m for m in ('torch', 'mujoco', 'rerun', 'matplotlib') if importlib.util.find_spec(m)]\n"
        "assert not missing, missing\n"
        "print('ok')\n"
    )
    r = _run([py, "-c", code])
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-3000:]
    r = _run([cli, "--help"])
    assert r.returncode == 0, r.stderr[-3000:]
    for cmd in ("collect", "train", "stabilize", "up", "demo", "config"):
        assert cmd in r.stdout, cmd
    r = _run([cli, "config"])  # a user command that needs no extra runs
    assert r.returncode == 0 and "controllers" in r.stdout, r.stderr[-2000:]

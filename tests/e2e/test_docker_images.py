"""The robot image, built for real on a Docker engine: the base dependencies only (no torch,
mujoco or rerun inside it) and a working ``grasp-stabilizer run hand_io --help``.

Skipped, with the reason, where no engine answers or no Python base image can be had. The base is
``$GS_PYTHON_IMAGE``, else python:3.11-slim (present or pullable), else the image
``deploy/make-base-image.sh`` makes by default (``local/python:3.11-bookworm``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TAG = "grasp-stabilizer-robot:test"


def _ok(*argv: str, timeout_s: float = 120) -> bool:
    try:
        return subprocess.run(list(argv), capture_output=True, timeout=timeout_s).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def _engine() -> str:
    if shutil.which("docker") is None:
        return "no docker client"
    if not _ok("docker", "info", timeout_s=30):
        return "no Docker engine answers (start dockerd; see deploy/README.md)"
    return ""


def _base() -> str | None:
    if os.environ.get("GS_PYTHON_IMAGE"):
        return os.environ["GS_PYTHON_IMAGE"]
    for image in ("python:3.11-slim", "local/python:3.11-bookworm"):
        if _ok("docker", "image", "inspect", image):
            return image
    return "python:3.11-slim" if _ok("docker", "pull", "python:3.11-slim", timeout_s=300) else None


def test_the_robot_image_is_light_and_its_hand_io_cli_works():
    why = _engine()
    if why:
        pytest.skip(why)
    base = _base()
    if base is None:
        pytest.skip(
            "no Python base image: python:3.11-slim cannot be pulled; make one with deploy/make-base-image.sh or set GS_PYTHON_IMAGE"
        )
    r = subprocess.run(
        [
            "docker",
            "build",
            "-q",
            "-f",
            "deploy/Dockerfile",
            "--target",
            "robot",
            "-t",
            TAG,
            "--build-arg",
            f"PYTHON_IMAGE={base}",
            ".",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    try:
        probe = (
            "import importlib.util as u, json; "
            "print(json.dumps({m: u.find_spec(m) is not None for m in ('torch', 'mujoco', 'rerun', 'zenoh', 'numpy')}))"
        )
        r = subprocess.run(["docker", "run", "--rm", TAG, "python", "-c", probe], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        found = json.loads(r.stdout)
        assert not found["torch"] and not found["mujoco"] and not found["rerun"], found
        assert found["zenoh"] and found["numpy"], found  # and it does hold what hand_io needs
        r = subprocess.run(
            ["docker", "run", "--rm", TAG, "grasp-stabilizer", "run", "hand_io", "--help"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
        assert "Usage" in r.stdout and "service" in r.stdout, r.stdout
        r = subprocess.run(
            ["docker", "run", "--rm", TAG, "python", "-m", "grasp_stabilizer.services.hand_io", "--help"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode == 0 and "hand-IO" in r.stdout, (r.stdout, r.stderr)
        r = subprocess.run(["docker", "run", "--rm", TAG, "id", "-u"], capture_output=True, text=True, timeout=60)
        assert r.stdout.strip() == "10001", "the services run as an unprivileged user"
    finally:
        subprocess.run(["docker", "image", "rm", "-f", TAG], capture_output=True, timeout=120)

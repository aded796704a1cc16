"""The deployment files: docker-compose.yml checked by a real parser of the compose format
(docker-compose 1.29, which `make test` installs; there is no Docker engine here), every service it
runs is a real entry point with a valid config, the images' extras fit each side, and the Zenoh
configs load."""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from grasp_stabilizer.shared.contracts.config import load_config

ROOT = Path(__file__).resolve().parents[2]
SECRETS = {f"GS_PW_{u}": "x" for u in ("HAND_IO", "SIM_HAND", "SEARCH_COLLECTOR", "TRAINER", "OPTIMIZER", "MONITOR_RELAY")}


def _compose() -> list[str]:
    exe = os.environ.get("GS_COMPOSE") or str(ROOT / ".venv-compose/bin/docker-compose")
    if Path(exe).exists():
        return [exe]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    pytest.skip("no compose parser: run `make test` (it installs docker-compose 1.29 into .venv-compose)")


def _config(profiles: str = "cpu", env: dict[str, str] | None = None, extra: tuple[str, ...] = ()) -> dict:
    exe = _compose()
    e = {
        **{k: v for k, v in os.environ.items() if not k.startswith(("GS_PW_", "COMPOSE_"))},
        **SECRETS,
        "COMPOSE_PROFILES": profiles,
        **(env or {}),
    }
    r = subprocess.run(
        [
            *exe,
            "-f",
            str(ROOT / "docker-compose.yml"),
            *(a for f in extra for a in ("-f", str(ROOT / f))),
            "--project-directory",
            str(ROOT),
            "config",
        ],
        capture_output=True,
        text=True,
        env=e,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    py = Path(exe[0]).with_name("python")
    if not py.exists():
        pytest.skip("the compose parser's python is needed to read its output")
    out = subprocess.run(
        [str(py), "-c", "import sys, json, yaml; print(json.dumps(yaml.safe_load(sys.stdin)))"],
        input=r.stdout,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout)


def test_compose_file_is_valid_and_has_every_service():
    cfg = _config()
    names = set(cfg["services"])
    assert {"router", "hand_io", "sim_hand", "search_collector", "trainer", "optimizer"} <= names
    assert cfg["services"]["router"]["image"] == f"eclipse/zenoh:{importlib.metadata.version('eclipse-zenoh')}"
    svc = cfg["services"]
    # the CPU pair runs by default (.env: COMPOSE_PROFILES=cpu), the GPU pair instead with gpu
    assert svc["trainer"]["profiles"] == ["cpu"] and svc["optimizer"]["profiles"] == ["cpu"]
    for name in ("trainer-gpu", "optimizer-gpu"):
        assert svc[name]["profiles"] == ["gpu"]
        dev = svc[name]["deploy"]["resources"]["reservations"]["devices"][0]
        assert dev["driver"] == "nvidia" and "gpu" in dev["capabilities"]
    assert svc["viewer"]["profiles"] == ["viewer"] and svc["monitor_relay"]["profiles"] == ["viewer"]
    always = {n for n, s in svc.items() if not s.get("profiles")}
    assert always == {"router", "hand_io", "sim_hand", "search_collector"}


def test_compose_refuses_to_run_without_secrets():
    exe = _compose()
    e = {k: v for k, v in os.environ.items() if not k.startswith("GS_PW_")}
    r = subprocess.run(
        [*exe, "-f", str(ROOT / "docker-compose.yml"), "--project-directory", str(ROOT), "config"],
        capture_output=True,
        text=True,
        env=e,
        timeout=120,
    )
    assert r.returncode != 0 and "make-secrets" in r.stderr


def _entry(argv: list[str]) -> tuple[str, Config]:  # type: ignore[name-defined]  # noqa: F821
    """``python -m <module> [--config F] [--set k=v ...]`` -> (module, the config it would run with)."""
    assert argv[:2] == ["python", "-m"], argv
    module, rest = argv[2], argv[3:]
    path, sets = None, []
    while rest:
        flag, value, rest = rest[0], rest[1], rest[2:]
        if flag == "--config":
            assert value.startswith("/app/"), value  # the image's copy of this repository
            path = ROOT / value.removeprefix("/app/")
            assert path.exists(), path
        elif flag == "--set":
            sets.append(value)
        else:
            raise AssertionError(f"unexpected argument {flag}")
    return module, load_config(path, sets)


def test_every_service_is_an_entry_point_with_a_valid_config():
    for profiles in ("cpu", "gpu"):
        for name, svc in _config(profiles)["services"].items():
            if name in ("router", "viewer", "monitor_relay"):
                continue
            module, cfg = _entry(svc["command"])
            # `python -m grasp_stabilizer.services.<name>` runs services/<name>/__main__.py, which calls
            # its node's main (the optimizer's node lives in its service/ room)
            assert importlib.util.find_spec(f"{module}.__main__") is not None, f"{module} has no __main__"
            main_src = Path(importlib.util.find_spec(f"{module}.__main__").origin).read_text()
            node_mod = next(m for m in (f"{module}.node", f"{module}.service.node") if f"from {m} import main" in main_src)
            assert callable(importlib.import_module(node_mod).main)
            assert module == f"grasp_stabilizer.services.{name.removesuffix('-gpu')}"
            assert cfg.bus.mode == "client" and cfg.bus.connect == ("tcp/router:7447",) and not cfg.bus.multicast_scouting
            assert cfg.bus.user == name.removesuffix("-gpu")  # its own credentials
            assert svc["environment"]["GRASP_ZENOH_PASSWORD"] == "x"
            health = svc["healthcheck"]["test"]
            assert health[:4] == ["CMD", "python", "-m", "grasp_stabilizer.shared.runtime.health"] and health[4] == cfg.bus.user
            h_module, h_cfg = _entry(health[1:4] + health[5:])
            assert (
                h_module == "grasp_stabilizer.shared.runtime.health"
                and callable(importlib.import_module(h_module).main)
                and h_cfg.bus == cfg.bus
            )
            assert any(v.endswith(":/data:rw") or v.endswith(":/data") for v in svc["volumes"])


def test_monitoring_streams_to_the_viewer_and_the_relay_logs_the_robots_hand_state():
    svc = _config(env={"GS_MONITOR_SINK": "grpc"})["services"]
    for name in ("sim_hand", "search_collector", "trainer", "optimizer"):
        _, cfg = _entry(svc[name]["command"])
        assert cfg.monitor.sink == "grpc" and cfg.monitor.url == "rerun+http://viewer:9876/proxy"
        assert cfg.monitor.recording_id == "grasp-stabilizer"  # one recording for the deployment
    _, hand_io = _entry(svc["hand_io"]["command"])
    assert hand_io.monitor.sink == "none"  # the robot image has no rerun: the relay logs its state
    relay = svc["monitor_relay"]["command"]
    assert relay[:2] == ["grasp-stabilizer", "monitor-relay"]
    relay_cfg = load_config(ROOT / relay[3].removeprefix("/app/"), [v for f, v in zip(relay[4::2], relay[5::2]) if f == "--set"])
    assert (
        relay_cfg.bus.user == "monitor_relay"
        and relay_cfg.monitor.sink == "grpc"
        and relay_cfg.monitor.recording_id == "grasp-stabilizer"
    )
    off = _config()["services"]
    assert all(_entry(off[n]["command"])[1].monitor.sink == "none" for n in ("sim_hand", "optimizer"))  # off unless asked


def test_builds_take_base_and_torch_from_the_environment():
    svc = _config(
        env={"GS_PYTHON_IMAGE": "local/py:3.11", "GS_TORCH_INDEX": "https://example.org/simple", "GS_TORCH_SPEC": "torch==2.13.0"}
    )["services"]
    for name in ("hand_io", "sim_hand", "optimizer"):
        args = svc[name]["build"]["args"]
        assert (
            args["PYTHON_IMAGE"] == "local/py:3.11"
            and args["TORCH_INDEX"] == "https://example.org/simple"
            and args["TORCH_SPEC"] == "torch==2.13.0"
        )
    default = _config()["services"]["optimizer"]["build"]["args"]
    assert default == {
        "PYTHON_IMAGE": "python:3.11-slim",
        "TORCH_INDEX": "https://download.pytorch.org/whl/cpu",
        "TORCH_SPEC": "torch",
    }
    gpu = _config("gpu")["services"]["optimizer-gpu"]["build"]["args"]
    assert gpu["TORCH_INDEX"].startswith("https://download.pytorch.org/whl/cu")
    ports = _config(env={"GS_ROUTER_PORT": "17447"})["services"]["router"]["ports"]
    assert any(str(p.get("published", "")) == "17447" or "17447" in str(p) for p in ports)


def test_the_router_endpoint_can_point_elsewhere():
    svc = _config(env={"GS_ROUTER": "tls/robot.local:7448"})["services"]["optimizer"]
    _, cfg = _entry(svc["command"])
    assert cfg.bus.connect == ("tls/robot.local:7448",)


def test_images_fit_their_side():
    text = (ROOT / "deploy/Dockerfile").read_text()
    stages = dict(re.findall(r"FROM \S+ AS (\w+)\n(.*?)(?=\nFROM |\Z)", text, re.S))
    # the robot image installs the base dependencies only (no extra named), then the source without deps
    assert "requirements.py > robot.txt" in stages["reqs"] and "requirements.py sim viz > sim.txt" in stages["reqs"]
    assert "requirements.py ml viz > compute.txt" in stages["reqs"]
    assert "/req/robot.txt" in stages["robot"], "the robot image installs the base dependencies only"
    pips = [line for line in stages["robot"].splitlines() if "pip install" in line]
    assert pips and not any("torch" in p or "[" in p for p in pips)
    assert "--no-deps ." in stages["robot"] and "torch" not in stages["robot"].split("CMD")[0]
    assert "/req/sim.txt" in stages["sim"] and "/req/compute.txt" in stages["compute"]
    assert "COPY --from=torch" in stages["compute"] and "/wheels" not in stages["compute"]  # the wheelhouse stays in its stage
    targets = {n: s["build"]["target"] for n, s in _config()["services"].items() if "build" in s}
    assert targets["hand_io"] == "robot" and targets["sim_hand"] == "sim"
    assert all(t == "compute" for n, t in targets.items() if n not in ("hand_io", "sim_hand"))


def test_zenoh_configs_load():
    import zenoh

    for f in ("router.json5", "client.json5"):
        zenoh.Config.from_file(str(ROOT / "deploy/zenoh" / f))
    router = (ROOT / "deploy/zenoh/router.json5").read_text()
    assert '"default_permission": "deny"' in router and "usrpwd" in router and "tls/0.0.0.0:7448" in router


def test_the_router_config_is_the_one_generated_from_the_key_table():
    from grasp_stabilizer.shared.runtime.acl import render

    assert (ROOT / "deploy/zenoh/router.json5").read_text() == render(), (
        "run `python -m grasp_stabilizer.shared.runtime.acl > deploy/zenoh/router.json5`"
    )


def test_images_are_tagged_with_the_release_and_each_side_can_move_alone():
    from grasp_stabilizer.shared.contracts.release import RELEASE

    robot_side = ("hand_io", "sim_hand")
    images = {n: s["image"] for n, s in _config("cpu,gpu,viewer")["services"].items() if s.get("image", "").startswith("grasp-")}
    assert images and all(img.endswith(f":{RELEASE}") for img in images.values()), images
    # a rolling upgrade of the compute side (docs/deploy.md): its images move, the robot's stay
    moved = {n: s["image"] for n, s in _config("cpu,gpu,viewer", {"GS_COMPUTE_TAG": "9.9.9"})["services"].items() if n in images}
    assert all(moved[n].endswith(":9.9.9") != (n in robot_side) for n in images), moved
    moved = {n: s["image"] for n, s in _config("cpu,gpu,viewer", {"GS_ROBOT_TAG": "9.9.9"})["services"].items() if n in images}
    assert all(moved[n].endswith(":9.9.9") == (n in robot_side) for n in images), moved
    # the Python router (where eclipse/zenoh cannot be pulled) runs from the robot image: its release
    py_router = ("deploy/compose.router-python.yml",)
    assert _config("cpu", extra=py_router)["services"]["router"]["image"] == f"grasp-stabilizer-robot:{RELEASE}"
    assert _config("cpu", {"GS_ROBOT_TAG": "9.9.9"}, py_router)["services"]["router"]["image"] == "grasp-stabilizer-robot:9.9.9"


def test_every_path_the_dockerfile_copies_is_in_the_build_context():
    """The build context is what .dockerignore lets through, computed by the docker SDK that
    docker-compose builds with; a COPY of a folder it leaves out fails only at build time (found
    when `lab` was added to the Dockerfile and not to .dockerignore)."""
    exe = Path(_compose()[0]).with_name("python")
    if not exe.exists() or subprocess.run([str(exe), "-c", "import docker.utils.build"], capture_output=True).returncode:
        pytest.skip(f"no docker SDK beside {exe.parent} to compute the build context with")
    sources = []
    for line in (ROOT / "deploy/Dockerfile").read_text().splitlines():
        words = line.split()
        if words[:1] == ["COPY"] and not any(w.startswith("--from") for w in words):
            sources += [w for w in words[1:-1] if not w.startswith("--")]
    assert sources, "no COPY read from the Dockerfile"
    probe = (
        "import json, sys; from docker.utils.build import exclude_paths; "
        "pats = [p for p in open(sys.argv[1] + '/.dockerignore').read().splitlines() if p and not p.startswith('#')]; "
        "print(json.dumps(sorted(exclude_paths(sys.argv[1], pats))))"
    )
    context = set(
        json.loads(subprocess.run([str(exe), "-c", probe, str(ROOT)], capture_output=True, text=True, check=True).stdout)
    )
    missing = [s for s in sources if s.rstrip("/") not in context]
    assert not missing, f"the Dockerfile copies {missing}, which .dockerignore leaves out of the build context"

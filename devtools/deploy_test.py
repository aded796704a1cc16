"""``make deploy-test``: the compose deployment built and driven for real on a Docker engine.

Stages, each one line with its wall time; a failure names its stage and exits 1:

  engine   a Docker engine answers (started here when ``dockerd`` is installed and we are root;
           none at all: "skipped: no Docker engine", exit 0)
  secrets  ``deploy/make-secrets.sh`` into a temporary folder (the user's own secrets stay untouched)
  build    ``compose build``: the robot, sim and compute images (sizes printed); the robot image is
           checked to hold no torch, mujoco or rerun, and ``grasp-stabilizer run hand_io --help`` works
  up       ``compose up -d`` (with the viewer profile and monitoring on), every health check healthy
  drive    from the host as user ``operator``, exactly as the README says: collect 900 steps ->
           train -> a 60 s stabilized trial; its figures are checked (finite, tool held, the model
           just trained); a browser screenshot of the viewer while the trial streams, when
           Chromium and playwright are here
  split    down, then the README's split: ``up -d router hand_io``, the simulated hand as the
           bridge, the compute side with ``--no-deps`` over TLS (``GS_ROUTER=tls/router:7448``),
           healthy, and a 30 s trial through it
  down     ``compose down -v``: no container, network or volume of the project is left

The project gets a name of its own (``-p``) and its own ports, so a deployment already running on
the machine is not touched. Everything machine-specific is an argument with the public default.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable

from grasp_stabilizer.apps.system import free_port
from grasp_stabilizer.shared.contracts.release import RELEASE

ROOT = Path(__file__).resolve().parents[1]
#: The services `compose up -d` starts with the cpu and viewer profiles, each with a health check.
HEALTHY = ("hand_io", "sim_hand", "search_collector", "trainer", "optimizer")
#: One service per image: building these builds every image.
BUILD = ("hand_io", "sim_hand", "optimizer")
IMAGES = {side: f"grasp-stabilizer-{side}:{RELEASE}" for side in ("robot", "sim", "compute")}
OFFICIAL_ROUTER = "eclipse/zenoh"
#: The longest the browser may take to draw the stabilized trial, s.
SHOT_TIMEOUT_S = 420.0


class StageFailed(RuntimeError):
    """A stage did not do what it must; the message says what."""


def _run(
    cmd: list[str], env: dict[str, str] | None = None, timeout_s: float = 600, check: bool = True
) -> subprocess.CompletedProcess[str]:
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout_s, cwd=ROOT)
    except subprocess.TimeoutExpired as err:
        raise StageFailed(f"{' '.join(cmd[:4])} ... ran past {timeout_s:.0f} s") from err
    if check and r.returncode != 0:
        tail = "\n".join((r.stderr or r.stdout).strip().splitlines()[-15:])
        raise StageFailed(f"{' '.join(cmd[:6])} ... exited {r.returncode}:\n{tail}")
    return r


def docker_engine(start: bool, log: Callable[[str], None]) -> subprocess.Popen[bytes] | None | bool:
    """True when an engine answers; a Popen when this process started one; False when none can run."""
    if shutil.which("docker") is None:
        return False
    if subprocess.run(["docker", "info"], capture_output=True, timeout=60).returncode == 0:
        return True
    if not start or shutil.which("dockerd") is None or os.geteuid() != 0:
        return False
    log("no Docker engine answers; starting dockerd (root, this machine only)")
    logf = open(ROOT / "runs" / "deploy-test" / "dockerd.log", "ab")
    proc = subprocess.Popen(["dockerd"], stdout=logf, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if subprocess.run(["docker", "info"], capture_output=True, timeout=30).returncode == 0:
            return proc
        if proc.poll() is not None:
            return False
        time.sleep(0.5)
    proc.terminate()
    return False


def compose_command(given: str | None) -> list[str]:
    if given:
        return [given]
    if subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    raise StageFailed("no compose: install the docker compose plugin or docker-compose (make deploy-test uses .venv-compose)")


class DeployTest:
    """One run of the stages; :meth:`run` returns the summary (also written as JSON)."""

    TAG = "deploy-test"  # what each stage's line starts with

    def __init__(self, args: argparse.Namespace, log: Callable[[str], None] = print):
        self.args, self.log = args, log
        self.project = args.project
        self.work = Path(tempfile.mkdtemp(prefix="gs-deploy-test-"))
        self.env_file = self.work / ".env"
        self.ports = {
            "GS_ROUTER_PORT": free_port(),
            "GS_ROUTER_TLS_PORT": free_port(),
            "GS_VIEWER_PORT": free_port(),
            "GS_VIEWER_WEB_PORT": free_port(),
        }
        self.summary: dict[str, Any] = {"stages": [], "project": self.project, "ports": self.ports}
        self.compose: list[str] = []
        self.router = args.router

    # --- plumbing -----------------------------------------------------------------------------------
    def env(self, **extra: str) -> dict[str, str]:
        e = {k: v for k, v in os.environ.items() if not k.startswith(("GS_", "COMPOSE_"))}
        e.update({k: str(v) for k, v in self.ports.items()})
        e.update({"GS_MONITOR_SINK": "grpc", "GS_RECORDING_ID": f"{self.project}-{int(time.time())}"})
        if self.args.base:
            e["GS_PYTHON_IMAGE"] = self.args.base
        if self.args.torch_index:
            e["GS_TORCH_INDEX"] = self.args.torch_index
        if self.args.torch_spec:
            e["GS_TORCH_SPEC"] = self.args.torch_spec
        e.update(extra)
        return e

    def dc(
        self, *argv: str, env: dict[str, str] | None = None, timeout_s: float = 600, check: bool = True
    ) -> subprocess.CompletedProcess[str]:
        files = ["-f", str(ROOT / "docker-compose.yml")]
        if self.router == "python":
            files += ["-f", str(ROOT / "deploy/compose.router-python.yml")]
        cmd = [
            *self.compose,
            *files,
            "--project-directory",
            str(ROOT),
            "--env-file",
            str(self.env_file),
            "-p",
            self.project,
            "--profile",
            "cpu",
            "--profile",
            "viewer",
            *argv,
        ]
        return _run(cmd, env=env or self.env(), timeout_s=timeout_s, check=check)

    def stage(self, name: str, fn: Callable[[], str | None]) -> None:
        t0 = time.monotonic()
        try:
            try:
                detail = fn()
            except StageFailed:
                raise
            except Exception as err:  # noqa: BLE001 - a rig's own error fails its stage like any other, on the record
                raise StageFailed(f"{type(err).__name__}: {err}") from err
        except StageFailed as err:
            wall = time.monotonic() - t0
            self.summary["stages"].append({"stage": name, "ok": False, "wall_s": round(wall, 1), "error": str(err)})
            self.log(f"[{self.TAG}] {name:<8} FAILED after {wall:6.1f} s: {err}")
            raise
        wall = time.monotonic() - t0
        self.summary["stages"].append({"stage": name, "ok": True, "wall_s": round(wall, 1), "detail": detail or ""})
        self.log(f"[{self.TAG}] {name:<8} ok {wall:7.1f} s{'  ' + detail if detail else ''}")

    def wait_healthy(self, services: tuple[str, ...], timeout_s: float) -> dict[str, float]:
        """Poll each container's health until all are healthy; the time each one became so."""
        t0, seen = time.monotonic(), {}
        ids = {svc: self.dc("ps", "-q", svc).stdout.strip() for svc in services}  # a compose call costs ~1 s
        for svc, cid in ids.items():
            if not cid:
                raise StageFailed(f"{svc}: no container")
        while True:
            for svc, cid in ids.items():
                if svc in seen:
                    continue
                state = json.loads(_run(["docker", "inspect", "-f", "{{json .State}}", cid]).stdout)
                if state.get("Status") in ("exited", "dead") or state.get("Restarting"):
                    logs = _run(["docker", "logs", "--tail", "15", cid], check=False)
                    raise StageFailed(
                        f"{svc} is {state.get('Status')} (restarting: {state.get('Restarting')}):\n{(logs.stdout + logs.stderr)[-1500:]}"
                    )
                if (state.get("Health") or {}).get("Status") == "healthy":
                    seen[svc] = round(time.monotonic() - t0, 1)
            if len(seen) == len(services):
                return seen
            if time.monotonic() - t0 > timeout_s:
                missing = [s for s in services if s not in seen]
                raise StageFailed(f"not healthy after {timeout_s:.0f} s: {', '.join(missing)}")
            time.sleep(1.0)

    def operator(self, *argv: str, timeout_s: float = 900) -> str:
        """A ``grasp-stabilizer`` command from the host as the operator, as the README shows."""
        pw = dict(line.split("=", 1) for line in self.env_file.read_text().splitlines() if "=" in line)["GS_PW_OPERATOR"]
        exe = Path(sys.executable).with_name("grasp-stabilizer")
        j = [
            "--set",
            'bus.mode="client"',
            "--set",
            f'bus.connect=["tcp/127.0.0.1:{self.ports["GS_ROUTER_PORT"]}"]',
            "--set",
            'bus.user="operator"',
        ]
        env = {**os.environ, "GRASP_ZENOH_PASSWORD": pw}
        try:
            r = subprocess.run([str(exe), *argv, *j], capture_output=True, text=True, env=env, timeout=timeout_s, cwd=ROOT)
        except subprocess.TimeoutExpired as err:
            raise StageFailed(f"grasp-stabilizer {argv[0]} ran past {timeout_s:.0f} s") from err
        if r.returncode != 0:
            raise StageFailed(f"grasp-stabilizer {' '.join(argv)} exited {r.returncode}:\n{r.stderr[-1500:]}")
        return r.stdout

    def in_use(self) -> str:
        """Why this project must not be touched, or "": another run (or a deployment) of the same
        project name has containers on this engine - building, bringing up or down would hit it."""
        label = re.sub(r"[^a-z0-9_-]", "", self.project.lower())
        r = _run(["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={label}"], check=False)
        n = len(r.stdout.split())
        return (
            f"project {label!r} has {n} container(s) on this engine already (another run?); pick another with --project"
            if n
            else ""
        )

    # --- stages -------------------------------------------------------------------------------------
    def s_secrets(self) -> str:
        env = {**os.environ, "GS_SECRETS_DIR": str(self.work / "secrets"), "GS_ENV_FILE": str(self.env_file)}
        _run(["sh", str(ROOT / "deploy/make-secrets.sh")], env=env, timeout_s=120)
        return f"in {self.work}"

    def s_build(self) -> str:
        if self.args.wheelhouse:
            dst = ROOT / "deploy" / "wheels"
            for whl in Path(self.args.wheelhouse).glob("*.whl"):
                target = dst / whl.name
                if not target.exists():
                    shutil.copy2(whl, target)
        self.dc("build", *BUILD, timeout_s=3600)
        sizes = {}
        for side, image in IMAGES.items():
            r = _run(["docker", "image", "inspect", "-f", "{{.Size}}", image])
            sizes[side] = round(int(r.stdout.strip()) / 1e6)
        self.summary["image_mb"] = sizes
        # the robot side stays light: checked inside the built image
        probe = (
            "import importlib.util as u, json; "
            "print(json.dumps({m: u.find_spec(m) is not None for m in ('torch', 'mujoco', 'rerun')}))"
        )
        found = json.loads(_run(["docker", "run", "--rm", IMAGES["robot"], "python", "-c", probe]).stdout)
        if any(found.values()):
            raise StageFailed(f"the robot image holds {', '.join(m for m, v in found.items() if v)}")
        _run(["docker", "run", "--rm", IMAGES["robot"], "grasp-stabilizer", "run", "hand_io", "--help"])
        if self.router == "auto":
            self.router = "official" if self._official_router() else "python"
        self.summary["router"] = self.router
        return "images " + ", ".join(f"{k} {v} MB" for k, v in sizes.items()) + f"; router: {self.router}"

    def _official_router(self) -> bool:
        image = self.dc("config", check=True).stdout.split(f"image: {OFFICIAL_ROUTER}:", 1)
        tag = image[1].split()[0] if len(image) > 1 else "latest"
        ref = f"{OFFICIAL_ROUTER}:{tag}"
        if _run(["docker", "image", "inspect", ref], check=False).returncode == 0:
            return True
        ok = _run(["docker", "pull", ref], check=False, timeout_s=300).returncode == 0
        if not ok:
            self.log(
                f"[{self.TAG}] note: {ref} cannot be pulled here; the project's Python router stands in (deploy/compose.router-python.yml)"
            )
        return ok

    def s_up(self) -> str:
        self.dc("up", "-d", timeout_s=600)
        healthy = self.wait_healthy(HEALTHY, self.args.health_timeout)
        self.summary["healthy_after_s"] = healthy
        return "healthy: " + ", ".join(f"{k} {v:.0f} s" for k, v in healthy.items())

    def s_drive(self) -> str:
        ds = self.operator("collect", "--steps", "900").strip().splitlines()[-1]
        version = self.operator("train", ds).strip().splitlines()[-1]
        # a browser on the deployment's viewer while the trial streams: on a software rasteriser
        # the wasm viewer ingests slower than the run logs, so the picture is taken once it draws
        # the stabilized trial (its loss panel), which can be after the trial ends
        shot = self._screenshot()
        try:
            trial = json.loads(self.operator("stabilize", "--seconds", "60"))
        finally:
            if shot is not None:
                shot.join(timeout=SHOT_TIMEOUT_S + 60)
        self.summary["trial"] = {"dataset": ds, "model": version, **trial}
        problems = []
        if trial.get("hand") != "simulated":
            problems.append(f"hand {trial.get('hand')!r}, not the simulated one")
        for k in ("l_eval_ma_0s", "l_eval_ma_30s", "l_eval_ma_60s"):
            v = trial.get(k)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                problems.append(f"{k} = {v!r}")
        if trial.get("released_at_s") is not None:
            problems.append(f"the tool was dropped at {trial['released_at_s']} s")
        if version not in trial.get("model_versions", []):
            problems.append(f"the trial ran over {trial.get('model_versions')}, not the model just trained ({version})")
        if problems:
            raise StageFailed("; ".join(problems))
        figs = ", ".join(f"{k} {trial[k]:.3f}" for k in ("l_eval_ma_30s", "l_eval_ma_60s"))
        return (
            f"dataset {ds}, model {version}; {figs}, slide {trial['tool_slide_mm']:.1f} mm, turn {trial['tool_rot_deg']:.1f} deg"
        )

    def _screenshot(self) -> threading.Thread | None:
        """A thread with a browser on the deployment's viewer that photographs the trial."""
        if not self.args.screenshot:
            return None
        from devtools.viewer_shot import DRAWS_STABILIZING, ViewerPage, browser_available, viewer_url

        why = browser_available()
        if why:
            self.log(f"[deploy-test] note: no viewer screenshot: {why}")
            return None
        out = Path(self.args.screenshot)
        url = viewer_url(self.ports["GS_VIEWER_WEB_PORT"], self.ports["GS_VIEWER_PORT"])

        def shoot() -> None:
            t0 = time.monotonic()
            try:
                with ViewerPage(url) as page:
                    page.wait_for_data(SHOT_TIMEOUT_S, DRAWS_STABILIZING, poll_s=5.0)
                    out.parent.mkdir(parents=True, exist_ok=True)
                    _, stats = page.shot(out)
                wall = round(time.monotonic() - t0, 1)
                self.summary["viewer_screenshot"] = {"path": str(out), "panels": stats, "after_s": wall}
                self.log(
                    f"[deploy-test] viewer   screenshot {out} after {wall:.0f} s (coloured share: 3D {stats['3d']:.3f}, "
                    f"series {stats['series']:.3f}, loss {stats['loss']:.4f})"
                )
            except Exception as err:  # a picture that fails is reported; the deployment's figures stand
                self.summary["viewer_screenshot"] = {"error": str(err)}
                self.log(f"[deploy-test] note: viewer screenshot failed: {err}")

        t = threading.Thread(target=shoot, daemon=True)
        t.start()
        return t

    def s_split(self) -> str:
        self.dc("down", timeout_s=300)  # the volume (datasets, models) stays, as between a user's restarts
        self.dc("up", "-d", "router", "hand_io", timeout_s=300)
        self.dc("up", "-d", "--no-deps", "sim_hand", timeout_s=300)  # the simulated hand joins as the bridge would
        robot = self.wait_healthy(("hand_io", "sim_hand"), self.args.health_timeout)
        tls = self.env(GS_ROUTER="tls/router:7448")
        self.dc("up", "-d", "--no-deps", "search_collector", "trainer", "optimizer", env=tls, timeout_s=300)
        compute = self.wait_healthy(("search_collector", "trainer", "optimizer"), self.args.health_timeout)
        # the compute side really dials TLS: its command says so
        cid = self.dc("ps", "-q", "optimizer").stdout.strip()
        args = " ".join(json.loads(_run(["docker", "inspect", "-f", "{{json .Args}}", cid]).stdout))
        if "tls/router:7448" not in args:
            raise StageFailed(f"the optimizer does not use the TLS endpoint: {args}")
        trial = json.loads(self.operator("stabilize", "--seconds", "30"))
        self.summary["split"] = {"robot_healthy_s": robot, "compute_healthy_s": compute, "trial": trial}
        return (
            f"robot side healthy in {max(robot.values()):.0f} s, compute side over TLS in {max(compute.values()):.0f} s; "
            f"30 s trial L_eval_ma@30 {trial['l_eval_ma_30s']:.3f}"
        )

    def s_down(self) -> str:
        self.dc("down", "-v", "--remove-orphans", timeout_s=300)
        label = f"label=com.docker.compose.project={self.project}"
        left = {
            what: _run(["docker", what, "ls", "-q", "--filter", label] + (["-a"] if what == "container" else [])).stdout.split()
            for what in ("container", "network", "volume")
        }
        if any(left.values()):
            raise StageFailed("left behind: " + ", ".join(f"{len(v)} {k}(s)" for k, v in left.items() if v))
        return "no container, network or volume left"

    # --- the whole run ------------------------------------------------------------------------------
    def open_engine(self, what: str) -> tuple[Any, int | None]:
        """The Docker engine (started if asked), or the exit code to end with: 0 where there is no
        engine (said in one line), 1 where another run's containers hold the project. ``what``:
        the run, for the log."""
        (ROOT / "runs" / "deploy-test").mkdir(parents=True, exist_ok=True)
        engine = docker_engine(self.args.start_engine, self.log)
        if engine is False:
            self.log(f"[{self.TAG}] skipped: no Docker engine (install docker.io and start dockerd, or run where one runs)")
            return None, 0
        self.log(f"[{self.TAG}] engine   ok ({what})")
        busy = self.in_use()
        if busy:  # never strike, clean up or bring down another run's containers
            self.log(f"[{self.TAG}] refused: {busy}")
            return engine, 1
        return engine, None

    def stages(self) -> tuple[list[tuple[str, Callable[[], str | None]]], list[tuple[str, Callable[[], str | None]]]]:
        """The stages before the deployment may be up (nothing to bring down if they fail), and after."""
        return [("secrets", self.s_secrets), ("build", self.s_build)], [
            ("up", self.s_up),
            ("drive", self.s_drive),
            ("split", self.s_split),
        ]

    def release(self) -> None:
        """What a run holds besides the deployment, let go at its end before ``down`` (a subclass's)."""

    def run(self) -> int:
        t_all = time.monotonic()
        engine, rc_now = self.open_engine(
            f"project {self.project}, router port {self.ports['GS_ROUTER_PORT']}, "
            f"viewer http://127.0.0.1:{self.ports['GS_VIEWER_WEB_PORT']}"
        )
        if rc_now is not None:
            shutil.rmtree(self.work, ignore_errors=True)
            return rc_now
        up = False
        rc = 0
        try:
            self.compose = compose_command(self.args.compose)
            before, after = self.stages()
            for name, fn in before:
                self.stage(name, fn)
            up = True
            for name, fn in after:
                self.stage(name, fn)
        except StageFailed:
            rc = 1
            if up:
                self._dump_logs()
        finally:
            self.release()
            if up:
                try:
                    self.stage("down", self.s_down)
                except StageFailed:
                    rc = 1
            if not isinstance(engine, bool):
                engine.terminate()
            shutil.rmtree(self.work, ignore_errors=True)
        self.summary["wall_s"] = round(time.monotonic() - t_all, 1)
        self.summary["ok"] = rc == 0
        out = Path(self.args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(self.summary, indent=2))
        self.log(f"[{self.TAG}] {'passed' if rc == 0 else 'FAILED'} in {self.summary['wall_s']:.0f} s; summary {out}")
        return rc

    def _dump_logs(self) -> None:
        r = self.dc("logs", "--tail", "40", check=False, timeout_s=120)
        path = ROOT / "runs" / self.TAG / "compose.log"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(r.stdout + r.stderr)
        self.log(f"[{self.TAG}] the containers' last logs: {path}")


def parser() -> argparse.ArgumentParser:
    """The options of ``python -m devtools.deploy_test`` (make deploy-test) (the chaos run adds its own)."""
    ap = argparse.ArgumentParser(prog="python -m devtools.deploy_test", description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", default="", help="Python 3.11 base image (default: the Dockerfile's python:3.11-slim)")
    ap.add_argument("--torch-index", default="", help="where torch comes from (default: the CPU index)")
    ap.add_argument("--torch-spec", default="", help='which torch, e.g. "torch==2.13.0" (default: "torch")')
    ap.add_argument("--wheelhouse", default="", help="a folder of wheels preferred over the index (copied into deploy/wheels/)")
    ap.add_argument(
        "--router",
        choices=("auto", "official", "python"),
        default="auto",
        help="the eclipse/zenoh image, or the project's Python router where it cannot be pulled (auto: try the official one)",
    )
    ap.add_argument("--compose", default="", help="the compose command (default: docker compose, else docker-compose)")
    ap.add_argument("--project", default="gs-deploy-test", help="compose project name (kept apart from a running deployment)")
    ap.add_argument("--health-timeout", type=float, default=240.0, help="s to wait for every health check")
    ap.add_argument(
        "--screenshot", default="", help="save a browser screenshot of the viewer during the trial here (needs Chromium)"
    )
    ap.add_argument("--no-start-engine", dest="start_engine", action="store_false", help="never start dockerd")
    ap.add_argument("--json", default=str(ROOT / "runs" / "deploy-test" / "summary.json"), help="the summary's path")
    return ap


def main(argv: list[str] | None = None) -> int:
    return DeployTest(parser().parse_args(argv)).run()


if __name__ == "__main__":
    raise SystemExit(main())

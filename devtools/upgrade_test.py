"""``make upgrade-test``: a rolling upgrade of the compose deployment under work, and the two
releases side by side in their images, both ways.

Stages, each one line with its wall time (a failure names its stage and exits 1; no Docker
engine: "skipped: no Docker engine", exit 0):

  secrets   ``deploy/make-secrets.sh`` into a temporary folder
  unpack    the previous release's whole tree (its tag, else its commit) from this repository
  build     this release's images, then the previous release's from its own tree
  up-old    the deployment as the previous release ran it: its compose file, its images, its
            router config; every health check healthy
  work-old  the previous release's client collects, trains a model and starts a stabilized trial
  upgrade   while the trial runs, the compute side (collector, trainer, optimizer, one after the
            other) is replaced by this release's images with ``up -d --no-deps`` from this
            release's compose file, as docs/deploy.md says; hand-IO and the hand are not touched.
            Checked: the hand held (the tool kept), every target within the driver's limits and
            rate, the watchdog held while the optimizer was away, the new optimizer took over
            without an operator and runs the model made before, hand-IO's container never
            restarted, the dataset and the model made before are served by the new collector
            and trainer
  skew-new  robot side previous, compute side and client this release: a stabilized trial holds
  skew-back the reverse skew: the robot side moved to this release, the compute side rolled back
            to the previous one; a stabilized trial by the previous release's client must hold
  down      ``compose down -v``: nothing of the project is left

The figures go to ``runs/upgrade-test/summary.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tarfile
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable

from devtools.chaos_checks import check_targets, check_watchdog
from devtools.chaos_observer import Observer
from devtools.deploy_test import BUILD, HEALTHY, ROOT, DeployTest, StageFailed, _run
from devtools.deploy_test import parser as deploy_test_parser
from devtools.skew_test import PREVIOUS, Release, bad_counter, release_ref
from grasp_stabilizer.shared.contracts.release import RELEASE

COMPUTE = ("search_collector", "trainer", "optimizer")
ROBOT = ("hand_io", "sim_hand")
SIDES = {"robot": ROBOT, "compute": COMPUTE}
IMAGE_OF = {"hand_io": "robot", "sim_hand": "sim", **{s: "compute" for s in COMPUTE}}


def unpack_tree(release: Release, work: Path, repo: Path = ROOT) -> Path:
    """The release's whole tree (what a user who checked out its tag has) under ``work``."""
    ref = release_ref(release, repo)
    tree = work.resolve() / f"release-{release.number}"
    shutil.rmtree(tree, ignore_errors=True)
    tree.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(repo), "archive", "--format=tar", ref], capture_output=True, check=True)
    tar_path = tree.parent / f"{tree.name}.tar"
    tar_path.write_bytes(archive.stdout)
    with tarfile.open(tar_path) as tar:  # our own history's archive
        tar.extractall(tree, **({"filter": "data"} if hasattr(tarfile, "data_filter") else {}))  # noqa: S202
    tar_path.unlink()
    return tree


class UpgradeTest(DeployTest):
    """The previous release's deployment, upgraded one side at a time under work."""

    TAG = "upgrade-test"

    def __init__(self, args: argparse.Namespace, log: Callable[[str], None] = print):
        super().__init__(args, log)
        self.old = Path()
        self.obs: Observer | None = None
        self.patched: list[str] = []
        self.clients: list[subprocess.Popen[str]] = []  # the trials' client processes, ended at the end
        # what the checks need beyond the observer's records: each command's model, the simulator's truth
        self.cmd_models: list[tuple[float, str, str]] = []  # (t, controller, model_version)
        self.truth: list[tuple[float, int, float | None]] = []  # (t, episode, released_at_s)
        self.summary.update({"from": PREVIOUS.number, "to": RELEASE})

    # --- plumbing ---------------------------------------------------------------------------------
    def dc_in(self, tree: Path, *argv: str, env: dict[str, str] | None = None, timeout_s: float = 600):
        """compose with ``tree``'s own files (one release's compose file and configs) on this project."""
        files = ["-f", str(tree / "docker-compose.yml")]
        if self.router == "python":
            files += ["-f", str(tree / "deploy/compose.router-python.yml")]
        cmd = [*self.compose, *files, "--project-directory", str(tree), "--env-file", str(self.env_file), "-p", self.project]
        return _run([*cmd, "--profile", "cpu", *argv], env=env or self.env(), timeout_s=timeout_s)

    def tags(self, robot: str, compute: str) -> dict[str, str]:
        # no viewer profile here: the services are told so rather than dialling one that is not there
        return self.env(GS_ROBOT_TAG=robot, GS_COMPUTE_TAG=compute, GS_MONITOR_SINK="none")

    def client(self, release: str, *argv: str, timeout_s: float = 900) -> str:
        """A ``grasp-stabilizer`` command of ``release`` (this one's, or the previous one's code
        first on the path) as the operator; its process is ended at the end of the run if it is
        still going."""
        env = {**os.environ, "GRASP_ZENOH_PASSWORD": self.password()}
        if release == PREVIOUS.number:
            pkg = self.work / "client"
            if not pkg.exists():
                (pkg / "grasp_stabilizer").mkdir(parents=True)
                for room in ("shared", "services", "apps", "lab"):
                    (pkg / "grasp_stabilizer" / room).symlink_to(self.old / room, target_is_directory=True)
            env["PYTHONPATH"] = str(pkg)
        conn = [
            "--set",
            'bus.mode="client"',
            "--set",
            f'bus.connect=["tcp/127.0.0.1:{self.ports["GS_ROUTER_PORT"]}"]',
            "--set",
            'bus.user="operator"',
        ]
        main = "import sys; from grasp_stabilizer.apps.cli import main; sys.exit(main())"
        p = subprocess.Popen(
            [sys.executable, "-c", main, *argv, *conn],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            cwd=self.work,
        )
        self.clients.append(p)
        try:
            stdout, stderr = p.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired as err:
            p.kill()
            p.communicate()
            raise StageFailed(f"{release}'s grasp-stabilizer {argv[0]} ran past {timeout_s:.0f} s") from err
        if p.returncode != 0:
            raise StageFailed(f"{release}'s grasp-stabilizer {' '.join(argv)} exited {p.returncode}:\n{stderr[-1500:]}")
        if not stdout.strip():
            raise StageFailed(f"{release}'s grasp-stabilizer {' '.join(argv)} printed nothing")
        return stdout

    def old_client(self, *argv: str, timeout_s: float = 900) -> str:
        return self.client(PREVIOUS.number, *argv, timeout_s=timeout_s)

    def new_client(self, *argv: str, timeout_s: float = 900) -> str:
        return self.client(RELEASE, *argv, timeout_s=timeout_s)

    def password(self) -> str:
        return dict(line.split("=", 1) for line in self.env_file.read_text().splitlines() if "=" in line)["GS_PW_OPERATOR"]

    def image_of(self, svc: str) -> str:
        cid = self.dc("ps", "-q", svc).stdout.strip()
        return _run(["docker", "inspect", "-f", "{{.Config.Image}}", cid]).stdout.strip()

    def started_at(self, svc: str) -> str:
        """The container's id and start time: the same before and after means it never restarted."""
        cid = self.dc("ps", "-q", svc).stdout.strip()
        return _run(["docker", "inspect", "-f", "{{.Id}} {{.State.StartedAt}}", cid]).stdout.strip()

    def expect_images(self, robot: str, compute: str) -> None:
        want = {s: f"grasp-stabilizer-{IMAGE_OF[s]}:{robot if s in ROBOT else compute}" for s in (*ROBOT, *COMPUTE)}
        got = {s: self.image_of(s) for s in want}
        wrong = {s: g for s, g in got.items() if g != want[s]}
        if wrong:
            raise StageFailed(f"containers on the wrong images: {wrong}, wanted {want}")

    # --- stages -----------------------------------------------------------------------------------
    def s_unpack(self) -> str:
        self.old = unpack_tree(PREVIOUS, self.work)
        ignore = self.old / ".dockerignore"
        # 0.1.0's Dockerfile copies lab/, which its .dockerignore leaves out of the build context, so
        # its images cannot build as tagged; the fix a user of 0.1.0 must make is made here, and said
        if "!lab" not in ignore.read_text().split():
            ignore.write_text(ignore.read_text().rstrip("\n") + "\n!lab\n")
            if "!lab" not in ignore.read_text().split():
                raise StageFailed(f"could not add !lab to {ignore}")
            self.patched.append(".dockerignore: !lab (the Dockerfile copies lab/)")
        self.summary["previous_patched"] = self.patched
        if self.args.wheelhouse:
            for whl in Path(self.args.wheelhouse).glob("*.whl"):
                shutil.copy2(whl, self.old / "deploy" / "wheels" / whl.name)
        return f"{PREVIOUS.tag} in {self.old}" + (f"; patched: {'; '.join(self.patched)}" if self.patched else "")

    def s_build_both(self) -> str:
        new = self.s_build()
        self.dc_in(self.old, "build", *BUILD, env=self.tags(PREVIOUS.number, PREVIOUS.number), timeout_s=3600)
        for side in ("robot", "sim", "compute"):
            _run(["docker", "image", "inspect", f"grasp-stabilizer-{side}:{PREVIOUS.number}"])
        return f"{RELEASE}: {new}; {PREVIOUS.number}: built from its tree"

    def s_up_old(self) -> str:
        self.dc_in(self.old, "up", "-d", env=self.tags(PREVIOUS.number, PREVIOUS.number))
        healthy = self.wait_healthy(HEALTHY, self.args.health_timeout)
        self.expect_images(PREVIOUS.number, PREVIOUS.number)
        return f"{PREVIOUS.number} everywhere; healthy: " + ", ".join(f"{k} {v:.0f} s" for k, v in healthy.items())

    def s_work_old(self) -> str:
        ds = self.old_client("collect", "--steps", str(self.args.collect_steps)).strip().splitlines()[-1]
        version = self.old_client("train", ds).strip().splitlines()[-1]
        self.summary["before"] = {"dataset": ds, "model": version}
        return f"{PREVIOUS.number}'s client: dataset {ds}, model {version}"

    def observer(self) -> Observer:
        from grasp_stabilizer.shared.contracts.config import build_config

        os.environ["GRASP_ZENOH_PASSWORD"] = self.password()
        cfg = build_config(
            overrides=[
                'bus.mode="client"',
                f'bus.connect=["tcp/127.0.0.1:{self.ports["GS_ROUTER_PORT"]}"]',
                'bus.user="operator"',
                "bus.open_retry_s=60",
            ]
        )
        obs = Observer(cfg.bus, cfg).start()

        def on_command(c: Any) -> None:
            with obs.lock:
                self.cmd_models.append((time.monotonic(), c.controller, c.model_version))

        def on_truth(t: Any) -> None:
            with obs.lock:
                self.truth.append((time.monotonic(), t.episode, t.released_at_s))

        obs.bus.subscribe("hand/command", on_command)
        obs.bus.subscribe("sim/truth", on_truth)
        return obs

    def trial_in_background(self, seconds: float, client: Callable[..., str]) -> tuple[threading.Thread, dict[str, Any]]:
        """A ``stabilize`` of ``seconds`` by ``client``; ``out`` gets its figures or its error."""
        out: dict[str, Any] = {}

        def run() -> None:
            try:
                out["trial"] = json.loads(client("stabilize", "--seconds", f"{seconds:g}", timeout_s=seconds + 300))
            except Exception as err:  # noqa: BLE001 - any way it ends is the stage's to judge
                out["error"] = f"{type(err).__name__}: {err}" if not isinstance(err, StageFailed) else str(err)

        t = threading.Thread(target=run, name="trial", daemon=True)
        t.start()
        return t, out

    def join(self, trial: threading.Thread, out: dict[str, Any], seconds: float) -> None:
        trial.join(timeout=seconds + 360)
        if trial.is_alive():
            out.setdefault("error", f"the trial's client did not return within {seconds + 360:.0f} s")

    def optimizer_commands(self, obs: Observer) -> list[float]:
        with obs.lock:
            return sorted(v["optimizer"] for v in obs.commands.values() if "optimizer" in v)

    def wait_for(self, what: str, cond: Callable[[], bool], timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > deadline:
                raise StageFailed(f"{what}: not within {timeout_s:.0f} s")
            time.sleep(0.2)

    def accepted_after(self, obs: Observer, t_from: float) -> float | None:
        """When hand-IO's status first showed it accepting the optimizer's commands in
        ``stabilize`` after ``t_from`` (its ``accepted`` count rising between two polls); None: not yet."""
        with obs.lock:
            rows = [r for r in obs.status if r[0] > t_from]
        for a, b in zip(rows, rows[1:]):
            if b[1] == "stabilize" and b[2] == "optimizer" and b[3] > a[3]:
                return b[0]
        return None

    def trial_problems(self, out: dict[str, Any], version: str) -> list[str]:
        """What a held trial must not show: its client failing, the tool released, a step not
        commanded by ``version`` alone."""
        if "error" in out:
            return [out["error"]]
        trial, p = out["trial"], []
        if trial.get("released_at_s") is not None:
            p.append(f"the tool was released at {trial['released_at_s']} s")
        if trial.get("model_versions") != [version]:
            p.append(f"the trial ran over {trial.get('model_versions')}, not {version} alone")
        return p

    def since(self, obs: Observer, t0: float) -> SimpleNamespace:
        """The observer's records from ``t0`` on, for checks of one stage alone."""
        with obs.lock:
            return SimpleNamespace(
                lock=threading.Lock(),
                targets=[r for r in obs.targets if r[0] >= t0],
                states=[r for r in obs.states if r[0] >= t0],
                commands={k: dict(v) for k, v in obs.commands.items() if min(v.values()) >= t0},
                state_t={k: t for k, t in obs.state_t.items() if t >= t0},
                episode_at=dict(obs.episode_at),
                events=[r for r in obs.events if r[0] >= t0],
                limits=dict(obs.limits),
            )

    def bus_checks(self, obs: Observer, t0: float, stage: str) -> list[str]:
        """This stage's targets within the driver's limits and rate, the watchdog in time and
        held, no refusal of hand-IO's but its routine arbitration, and the tool kept."""
        from grasp_stabilizer.shared.contracts.msgs import ControlRequest
        from grasp_stabilizer.shared.contracts.units import length_model_to_m

        cfg, view = obs.cfg, self.since(obs, t0)
        tb, tstats = check_targets(view, float(length_model_to_m(cfg.hand_io.max_du_per_step)), t0)  # type: ignore[arg-type]
        wb, wstats = check_watchdog(view, cfg.hand_io.watchdog_periods, t0)  # type: ignore[arg-type]
        refusals = sorted({kind for _, _, kind in view.events if bad_counter(kind)})
        counters = obs.bus.query("hand/control", ControlRequest(op="status"), timeout_s=30).counters
        bad = {k: v for k, v in counters.items() if v and bad_counter(k)}
        with obs.lock:  # the grasps this stage stabilized (an earlier grasp's drop is not this stage's)
            grasps = {ep for t, _, mode, _, _, ep, _ in obs.states if t >= t0 and mode == "stabilize"}
            truth = [(t, ep, r) for t, ep, r in self.truth if t >= t0 and ep in grasps]
        released = sorted({r for _, _, r in truth if r is not None})
        truths = len(truth)
        self.summary.setdefault("checks", {})[stage] = {
            **tstats,
            **wstats,
            "refusal_events": refusals,
            "hand_io_counters": counters,
            "sim_truths": truths,
        }
        p = [f"{b.what} at {b.at_s:.1f} s: {b.detail}" for b in tb + wb]
        if not tstats["checked_against_limits"] or not tstats["checked_against_rate"]:
            p.append(f"targets unchecked: {tstats}")
        if refusals or bad:
            p.append(f"hand-IO refused or dropped: events {refusals}, counters {bad}")
        if not truths:
            p.append("no simulator truth seen: the tool's hold is unchecked")
        elif released:
            p.append(f"the tool was released (at {released} s of its grasp)")
        return p

    def s_upgrade(self) -> str:
        from grasp_stabilizer.shared.contracts.msgs import DatasetQuery, ModelQuery

        before = self.summary["before"]
        obs = self.obs = self.observer()
        t0 = time.monotonic()
        robot_before = {s: self.started_at(s) for s in ROBOT}
        trial, out = self.trial_in_background(self.args.trial_s, self.old_client)
        self.wait_for("the previous optimizer in control", lambda: len(self.optimizer_commands(obs)) >= 20, 120)
        new = self.tags(PREVIOUS.number, RELEASE)
        gaps: dict[str, dict[str, Any]] = {}
        for svc in COMPUTE:  # one at a time, as docs/deploy.md says
            t_call = time.monotonic()
            self.dc_in(ROOT, "up", "-d", "--no-deps", svc, env=new)
            t_started = time.monotonic()
            self.wait_healthy((svc,), self.args.health_timeout)
            gaps[svc] = {"up_call_s": round(t_started - t_call, 1), "healthy_s": round(time.monotonic() - t_call, 1)}
            if svc != "optimizer":
                continue
            # the outage as the hand saw it: from the old optimizer's last command (all before the
            # new one started) to hand-IO accepting the new one's
            self.wait_for("hand-IO accepting the new optimizer", lambda: self.accepted_after(obs, t_started) is not None, 120)
            back = self.accepted_after(obs, t_started)
            assert back is not None
            self.wait_for("the new optimizer's commands seen", lambda: self.optimizer_commands(obs)[-1] > t_started, 30)
            last_old = max(t for t in self.optimizer_commands(obs) if t < t_started)
            first_new = min(t for t in self.optimizer_commands(obs) if t > t_started)
            with obs.lock:
                holds = [t for t, _, kind in obs.events if kind == "watchdog" and last_old < t <= back]
            gaps[svc].update(
                {
                    "last_old_command_to_watchdog_s": round(holds[0] - last_old, 2) if holds else None,
                    "last_old_to_first_new_command_s": round(first_new - last_old, 2),
                    "last_old_to_accepted_s": round(back - last_old, 2),
                    "status_poll_s": 0.5,
                }
            )
        self.summary["upgrade"] = gaps
        self.expect_images(PREVIOUS.number, RELEASE)
        self.join(trial, out, self.args.trial_s)
        t_end = time.monotonic()
        # the trial goes on, or ends with its reason: a client ends a trial whose optimizer's
        # token went away (0.1.0's and this one's), while hand-IO holds the hand
        ended = out.get("error", "")
        with_reason = bool(re.search(r"error: service optimizer went away after \d+ of \d+ steps", ended))
        problems = [] if with_reason else self.trial_problems(out, before["model"])
        self.summary["upgrade_trial_outcome"] = (
            f"ended with its reason: {ended.strip().splitlines()[-1]}" if with_reason else "went on"
        )
        if any(self.started_at(s) != robot_before[s] for s in ROBOT):
            problems.append("a robot-side container restarted during the upgrade")
        opt = gaps["optimizer"]
        if opt["last_old_command_to_watchdog_s"] is None:
            problems.append("no watchdog event between the old optimizer's last command and the new one's")
        with obs.lock:
            models = sorted({m for t, c, m in self.cmd_models if c == "optimizer" and t > t0})
            after = [r for r in obs.status if back <= r[0] <= t_end]
        if models != [before["model"]]:
            problems.append(f"the optimizers commanded with {models}, not the model made before ({before['model']}) alone")
        if with_reason and not all(r[1] == "stabilize" and r[2] == "optimizer" for r in after):
            problems.append(
                f"hand-IO left stabilize under the optimizer after the upgrade: {sorted({(r[1], r[2]) for r in after})}"
            )
        with obs.lock:  # when the simulator first said the tool was out of a stabilized grasp, against the outage
            grasps = {ep for t, _, mode, _, _, ep, _ in obs.states if t >= t0 and mode == "stabilize"}
            out_at = next((t for t, ep, r in self.truth if t >= t0 and ep in grasps and r is not None), None)
        if out_at is not None:
            gaps["optimizer"]["tool_released_after_last_old_s"] = round(out_at - last_old, 2)
        problems += self.bus_checks(obs, t0, "upgrade")
        listed = obs.bus.query("dataset/list", DatasetQuery(), timeout_s=30).ids  # this release's collector
        model = obs.bus.query("model/get", ModelQuery(version=before["model"]), timeout_s=60)  # and trainer
        if before["dataset"] not in listed:
            problems.append(f"dataset {before['dataset']} lost: the new collector lists {listed}")
        if not model.ok:
            problems.append(f"model {before['model']} lost: {model.error}")
        self.summary["upgrade_trial"] = out.get("trial")
        if problems:
            raise StageFailed("; ".join(problems))
        return (
            f"trial {self.summary['upgrade_trial_outcome']}; the optimizer's last old command -> watchdog "
            f"{opt['last_old_command_to_watchdog_s']:.2f} s -> first new command {opt['last_old_to_first_new_command_s']:.2f} s "
            f"-> accepted by hand-IO {opt['last_old_to_accepted_s']:.2f} s (polled every 0.5 s); robot side untouched; "
            f"{before['dataset']} and {before['model']} served by the new side"
        )

    def skew_trial(self, label: str, client: Callable[..., str], stage: str) -> str:
        obs = self.obs
        assert obs is not None
        t0 = time.monotonic()
        trial, out = self.trial_in_background(self.args.skew_trial_s, client)
        self.join(trial, out, self.args.skew_trial_s)
        problems = self.trial_problems(out, self.summary["before"]["model"]) + self.bus_checks(obs, t0, stage)
        self.summary[f"{stage}_trial"] = out.get("trial")
        if problems:
            raise StageFailed("; ".join(problems))
        t = out["trial"]
        return f"{label}: held, slide {t['tool_slide_mm']:.1f} mm, L_eval_ma@30 {t['l_eval_ma_30s']:.3f}"

    def s_skew_new_compute(self) -> str:
        """After the upgrade: robot side previous, compute side and client this release; a trial holds."""
        return self.skew_trial(f"robot {PREVIOUS.number}, compute {RELEASE}", self.new_client, "skew_new")

    def s_skew_back(self) -> str:
        """The robot side moved to this release, the compute side rolled back; the previous client's trial holds."""
        obs = self.obs
        assert obs is not None
        self.dc_in(ROOT, "up", "-d", "--no-deps", *ROBOT, env=self.tags(RELEASE, RELEASE))
        self.dc_in(self.old, "up", "-d", "--no-deps", *COMPUTE, env=self.tags(PREVIOUS.number, PREVIOUS.number))
        self.wait_healthy(HEALTHY, self.args.health_timeout)
        self.expect_images(RELEASE, PREVIOUS.number)
        obs.bus.wait_alive(list(HEALTHY), 120)
        return self.skew_trial(f"robot {RELEASE}, compute {PREVIOUS.number}", self.old_client, "skew_back")

    # --- the whole run (DeployTest.run) --------------------------------------------------------
    def stages(self):  # type: ignore[override]
        return [("secrets", self.s_secrets), ("unpack", self.s_unpack), ("build", self.s_build_both)], [
            ("up-old", self.s_up_old),
            ("work-old", self.s_work_old),
            ("upgrade", self.s_upgrade),
            ("skew-new", self.s_skew_new_compute),
            ("skew-back", self.s_skew_back),
        ]

    def release(self) -> None:
        for p in self.clients:
            if p.poll() is None:
                p.kill()
        if self.obs is not None:
            self.obs.close()


def parser() -> argparse.ArgumentParser:
    ap = deploy_test_parser()
    ap.prog, ap.description = "python -m devtools.upgrade_test", __doc__.split("\n\n")[0]
    ap.set_defaults(project="gs-upgrade-test", json=str(ROOT / "runs" / "upgrade-test" / "summary.json"))
    ap.add_argument("--collect-steps", type=int, default=600, help="steps the previous release's client collects")
    ap.add_argument("--trial-s", type=float, default=240.0, help="the trial the upgrade runs under, s")
    ap.add_argument("--skew-trial-s", type=float, default=60.0, help="the trial of the reverse skew, s")
    return ap


def main(argv: list[str] | None = None) -> int:
    return UpgradeTest(parser().parse_args(argv)).run()


if __name__ == "__main__":
    raise SystemExit(main())

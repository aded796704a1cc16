"""The chaos run's strikes: each fault of the schedule done to the compose deployment (a kill, a
restart, a pause, a partition, a full data volume), and every container hit watched until it is
back. :class:`FaultRun` is the deploy-test that does this; :class:`devtools.chaos.ChaosRun` adds the
operator's work, the observer and the checks.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import threading
import time
from collections import defaultdict
from dataclasses import asdict
from pathlib import Path
from typing import Callable

from devtools.chaos_checks import Breach
from devtools.chaos_observer import Observer
from devtools.chaos_schedule import RATES_HZ, TOKENS, Fault, schedule
from devtools.deploy_test import HEALTHY, ROOT, DeployTest, StageFailed, _run


class FaultRun(DeployTest):
    """A deploy-test whose deployment a seeded schedule of faults strikes: the strikes, each
    container's return, and the breaches (named with the fault closest before them)."""

    def __init__(self, args: argparse.Namespace, log: Callable[[str], None] = print):
        super().__init__(args, log)
        self.seconds = args.chaos * 60.0
        self.faults = schedule(args.seed, self.seconds)
        self.breaches: list[Breach] = []
        self.current_job = ""
        self.t0 = 0.0
        self.config_file = self.work / "compose.json"
        self.hz = RATES_HZ[0]
        self.supervisor_restarts = 0
        self.stopping = threading.Event()
        self.striking = threading.Event()  # a fault (and its supervision) in progress
        self.faults_thread: threading.Thread | None = None
        self.run_errors: list[str] = []
        # compose's own spelling of the project name (lower case, [a-z0-9_-]): its labels and names
        self.project_label = re.sub(r"[^a-z0-9_-]", "", self.project.lower())
        self.obs: Observer | None = None
        self.quiet_s, self.quiet_since = 0.0, 0.0
        self.summary.update({"seed": args.seed, "minutes": args.chaos, "schedule": [asdict(f) for f in self.faults]})

    # compose with the chaos override (size-limited volume, mounted config)
    def dc(self, *argv: str, env: dict[str, str] | None = None, timeout_s: float = 600, check: bool = True):  # type: ignore[override]
        e = env or self.env()
        e.setdefault("GS_CONFIG_FILE", str(self.config_file))
        e.setdefault("GS_CHAOS_DATA_MB", str(self.args.data_mb))
        files = ["-f", str(ROOT / "docker-compose.yml")]
        if self.router == "python":
            files += ["-f", str(ROOT / "deploy/compose.router-python.yml")]
        files += ["-f", str(ROOT / "deploy/compose.chaos.yml")]
        cmd = [*self.compose, *files, "--project-directory", str(ROOT), "--env-file", str(self.env_file), "-p", self.project]
        cmd += ["--profile", "cpu", "--profile", "viewer", *argv]
        return _run(cmd, env=e, timeout_s=timeout_s, check=check)

    def now(self) -> float:
        return round(time.monotonic() - self.t0, 1)

    def cid(self, svc: str) -> str:
        return self.dc("ps", "-q", svc).stdout.strip()

    # --- the faults -------------------------------------------------------------------------------
    def breach(self, what: str, detail: str, at_s: float | None = None) -> None:
        at = self.now() if at_s is None else at_s
        near = [f for f in self.faults if f.wall_start and f.wall_start - self.t0 <= at]
        tag = f"{near[-1].kind} {','.join(near[-1].targets)} at {near[-1].wall_start - self.t0:.0f} s" if near else "none"
        b = Breach(what, at, detail, tag)
        self.breaches.append(b)
        self.log(f"[chaos] BREACH {what} at {at:.0f} s (seed {self.args.seed}, fault: {tag}): {detail}")

    def strike(self, f: Fault) -> None:
        f.phase_hz, f.job = self.hz, self.current_job
        for svc in f.targets if f.kind in ("kill", "restart") else []:
            st = json.loads(_run(["docker", "inspect", "-f", "{{json .State}}", self.cid(svc)]).stdout)
            f.started_at[svc] = st.get("StartedAt", "")
        f.wall_start = time.monotonic()
        try:
            if f.kind == "kill":
                self.kill(self.cid(f.targets[0]))
            elif f.kind == "restart":
                _run(["docker", "restart", self.cid(f.targets[0])], timeout_s=120)
            elif f.kind == "pause":
                c = self.cid(f.targets[0])
                _run(["docker", "pause", c])
                time.sleep(f.hold_s)
                _run(["docker", "unpause", c])
            elif f.kind == "partition":
                net = f"{self.project_label}_default"
                ids = [self.cid(s) for s in f.targets]
                cut: list[tuple[str, str]] = []
                try:
                    for svc, c in zip(f.targets, ids):
                        _run(["docker", "network", "disconnect", net, c])
                        cut.append((svc, c))
                    time.sleep(f.hold_s)
                finally:  # whatever failed, nothing stays cut off
                    for svc, c in cut:
                        _run(["docker", "network", "connect", "--alias", svc, net, c], check=False)
            elif f.kind == "fill":
                self.fill(f.hold_s)
        except (StageFailed, OSError, ValueError) as err:
            f.error = str(err)[-300:]
        f.wall_end = time.monotonic()

    def kill(self, cid: str) -> None:
        """SIGKILL of the container's main process, as a crash: the restart policy applies (a
        ``docker kill`` counts as an operator's stop). Signalled from here only where this is
        the engine's own machine and we are root (the PID's cgroup names the container);
        otherwise ``docker kill -s KILL`` (the run then starts it, after 30 s)."""
        pid = int(_run(["docker", "inspect", "-f", "{{.State.Pid}}", cid]).stdout.strip() or 0)
        full = _run(["docker", "inspect", "-f", "{{.Id}}", cid]).stdout.strip()
        try:
            mine = os.geteuid() == 0 and pid > 0 and full in Path(f"/proc/{pid}/cgroup").read_text()
        except OSError:
            mine = False
        if mine:
            os.kill(pid, signal.SIGKILL)
        else:
            _run(["docker", "kill", "-s", "KILL", cid])

    def data_volume(self) -> str:
        """The deployment's data volume, found by its compose labels; refused unless it is the
        size-limited tmpfs of deploy/compose.chaos.yml (a fill must never reach the host's disk)."""
        names = _run(
            [
                "docker",
                "volume",
                "ls",
                "-q",
                "--filter",
                f"label=com.docker.compose.project={self.project_label}",
                "--filter",
                "label=com.docker.compose.volume=grasp-data",
            ]
        ).stdout.split()
        if len(names) != 1:
            raise StageFailed(f"the data volume of {self.project_label} not found ({names})")
        opts = json.loads(_run(["docker", "volume", "inspect", "-f", "{{json .Options}}", names[0]]).stdout) or {}
        if opts.get("type") != "tmpfs" or "size=" not in opts.get("o", ""):
            raise StageFailed(f"{names[0]} is not a size-limited tmpfs ({opts}): not filling it")
        return names[0]

    def fill(self, hold_s: float) -> None:
        """The data volume filled to the brim by a helper container, held, then freed."""
        vol = self.data_volume()
        # unbuffered writes, the file removed in any case: a full volume is never left behind
        script = (
            "import os,time\n"
            "p='/data/.chaos-fill'\n"
            "f=open(p,'wb',buffering=0)\n"
            "try:\n"
            "    try:\n"
            "        while True: f.write(b'\\0'*(1<<20))\n"
            "    except OSError: pass\n"
            f"    time.sleep({hold_s})\n"
            "finally:\n"
            "    os.remove(p); f.close()\n"
        )
        _run(
            [
                "docker",
                "run",
                "--rm",
                "--name",
                f"{self.project_label}-filler",
                "--label",
                f"com.docker.compose.project={self.project_label}",  # so that down's check would see it left
                "-v",
                f"{vol}:/data",
                "grasp-stabilizer-robot:0.2.0",
                "python",
                "-c",
                script,
            ],
            timeout_s=hold_s + 120,
        )

    def supervise(self, f: Fault) -> None:
        """Every container hit back: running (a new start after a kill or restart) and its
        liveliness token on the bus again; the run starts one the policy left down after 30 s; one
        not back after ``--down-limit`` s is a breach."""
        if f.kind == "fill":
            return
        for svc in f.targets:
            tokens = set(HEALTHY) if svc == "router" else ({svc} if svc in TOKENS else set())
            started = False
            while True:
                c = self.cid(svc)
                st = json.loads(_run(["docker", "inspect", "-f", "{{json .State}}", c]).stdout) if c else {}
                running = st.get("Running") and not st.get("Paused") and not st.get("Restarting")
                fresh = f.kind not in ("kill", "restart") or st.get("StartedAt", "") != f.started_at.get(svc, "")
                alive = self.alive() if tokens and running and fresh else set()
                if running and fresh and tokens <= alive:
                    f.recovery[f"{svc}_back_s"] = round(time.monotonic() - f.wall_start, 2)
                    f.recovery[f"{svc}_back_after_s"] = round(max(0.0, time.monotonic() - f.wall_end), 2)
                    break
                if not st.get("Running") and not st.get("Restarting") and time.monotonic() - f.wall_end > 30 and not started:
                    _run(["docker", "start", c], check=False)
                    self.supervisor_restarts += 1
                    started = True
                if time.monotonic() > f.wall_start + self.args.down_limit:
                    self.breach("stayed_down", f"{svc} not back {self.args.down_limit:.0f} s after {f.kind}")
                    break
                time.sleep(0.5)

    def alive(self) -> set[str]:
        try:
            return set(self.obs.bus.alive(timeout_s=2.0)) if self.obs is not None else set()
        except Exception:  # noqa: BLE001 - the observer's own link may be down (the router)
            return set()

    def fault_clock(self) -> float:
        """Seconds of fault time: the run's time less the quiet spells (a phase change)."""
        quiet = self.quiet_s + (time.monotonic() - self.quiet_since if self.quiet_since else 0.0)
        return time.monotonic() - self.t0 - quiet

    def faults_loop(self) -> None:
        groups: dict[float, list[Fault]] = defaultdict(list)
        for f in self.faults:
            groups[f.at_s].append(f)
        for at_s, same in sorted(groups.items()):
            while not self.stopping.is_set() and (self.quiet_since or self.fault_clock() < at_s):
                self.stopping.wait(0.2)
            if self.stopping.is_set():
                return
            self.striking.set()
            try:
                threads = [threading.Thread(target=self.strike, args=(g,)) for g in same]
                for th in threads:
                    th.start()
                for th in threads:
                    th.join()
                self.log(f"[chaos] {self.now():7.1f} s  " + "; ".join(self.describe(g) for g in same))
                for g in same:
                    if not g.error:  # a strike that did not happen has nothing to come back from
                        self.supervise(g)
            except Exception as err:  # noqa: BLE001 - the schedule goes on; the run reports it
                self.run_errors.append(f"{self.now():.0f} s: {type(err).__name__}: {err}")
                self.log(f"[chaos] the fault schedule hit an error (reported): {err}")
            finally:
                self.striking.clear()

    @staticmethod
    def describe(g: Fault) -> str:
        return (
            f"{g.kind} {','.join(g.targets)}"
            + (f" {g.hold_s:.0f} s" if g.hold_s else "")
            + (f" (during {g.job})" if g.job else "")
            + (f" error: {g.error}" if g.error else "")
        )

    def release_leftovers(self) -> None:
        """Only what this run started: an interrupted fill, an interrupted pause."""
        _run(["docker", "rm", "-f", f"{self.project_label}-filler"], check=False)
        label = f"label=com.docker.compose.project={self.project_label}"
        for c in _run(["docker", "ps", "-q", "--filter", label, "--filter", "status=paused"], check=False).stdout.split():
            _run(["docker", "unpause", c], check=False)  # down must be able to stop it

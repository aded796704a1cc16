"""``make chaos-test``: the compose deployment kept at work under a seeded schedule of faults.

``python -m devtools.chaos --chaos MINUTES`` builds the deployment as ``make deploy-test``
does (secrets, images, the Python router where the official one cannot be pulled), brings it up
with the viewer profile and the monitor relay on and the compute side dialling the router over
TLS, and keeps it at work: an operator loop collects, trains and stabilizes again and again,
first at the shipped rate (5 Hz), then, for the second half, at 20 Hz set by config (a config
file mounted into every service). Meanwhile a schedule drawn from ``--seed`` strikes every
20-60 s, sometimes two faults at once:

  kill       SIGKILL of a container's main process (a crash); the restart policy brings it back
  restart    ``docker restart`` (SIGTERM, then SIGKILL after 10 s)
  pause      ``docker pause`` for 2-8 s (a frozen process), then unpause
  partition  ``docker network disconnect`` of one to three compute containers for 5-20 s, then connect
  fill       the shared data volume (a size-limited tmpfs) filled to the brim for 10-30 s, then freed

Any service container can be hit, the router included. What the run restarts itself: nothing
that the restart policy (``unless-stopped``) restarts; a container still not running 30 s after
its fault is started by the run (``docker start``, counted as a supervisor restart) and one not
back after ``--down-limit`` s is a breach.

An observer on the bus (as the ``operator`` user, from the host) records every target sent to
the driver, every hand state, command, event, progress report and model announcement; at the
end of each phase the datasets and models are read back. Checks, each a breach naming the
fault, the time and the seed when it fails:

  * every target within the driver's limits and, between consecutive steps of one driver
    session, within the rate limit (``hand_io.max_du_per_step`` a step);
  * the watchdog: after a controller falls quiet while hand-IO keeps publishing, a ``watchdog``
    event within ``watchdog_periods`` + 1 steps, and the command held from then on;
  * recovery after each fault (median, p95, max per kind; from the fault's start and, as ``*_after_s``,
    from its end): the container back (running, healthy),
    control back (hand-IO accepting the controller's commands again, when control was on), the
    job going on or failing with its reason (a collection or a training run); a job that neither
    goes on nor fails within its bound is a breach;
  * no row the collector reported written (``Progress.written``) is missing when read back, and
    every dataset reads;
  * every model announced or named by a command reads back whole and valid;
  * no service stayed down; memory per container at the start and the end of each phase.

The traffic stays between the deployment's containers and loopback; the run is bounded in time
and stops by itself; ``compose down -v`` at the end leaves nothing behind. The report (JSON) is
``runs/chaos/report.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import threading
import time
from collections import Counter, defaultdict
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

from devtools.chaos_checks import check_targets, check_watchdog, recovery, summarise
from devtools.chaos_faults import FaultRun
from devtools.chaos_observer import Observer
from devtools.chaos_schedule import COMPUTE, KINDS, RATES_HZ, TOKENS, Fault
from devtools.deploy_test import HEALTHY, ROOT, DeployTest, StageFailed, _run, compose_command
from devtools.deploy_test import parser as deploy_test_parser

#: A dataset id in a collector's message: the recording a failed collection was writing.
DATASET_ID = re.compile(r"ds-\d{8}-\d{6}-[a-z]+-\d+")


# --- the run -------------------------------------------------------------------------------------
class ChaosRun(FaultRun):
    """A deploy-test that stays up: the work loop, the fault schedule, the observer, the checks."""

    TAG = "chaos"

    def __init__(self, args: argparse.Namespace, log: Callable[[str], None] = print):
        args.json = args.report
        super().__init__(args, log)
        self.jobs: list[dict[str, Any]] = []
        self.memory: dict[str, dict[str, float]] = {}
        self.memory_timeline: list[dict[str, float]] = []
        self.rows: dict[str, dict[str, int]] = {}
        self.written: dict[str, int] = {}
        self.models_checked: dict[str, str] = {}

    def write_config(self, hz: float) -> None:
        cfg = json.loads((ROOT / "deploy/config/compose.json").read_text())
        cfg.setdefault("control", {})["rate_hz"] = hz
        self.config_file.write_text(json.dumps(cfg, indent=2))

    def op_args(self) -> list[str]:
        return ["--set", f"control.rate_hz={self.hz:g}"]

    # --- bringing a phase up ----------------------------------------------------------------------
    def s_up_phase(self) -> str:
        """Robot side over tcp, compute side over TLS, viewer and relay on; every health check healthy."""
        self.write_config(self.hz)
        self.dc("up", "-d", "--force-recreate", "router", "hand_io", "sim_hand", "viewer", "monitor_relay", timeout_s=600)
        tls = self.env(GS_ROUTER="tls/router:7448")
        self.dc("up", "-d", "--force-recreate", "--no-deps", *COMPUTE, env=tls, timeout_s=600)
        healthy = self.wait_healthy(HEALTHY, self.args.health_timeout)
        self.memory[f"{self.hz:g}hz_start"] = self.mem()
        return f"{self.hz:g} Hz; healthy: " + ", ".join(f"{k} {v:.0f} s" for k, v in healthy.items())

    def sample_memory(self, every_s: float = 300.0) -> None:
        """Memory per container every ``every_s``: growth that goes on, not just start and end."""
        while not self.stopping.wait(every_s):
            self.memory_timeline.append({"at_s": self.now(), "hz": self.hz, **self.mem()})

    def mem(self) -> dict[str, float]:
        r = _run(["docker", "stats", "--no-stream", "--format", "{{.Name}} {{.MemUsage}}"], check=False, timeout_s=60)
        out = {}
        for line in r.stdout.splitlines():
            name, _, use = line.partition(" ")
            if not name.startswith((self.project_label + "_", self.project_label + "-")):  # compose v1 or v2
                continue
            val = use.split("/")[0].strip()
            num = float("".join(ch for ch in val if ch.isdigit() or ch == ".") or 0)
            scale = {"KiB": 1 / 1024, "MiB": 1.0, "GiB": 1024.0, "B": 1 / 2**20}
            unit = next((u for u in ("KiB", "MiB", "GiB", "B") if val.endswith(u)), "MiB")
            out[re.sub(r"[-_]\d+$", "", name[len(self.project_label) + 1 :])] = round(num * scale[unit], 1)
        return out

    # --- the operator's work ----------------------------------------------------------------------
    def op(self, kind: str, argv: list[str], bound_s: float) -> str | None:
        """One operator command; its outcome recorded. A command past its bound is a breach."""
        self.current_job = kind
        t = self.now()
        try:
            out = self.operator(*argv, *self.op_args(), timeout_s=bound_s)
            self.jobs.append(
                {"job": kind, "at_s": t, "wall_s": round(self.now() - t, 1), "ok": True, "hz": self.hz, "argv": argv[1:]}
            )
            return out
        except StageFailed as err:
            msg = str(err)
            hung = "ran past" in msg
            self.jobs.append(
                {
                    "job": kind,
                    "at_s": t,
                    "wall_s": round(self.now() - t, 1),
                    "ok": False,
                    "hz": self.hz,
                    "argv": argv[1:],
                    "error": msg[-400:],
                }
            )
            if hung:
                self.breach("job_hung", f"{kind} neither went on nor failed within {bound_s:.0f} s")
            self.stopping.wait(2.0)  # as an operator would: a moment before trying again
            return None
        finally:
            self.current_job = ""

    def work_loop(self, until_fault_s: float) -> None:
        """Collect, train, stabilize, again and again, until the phase's share of fault time is up.
        A recording cut short is resumed (``collect --resume``), as docs/reliability.md tells an
        operator to, at most three times before a new one is started."""
        datasets: list[str] = []
        k, resume, tries = 0, "", 0

        def over() -> bool:
            return self.fault_clock() >= until_fault_s or self.stopping.is_set()

        while not over():
            k += 1
            argv = ["collect", "--steps", str(round(self.args.collect_s * self.hz)), "--seed", str(k)]
            if resume:
                argv += ["--resume", "--dataset", resume]
            out = self.op("collect", argv, bound_s=self.args.collect_s * 3 + 120)
            if out:
                datasets = (datasets + [out.strip().splitlines()[-1]])[-2:]
                resume, tries = "", 0
            else:
                err = self.jobs[-1].get("error", "")
                cut = DATASET_ID.search(err)
                if resume and "is complete" in err:
                    # the collector went on with it while the operator's command had given up
                    # (a partition): the recording is whole
                    datasets = (datasets + [resume])[-2:]
                    resume, tries = "", 0
                elif resume and "to resume" in err:
                    resume, tries = "", 0  # nothing of it reached the disk (a full volume at its start)
                else:
                    tries = tries + 1 if cut and cut.group(0) == resume else 1
                    resume = cut.group(0) if cut and tries <= 3 else ""
            if over() or not datasets or resume:
                continue
            self.op("train", ["train", *datasets, "--epochs", str(self.args.epochs)], bound_s=900)
            if over():
                continue
            self.op("stabilize", ["stabilize", "--seconds", str(self.args.stabilize_s)], bound_s=self.args.stabilize_s * 3 + 120)

    # --- with the faults stopped ------------------------------------------------------------------
    def settled_cycle(self) -> None:
        """With the faults stopped: one collection, training run and trial must each succeed -
        a deployment that merely came back up but no longer works is a breach."""
        n0 = len(self.jobs)
        out = self.op(
            "collect",
            ["collect", "--steps", str(round(self.args.collect_s * self.hz)), "--seed", "999"],
            bound_s=self.args.collect_s * 3 + 120,
        )
        ds = out.strip().splitlines()[-1] if out else ""
        ok = bool(ds) and self.op("train", ["train", ds, "--epochs", str(self.args.epochs)], bound_s=900) is not None
        ok = (
            ok
            and self.op(
                "stabilize", ["stabilize", "--seconds", str(self.args.stabilize_s)], bound_s=self.args.stabilize_s * 3 + 120
            )
            is not None
        )
        for j in self.jobs[n0:]:
            j["settled"] = True
        if not ok:
            self.breach(
                "not_working_after_faults",
                f"{self.hz:g} Hz: {self.jobs[-1]['job']} failed with the faults stopped: {self.jobs[-1].get('error', '')[-300:]}",
            )

    def ask(self, obs: Observer, key: str, msg: Any, within_s: float = 120.0) -> Any:
        """A query the settled deployment must answer; retried while its server is still
        finding the router again after the last fault (a health check lags up to 30 s)."""
        from grasp_stabilizer.shared.runtime.bus import BusError

        deadline = time.monotonic() + within_s
        while True:
            try:
                return obs.bus.query(key, msg, timeout_s=60)
            except BusError as err:
                if time.monotonic() > deadline:
                    raise StageFailed(f"{key}: no answer {within_s:.0f} s after the faults stopped: {err}") from None
                time.sleep(2.0)

    # --- read back ------------------------------------------------------------------------------
    def read_back(self, obs: Observer) -> None:
        """Every dataset the collector reported rows of, and every model seen, read back."""
        from grasp_stabilizer.shared.contracts.msgs import DatasetQuery, ModelQuery
        from grasp_stabilizer.shared.model.dataset import episodes_from_parquet
        from grasp_stabilizer.shared.model.predictive_model import ModelFormatError, read_artifact

        with obs.lock:
            for ds, w in obs.written.items():  # across phases: the most any report said
                self.written[ds] = max(self.written.get(ds, 0), w)
            written = dict(self.written)
            versions = set(obs.versions)
        listed = self.ask(obs, "dataset/list", DatasetQuery()).ids
        for ds in listed:
            try:
                rep = self.ask(obs, "dataset/get", DatasetQuery(dataset_id=ds))
                rows = sum(len(e) for e in episodes_from_parquet(rep.parquet)) if rep.ok else -1
                err = rep.error
            except Exception as e:  # noqa: BLE001
                rows, err = -1, str(e)
            self.rows[ds] = {"reported_written": written.get(ds, 0), "read_back": rows}
            if rows < 0 and written.get(ds, 0) == 0 and "no rows" in err:
                self.rows[ds]["read_back"] = 0  # cut before its first part: nothing was promised of it
            elif rows < 0:
                self.breach("dataset_unreadable", f"{ds}: {err}")
            elif rows < written.get(ds, 0):
                self.breach("rows_lost", f"{ds}: {written[ds]} rows reported written, {rows} read back")
        for ds, w in written.items():
            if ds not in self.rows and w > 0:
                self.rows[ds] = {"reported_written": w, "read_back": 0}
                self.breach("rows_lost", f"{ds}: {w} rows reported written, the dataset is not listed")
        for v in sorted(versions - set(self.models_checked)):
            try:
                rep = self.ask(obs, "model/get", ModelQuery(version=v))
                if not rep.ok:
                    raise ModelFormatError(rep.error)
                read_artifact(rep.artifact, obs.cfg)  # header, every tensor's shape, finite values
                self.models_checked[v] = "ok"
            except Exception as e:  # noqa: BLE001
                self.models_checked[v] = str(e)[-200:]
                self.breach("model_invalid", f"{v}: {e}")

    # --- the whole run ----------------------------------------------------------------------------
    def s_chaos(self) -> str:
        from grasp_stabilizer.shared.contracts.config import build_config
        from grasp_stabilizer.shared.contracts.units import length_model_to_m

        pw = dict(line.split("=", 1) for line in self.env_file.read_text().splitlines() if "=" in line)["GS_PW_OPERATOR"]
        os.environ["GRASP_ZENOH_PASSWORD"] = pw
        self.t0 = time.monotonic()
        faults = self.faults_thread = threading.Thread(target=self.faults_loop, name="chaos-faults", daemon=True)
        threading.Thread(target=self.sample_memory, name="chaos-memory", daemon=True).start()
        phase_s = self.seconds / len(RATES_HZ)
        checks: dict[str, Any] = {}
        for n, hz in enumerate(RATES_HZ):
            self.hz = hz
            if n > 0:
                self.stage(f"{hz:g}hz-up", self.s_up_phase)
            cfg = build_config(
                overrides=[
                    'bus.mode="client"',
                    f'bus.connect=["tcp/127.0.0.1:{self.ports["GS_ROUTER_PORT"]}"]',
                    'bus.user="operator"',
                    "bus.open_retry_s=120",
                    f"control.rate_hz={hz:g}",
                ]
            )
            obs = self.obs = Observer(cfg.bus, cfg).start()
            if self.quiet_since:  # the faults go on once the new phase is watched
                self.quiet_s += time.monotonic() - self.quiet_since
                self.quiet_since = 0.0
            try:
                if n == 0:
                    faults.start()
                self.work_loop(until_fault_s=(n + 1) * phase_s)
                # the phase ends: no new fault until the next one is up; the last strikes settle
                self.quiet_since = time.monotonic()
                while self.striking.is_set():
                    time.sleep(0.5)
                self.log(f"[chaos] {self.now():7.1f} s  {hz:g} Hz phase over; waiting for every service, reading back")
                self.wait_healthy(HEALTHY, self.args.health_timeout)
                try:  # and on the bus: a health check can be up to 30 s behind a partition
                    obs.bus.wait_alive(list(TOKENS), self.args.down_limit)
                except Exception as err:  # noqa: BLE001
                    self.breach("stayed_down", f"not every service on the bus after the phase: {err}")
                self.settled_cycle()
                self.read_back(obs)
                du_m = float(length_model_to_m(cfg.hand_io.max_du_per_step))
                tb, tstats = check_targets(obs, du_m, self.t0)
                wb, wstats = check_watchdog(obs, cfg.hand_io.watchdog_periods, self.t0)
                for b in tb + wb:
                    self.breach(b.what, b.detail, b.at_s)
                spans = [(self.t0 + j["at_s"], self.t0 + j["at_s"] + j["wall_s"], j["job"], j["ok"]) for j in self.jobs]
                for f in self.faults:
                    if f.wall_start and f.phase_hz == hz:
                        f.recovery.update(recovery(f, obs, spans))
                        if f.recovery.get("control_not_back"):
                            self.breach(
                                "control_not_back",
                                f"{self.describe(f)}: hand-IO never accepted a controller's commands again in the phase",
                                f.wall_start - self.t0,
                            )
                checks[f"{hz:g}hz"] = {
                    **tstats,
                    **wstats,
                    "observer_reopens": obs.reopens,
                    "states": len(obs.states),
                    "status_polls": len(obs.status),
                    "poll_errors": dict(obs.poll_errors),
                }
                self.memory[f"{hz:g}hz_end"] = self.mem()
            finally:
                self.obs = None
                obs.close()
        self.stopping.set()
        faults.join(timeout=120)
        self.summary["checks"] = checks
        return self.report()

    def report(self) -> str:
        """The summary's figures, and the verdict: any breach fails the run."""
        done = self.fill_summary()
        counts = self.summary["fault_counts"]
        if self.breaches:
            b = self.breaches[0]
            raise StageFailed(f"{len(self.breaches)} breach(es), first: {b.what} at {b.at_s:.0f} s: {b.detail}")
        return (
            f"{len(done)} faults ({', '.join(f'{k} {v}' for k, v in counts.items())}), 0 breaches; "
            f"jobs {dict(self.summary['job_counts'])}; rows {self.summary['rows_written_total']} written, "
            f"{self.summary['rows_read_back_total']} read back; {len(self.models_checked)} models valid"
        )

    def fill_summary(self) -> list[Fault]:
        done = [f for f in self.faults if f.wall_start]
        counts = Counter(f.kind for f in done)
        rec: dict[str, dict[str, Any]] = {}
        for kind in KINDS:
            groups: dict[str, list[float]] = defaultdict(list)
            for f in (f for f in done if f.kind == kind):
                for k, v in f.recovery.items():
                    own = ("control_back_s", "control_back_after_s", "job_on_s", "job_on_after_s", "control_not_back")
                    service = "service_back_after_s" if k.endswith("_after_s") else "service_back_s"
                    groups[k if k in own else service].append(v)
            rec[kind] = {k: summarise(v) for k, v in sorted(groups.items())}
        growth = {}
        for phase in (f"{h:g}hz" for h in RATES_HZ):
            a, b = self.memory.get(f"{phase}_start", {}), self.memory.get(f"{phase}_end", {})
            growth[phase] = {
                k: {"start_mib": a[k], "end_mib": b.get(k), "growth_mib": round(b.get(k, a[k]) - a[k], 1)} for k in a
            }
        jobs = Counter((j["job"], j["ok"]) for j in self.jobs)
        self.summary.update(
            {
                "faults": [asdict(f) for f in done],
                "fault_counts": dict(counts),
                "overlapping": sum(1 for f in done if sum(g.at_s == f.at_s for g in done) > 1),
                "recovery": rec,
                "breaches": [asdict(b) for b in self.breaches],
                "jobs": self.jobs,
                "job_counts": {f"{k}:{'ok' if ok else 'failed'}": v for (k, ok), v in jobs.items()},
                "rows": self.rows,
                "rows_written_total": sum(r["reported_written"] for r in self.rows.values()),
                "rows_read_back_total": sum(max(r["read_back"], 0) for r in self.rows.values()),
                "models_checked": self.models_checked,
                "memory": growth,
                "memory_timeline_mib": self.memory_timeline,
                "supervisor_restarts": self.supervisor_restarts,
                "run_errors": self.run_errors,
                "restart_by": "the restart policy (unless-stopped); the run starts a container only if it is still down 30 s after its fault",
            }
        )
        return done

    def run(self) -> int:  # type: ignore[override]
        Path(self.args.report).parent.mkdir(parents=True, exist_ok=True)
        t_all = time.monotonic()
        engine, rc_now = self.open_engine(
            f"project {self.project}, seed {self.args.seed}, {self.args.chaos:g} min, {len(self.faults)} faults scheduled"
        )
        if rc_now is not None:
            return rc_now
        up, rc = False, 0
        self.stop_on_signals()
        try:
            self.compose = compose_command(self.args.compose)
            self.stage("secrets", self.s_secrets)
            self.stage("build", self.s_build)
            up = True
            self.hz = RATES_HZ[0]
            self.stage("5hz-up", self.s_up_phase)
            self.stage("chaos", self.s_chaos)
        except StageFailed:
            rc = 1
            if up:
                self._dump_logs()
        except Exception as err:  # noqa: BLE001 - a fault of the run itself: reported, and still cleaned up
            rc = 1
            self.summary["error"] = f"{type(err).__name__}: {err}"
            self.log(f"[chaos] FAILED: {type(err).__name__}: {err}")
            if up:
                self._dump_logs()
        except KeyboardInterrupt as sig:
            rc = 130
            self.stopping.set()
            self.log(f"[chaos] interrupted ({sig}): the faults stop, the deployment comes down")
        finally:
            rc = self.clean_up(up, engine, rc)
        self.write_report(rc, t_all)
        return rc

    def stop_on_signals(self) -> None:
        """SIGINT and SIGTERM stop the run: the loops end, the main thread unwinds to the clean-up."""

        def interrupted(signum: int, _frame: Any) -> None:
            self.stopping.set()  # the loops end; the main thread unwinds to the clean-up
            raise KeyboardInterrupt(signal.Signals(signum).name)

        signal.signal(signal.SIGINT, interrupted)
        signal.signal(signal.SIGTERM, interrupted)

    def clean_up(self, up: bool, engine: Any, rc: int) -> int:
        """The faults stopped, what the run left (a fill, a pause) undone, the deployment down (when
        it came up), a started engine stopped, the work folder removed; ``rc``, 1 if down failed."""
        self.stopping.set()
        if self.faults_thread is not None:  # a strike in flight ends (a pause, a partition, a fill) first
            self.faults_thread.join(timeout=240)
        if up:
            self.release_leftovers()
            try:
                self.stage("down", self.s_down)
            except StageFailed:
                rc = rc or 1
        if not isinstance(engine, bool):
            engine.terminate()
        shutil.rmtree(self.work, ignore_errors=True)
        return rc

    def write_report(self, rc: int, t_all: float) -> None:
        if "fault_counts" not in self.summary:
            self.fill_summary()  # a run cut short still reports what it saw
        self.summary["wall_s"] = round(time.monotonic() - t_all, 1)
        self.summary["ok"] = rc == 0
        Path(self.args.report).write_text(json.dumps(self.summary, indent=2, default=str))
        self.log(f"[chaos] {'passed' if rc == 0 else 'FAILED'} in {self.summary['wall_s']:.0f} s; report {self.args.report}")


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument(
        "--chaos", type=float, default=0.0, metavar="MINUTES", help="keep the deployment under faults this long (make chaos-test)"
    )
    ap.add_argument("--seed", type=int, default=0, help="seed of the fault schedule (the same seed replays it)")
    ap.add_argument("--data-mb", type=int, default=256, help="size of the chaos run's data volume, MB")
    ap.add_argument("--down-limit", type=float, default=120.0, help="s a container may take to be back after its fault")
    ap.add_argument("--collect-s", type=float, default=60.0, help="s of each collection")
    ap.add_argument("--epochs", type=int, default=40, help="epochs of each training run")
    ap.add_argument("--stabilize-s", type=float, default=45.0, help="s of each stabilized trial")
    ap.add_argument("--report", default=str(ROOT / "runs" / "chaos" / "report.json"), help="the report's path")


def main(argv: list[str] | None = None) -> int:
    """``python -m devtools.chaos --chaos MINUTES [...]``: deploy-test's options and these."""
    ap = deploy_test_parser()
    add_arguments(ap)
    args = ap.parse_args(argv)
    if args.chaos <= 0:
        return DeployTest(args).run()
    args.project = args.project if args.project != "gs-deploy-test" else "gs-chaos"
    return ChaosRun(args).run()


if __name__ == "__main__":
    raise SystemExit(main())

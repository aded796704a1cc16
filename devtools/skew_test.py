"""``make skew-test``: two releases side by side, both ways, through a real router.

A lab upgrades the robot and the compute box at different times. This runs this release's robot
side (``sim_hand``, ``hand_io``) with the previous release's compute side (``search_collector``,
``trainer``, ``optimizer``, and the lab's client, which is installed with it), then the reverse,
each process its own release's code with its own release's config, as deployed. In each
direction a search, a training run and a stabilized trial must go through, and the trial must
hold: the tool kept, every step commanded by the model just trained, every command within the
limits, and nothing dropped by hand-IO or the client.

The previous release is read from this repository's history (its tag, else its commit; a clone
without that history is told so) and unpacked once into the work folder. Its processes run in
this environment with it first on ``PYTHONPATH``: the same dependencies, another release's code.
Prints a line per direction and exits 1 if either fails; ``--json`` writes what each saw.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tarfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from grasp_stabilizer.apps.system import launch
from grasp_stabilizer.shared.contracts.release import RELEASE

ROOT = Path(__file__).resolve().parents[1]
ROBOT = ("sim_hand", "hand_io")
COMPUTE = ("search_collector", "trainer", "optimizer")
#: The installed package's rooms (pyproject.toml's package-dir)
ROOMS = ("shared", "services", "apps", "lab")


@dataclass(frozen=True)
class Release:
    """A release that users run: its number and where it is in this repository's history."""

    number: str
    commit: str

    @property
    def tag(self) -> str:
        return f"v{self.number}"


#: The release before this one, the one a lab upgrading now runs: 0.1.0, main before versioned
#: contracts (its readers forbid unknown fields and know no minor).
PREVIOUS = Release("0.1.0", "8ffb5f66f0d893b6474c0ddaf4db27ede0ac2165")


class Unavailable(RuntimeError):
    """The previous release's code is not in this clone."""


def release_ref(release: Release, repo: Path = ROOT) -> str:
    """The release's tag, else its commit, in ``repo``'s history; :class:`Unavailable` if neither."""
    for cand in (release.tag, release.commit):
        r = subprocess.run(["git", "-C", str(repo), "rev-parse", "-q", "--verify", f"{cand}^{{commit}}"], capture_output=True)
        if r.returncode == 0:
            return cand
    raise Unavailable(
        f"release {release.number} (tag {release.tag}, commit {release.commit[:12]}) is not in {repo}'s history: "
        "a full clone of the repository has it (git fetch --unshallow --tags)"
    )


def unpack(release: Release, work: Path, repo: Path = ROOT) -> Path:
    """The release's package rooms under ``work`` (unpacked once); returns the folder to put
    first on ``PYTHONPATH`` (it holds ``grasp_stabilizer/<room>``)."""
    # absolute: the folder goes on other processes' PYTHONPATH, and a relative entry there does not
    # win over the installed package (found by `make skew-test`, whose --work is relative)
    top = work.resolve() / f"release-{release.number}"
    pkg = top / "pkg"
    if (top / ".complete").exists():
        if all((pkg / "grasp_stabilizer" / room).resolve().is_dir() for room in ROOMS):
            return pkg
        shutil.rmtree(top)  # an unpack whose links do not resolve (moved, or made by an older harness): again
    ref = release_ref(release, repo)
    tree = top / "tree"
    tree.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "-C", str(repo), "archive", "--format=tar", ref, *ROOMS], capture_output=True, check=True)
    tar_path = top / "release.tar"
    tar_path.write_bytes(archive.stdout)
    with tarfile.open(tar_path) as tar:  # our own history's archive; the data filter where Python has it (3.11.4+)
        tar.extractall(tree, **({"filter": "data"} if hasattr(tarfile, "data_filter") else {}))  # noqa: S202
    tar_path.unlink()
    (pkg / "grasp_stabilizer").mkdir(parents=True, exist_ok=True)
    for room in ROOMS:
        link = pkg / "grasp_stabilizer" / room
        if not link.exists():
            link.symlink_to(tree / room, target_is_directory=True)
    (top / ".complete").write_text(ref + "\n")
    return pkg


def _sets(overrides: dict[str, Any]) -> list[str]:
    return [a for k, v in overrides.items() for a in ("--set", f"{k}={json.dumps(v)}")]


def run_direction(
    robot: Path | None,
    compute: Path | None,
    work: Path,
    label: str,
    search_steps: int = 150,
    trial_steps: int = 60,
    epochs: int = 5,
    timeout_s: float = 300.0,
) -> dict[str, Any]:
    """One skew: the robot side from ``robot``, the compute side and the client from ``compute``
    (a path from :func:`unpack`, or None: this release). What the client saw, and the verdict."""
    work = work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    path_of = {n: robot for n in ROBOT} | {n: compute for n in COMPUTE} | {"client": compute}
    env_of = {n: release_env(p) for n, p in path_of.items()}
    t0 = time.monotonic()
    sysp = launch(services=(), topology="router", log_dir=work / "logs", env_of=env_of)
    common = {
        "bus.mode": "client",
        "bus.connect": sysp.client_overrides["bus.connect"],
        "bus.listen": [],
        "bus.hand_id": "skew",
        "data_dir": str(work / "data"),
        "train.split_block_steps": 20,
    }
    try:
        for name in (*ROBOT, *COMPUTE):
            sysp.start(name, [sys.executable, "-m", f"grasp_stabilizer.services.{name}", *_sets(common)])
        spec = {
            "overrides": {k: v for k, v in common.items() if k != "bus.listen"},
            "up_timeout_s": 120.0,
            "search_steps": search_steps,
            "trial_steps": trial_steps,
            "epochs": epochs,
            "seed": 11,
            "dataset_id": f"skew-{work.name}",
        }
        r = subprocess.run(
            [sys.executable, str(ROOT / "devtools" / "skew_client.py"), json.dumps(spec)],
            env={**os.environ, **env_of["client"]},
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
    finally:
        sysp.stop()
    seen = next((json.loads(line[5:]) for line in r.stdout.splitlines() if line.startswith("SKEW ")), None)
    out: dict[str, Any] = {"direction": label, "wall_s": round(time.monotonic() - t0, 1), "seen": seen, "killed": sysp.killed}
    # which code each side ran, asked of the same interpreter with the same environment
    out["code"] = {side: code_of(env_of[proc]) for side, proc in (("robot", "hand_io"), ("compute", "optimizer"))}
    if seen is None:
        out["problems"] = [f"the client failed (rc {r.returncode}): {(r.stderr or r.stdout).strip()[-1500:]}"]
    else:
        out["problems"] = verdict(seen, trial_steps) + ([f"killed at stop: {sysp.killed}"] if sysp.killed else [])
        for side, pkg in (("robot", robot), ("compute", compute)):
            if pkg is not None and not out["code"][side].startswith(str(pkg.parent)):
                out["problems"].append(f"the {side} side ran {out['code'][side]}, not the release unpacked at {pkg.parent}")
    out["logs"] = str(work / "logs")
    return out


def code_of(env: dict[str, str]) -> str:
    """Where the codec a process started with ``env`` imports lives (which release it runs)."""
    probe = "import grasp_stabilizer.shared.contracts.codec as c, os; print(os.path.realpath(c.__file__))"
    r = subprocess.run([sys.executable, "-c", probe], env={**os.environ, **env}, capture_output=True, text=True, check=True)
    return r.stdout.strip()


def release_env(pkg: Path | None) -> dict[str, str]:
    """The environment that makes a process run the release unpacked at ``pkg`` (None: this one)."""
    if pkg is None:
        return {"PYTHONPATH": os.environ.get("PYTHONPATH", "")}
    rest = os.environ.get("PYTHONPATH", "")
    return {"PYTHONPATH": f"{pkg}{os.pathsep}{rest}" if rest else str(pkg)}


def verdict(seen: dict[str, Any], trial_steps: int) -> list[str]:
    """What a skewed trial did that a held trial must not (empty: it held)."""
    p = []
    if seen["steps"] != trial_steps or not seen["command_steps_ok"]:
        p.append(f"{seen['steps']} of {trial_steps} steps, commands naming their steps: {seen['command_steps_ok']}")
    if seen["model_versions"] != [seen["model_version"]]:
        p.append(f"commanded by {seen['model_versions']}, not the model just trained ({seen['model_version']})")
    if seen["released_at_s"] is not None:
        p.append(f"the tool was released at {seen['released_at_s']:.1f} s")
    if not seen["u_within_limits"]:
        p.append("a command outside the limits reached the hand")
    for who in ("hand_io_counters", "client_counters"):
        bad = {k: v for k, v in seen[who].items() if v and bad_counter(k)}
        if bad:
            p.append(f"{who.split('_counters')[0]} counted {bad}")
    return p


#: hand-IO's refusals that are its arbitration at work in any run (a command that comes after the
#: mode went to hold, or after its step was answered or passed), not a disagreement of releases
ROUTINE_REFUSALS = ("refused:hold_mode", "refused:old_step", "refused:answered")


def bad_counter(name: str) -> bool:
    if name.startswith("refused:"):
        return name not in ROUTINE_REFUSALS
    return name.startswith(("dropped:", "callback_error", "reading:"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path("runs/skew"), help="where the previous release is unpacked, and the logs")
    ap.add_argument("--json", type=Path, default=None, help="write what each direction saw here")
    ap.add_argument("--trial-steps", type=int, default=60, help="stabilized steps of each trial")
    ap.add_argument("--control", action="store_true", help="also run both sides of this release, to compare")
    args = ap.parse_args(argv)
    try:
        prev = unpack(PREVIOUS, args.work)
    except Unavailable as err:
        print(f"skew-test: {err}", file=sys.stderr)
        return 1
    results = []
    runs = [
        (f"robot {RELEASE}, compute {PREVIOUS.number}", None, prev),
        (f"robot {PREVIOUS.number}, compute {RELEASE}", prev, None),
    ]
    if args.control:
        runs.append((f"robot {RELEASE}, compute {RELEASE} (control)", None, None))
    for label, robot, compute in runs:
        side = lambda p: "this" if p is None else PREVIOUS.number  # noqa: E731
        where = args.work / f"robot-{side(robot)}-compute-{side(compute)}"
        shutil.rmtree(where, ignore_errors=True)  # a run's datasets and models start afresh
        res = run_direction(robot, compute, where, label, trial_steps=args.trial_steps)
        results.append(res)
        seen = res["seen"] or {}
        figures = f"slide p95 {seen['slide_p95_mm']:.2f} mm, " if seen.get("slide_p95_mm") is not None else ""
        print(f"{label}: {'held' if not res['problems'] else 'FAILED'} ({figures}{res['wall_s']:.0f} s)", flush=True)
        for prob in res["problems"]:
            print(f"  {prob}", flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=1) + "\n")
    return 1 if any(r["problems"] for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())

"""Shared fixtures: small models at the paper's sizes, built without training."""

from __future__ import annotations

import numpy as np
import pytest

from grasp_stabilizer.shared.contracts.config import Config, build_config


@pytest.fixture
def cfg() -> Config:
    return build_config()


@pytest.fixture
def cfg64() -> Config:
    return build_config(overrides=["stabilizer.dtype=float64"])


def random_model(cfg: Config, seed: int = 0):
    """A torch PredictiveModel at cfg's sizes with non-trivial normalisation and BN statistics."""
    import torch

    from grasp_stabilizer.shared.model.torch_model import PredictiveModel

    torch.manual_seed(seed)
    model = PredictiveModel.from_config(cfg)
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(200, cfg.model_input_dim, generator=g) * 0.5 + 1.0
    y = torch.rand(200, cfg.model_output_dim, generator=g) * 2.0
    model.set_normalisation(x, y)
    model.train()
    with torch.no_grad():
        for _ in range(5):
            model(torch.randn(50, cfg.model_input_dim, generator=g) + 1.0)
    return model.eval()


@pytest.fixture
def state(cfg: Config):
    rng = np.random.default_rng(42)
    s_keep = rng.uniform(0.2, 1.5, cfg.hand.contact_dim)
    s_t = s_keep + rng.normal(0, 0.1, cfg.hand.contact_dim)
    i_t = rng.normal(9.0, 0.3, cfg.hand.control_dim)
    return s_t, i_t, s_keep


# --- two workers (pytest-xdist, `make test`) --------------------------------------------------------
#: The modules that touch the source tree or read it while they run: one worker runs them one after
#: the other (tests/e2e/test_extending.py drops a controller file in for a minute: an experiment
#: started meanwhile with the default conditions would run it too, and a walk of the sources could
#: list it and find it gone).
SOURCE_TREE = "source-tree"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    # each module goes to one worker whole (`--dist loadgroup`): its module fixtures start once, and
    # a module's tests that read what its earlier tests left (test_fuzz's count) see it
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            module = getattr(item, "module", None)
            item.add_marker(pytest.mark.xdist_group(module.__name__ if module is not None else item.nodeid))


# --- no process left behind ---------------------------------------------------------------------------
# Every process the suite starts inherits this marker in its environment (so do the processes those
# start, e.g. the server a `rerun` console script spawns): at the end the suite looks for any still
# running and fails if one is, naming it.
import os  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402
import uuid  # noqa: E402

_MARK_KEY = "GS_TEST_SESSION"


def pytest_configure(config: pytest.Config) -> None:
    base = os.environ.setdefault(_MARK_KEY, uuid.uuid4().hex)
    worker = getattr(config, "workerinput", None)
    if worker is not None:
        # a pytest-xdist worker inherits the controller's marker: it gives what it starts a marker of
        # its own, so that the other worker (and what that one runs) is never taken for its leftover
        os.environ[_MARK_KEY] = f"{base.split('-')[0]}-{worker['workerid']}"


def marked_processes(prefix: bool = False) -> list[tuple[int, str]]:
    """(pid, command line) of every process but this one whose environment carries the marker
    (``prefix``: or a worker's marker made from it)."""
    mark = f"{_MARK_KEY}={os.environ.get(_MARK_KEY, '')}".encode()
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit() or int(d) == os.getpid():
            continue
        try:
            with open(f"/proc/{d}/environ", "rb") as f:
                env = f.read().split(b"\0")
                if mark not in env and not (prefix and any(e.startswith(mark + b"-") for e in env)):
                    continue
            with open(f"/proc/{d}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
            with open(f"/proc/{d}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] == "Z":
                    continue  # a zombie holds no resources; its parent reaps it
        except OSError:  # gone meanwhile, or not ours to read
            continue
        out.append((int(d), cmd))
    return out


_WORKERS_LEFT: list[str] = []  # on an xdist controller: what its workers reported left running


def _left_running(prefix: bool) -> list[tuple[int, str]]:
    deadline = time.monotonic() + 10.0  # a process ended at teardown may still be on its way out
    left = marked_processes(prefix)
    while left and time.monotonic() < deadline:
        time.sleep(0.2)
        left = marked_processes(prefix)
    return left


@pytest.hookimpl(optionalhook=True)  # pytest-xdist's hook: unknown where it is not installed
def pytest_testnodedown(node, error) -> None:  # type: ignore[no-untyped-def]
    """On an xdist controller: a worker's own leftovers (a worker's exit status does not reach the controller)."""
    _WORKERS_LEFT.extend(getattr(node, "workeroutput", {}).get("left_running", []))


@pytest.hookimpl(trylast=True)
def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if not os.path.isdir("/proc"):
        return
    config = session.config
    worker = hasattr(config, "workerinput")
    controller = not worker and config.pluginmanager.getplugin("dsession") is not None
    if controller:
        # the workers checked their own (and report them by pid); what is left beyond those with a
        # worker's marker is a crashed worker's
        told = {x.split(": ", 2)[1] for x in _WORKERS_LEFT}
        left = _WORKERS_LEFT + [f"pid {p}: {c[:200]}" for p, c in _left_running(prefix=True) if f"pid {p}" not in told]
    else:
        left = [f"pid {p}: {c[:200]}" for p, c in _left_running(prefix=False)]
    if worker:
        config.workeroutput["left_running"] = [f"{config.workerinput['workerid']}: {x}" for x in left]  # type: ignore[attr-defined]
        return
    if left:
        lines = "\n".join(f"  {x}" for x in left)
        config.get_terminal_writer().line(f"\nthe suite left {len(left)} process(es) running:\n{lines}", red=True)
        session.exitstatus = 1


def report_figures(name: str, figures: dict) -> None:  # type: ignore[type-arg]
    """Add ``name``'s figures to runs/faults.json (docs/reliability.md), under a lock: tests that
    run at once (pytest-xdist workers) must not lose each other's entries or read a half-written file."""
    import fcntl
    import json
    from pathlib import Path

    out = Path(__file__).resolve().parents[1] / "runs" / "faults.json"
    out.parent.mkdir(exist_ok=True)
    with open(out.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        data = json.loads(out.read_text()) if out.exists() else {}
        data[name] = {**figures, "date": time.strftime("%Y-%m-%d %H:%M")}
        tmp = out.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(data, indent=1) + "\n")
        tmp.replace(out)


def start_process_group(cmd: list[str], **kw) -> subprocess.Popen:  # type: ignore[type-arg,no-untyped-def]
    """Start ``cmd`` in a process group of its own, so that :func:`stop_process_group` ends it with
    everything it started (a console script's server lives on when only the script is ended)."""
    return subprocess.Popen(cmd, start_new_session=True, **kw)


def stop_process_group(p: subprocess.Popen, timeout_s: float = 30.0) -> None:  # type: ignore[type-arg]
    """SIGTERM to ``p``'s whole group, SIGKILL after ``timeout_s``; waits for ``p``."""
    import signal

    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(p.pid, sig)
        except ProcessLookupError:
            return
        try:
            p.wait(timeout=timeout_s)
            return
        except subprocess.TimeoutExpired:
            continue


def timed_keeper(cv):  # type: ignore[no-untyped-def]
    """``keep(store)``: a bus callback that appends ``(monotonic time, message)`` to ``store`` under
    ``cv`` and wakes its waiters (the fault and upgrade tests' records of targets, events, commands)."""
    import time

    def keep(store):  # type: ignore[no-untyped-def]
        def cb(m):  # type: ignore[no-untyped-def]
            with cv:
                store.append((time.monotonic(), m))
                cv.notify_all()

        return cb

    return keep

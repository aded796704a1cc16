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
    os.environ.setdefault(_MARK_KEY, uuid.uuid4().hex)


def marked_processes() -> list[tuple[int, str]]:
    """(pid, command line) of every process but this one whose environment carries the marker."""
    mark = f"{_MARK_KEY}={os.environ.get(_MARK_KEY, '')}".encode()
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit() or int(d) == os.getpid():
            continue
        try:
            with open(f"/proc/{d}/environ", "rb") as f:
                if mark not in f.read().split(b"\0"):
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


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if not os.path.isdir("/proc"):
        return
    deadline = time.monotonic() + 10.0  # a process ended at teardown may still be on its way out
    left = marked_processes()
    while left and time.monotonic() < deadline:
        time.sleep(0.2)
        left = marked_processes()
    if left:
        lines = "\n".join(f"  pid {p}: {c[:200]}" for p, c in left)
        session.config.get_terminal_writer().line(f"\nthe suite left {len(left)} process(es) running:\n{lines}", red=True)
        session.exitstatus = 1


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

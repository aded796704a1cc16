"""A rolling upgrade under work, as processes: every service starts at the previous release
(0.1.0); while the hand is stabilized on the wall clock, the compute side - collector, trainer,
optimizer, one after the other - is stopped and started again at this release, the robot side
(hand-IO, the simulated hand) left running. The hand is held while the optimizer is away
(hand-IO's watchdog), every target stays within the limits and the rate limit, the new optimizer
takes over without an operator, and nothing is lost: the dataset and the model made before the
upgrade are served after it. (In the compose deployment the same is `up -d --no-deps` of the
compute services with new images: docs/deploy.md; that needs a Docker engine.)"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

import numpy as np
import pytest

from devtools import skew_test
from grasp_stabilizer.apps.system import SystemClient, launch
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.contracts.msgs import Command, DatasetQuery, HandEvent, InfoQuery, ModelQuery, TargetsMsg
from grasp_stabilizer.shared.contracts.units import length_m_to_model
from grasp_stabilizer.shared.model.predictive_model import ModelHeader
from grasp_stabilizer.shared.model.torch_model import save_model
from tests.conftest import random_model, report_figures, timed_keeper

pytestmark = pytest.mark.fault
COMPUTE = ("search_collector", "trainer", "optimizer")


@pytest.fixture(scope="module")
def previous(tmp_path_factory):
    try:
        return skew_test.unpack(skew_test.PREVIOUS, tmp_path_factory.mktemp("release"))
    except skew_test.Unavailable as err:
        pytest.skip(str(err))


def _sets(over: dict) -> list[str]:
    import json

    return [a for k, v in over.items() for a in ("--set", f"{k}={json.dumps(v)}")]


def test_the_compute_side_upgraded_under_work_while_hand_io_holds_the_hand(previous, tmp_path):
    rate = 10.0
    base = {"control.rate_hz": rate, "sim_hand.clock": "realtime", "data_dir": str(tmp_path / "data"), "bus.hand_id": "roll"}
    cfg = build_config(overrides=base)
    save_model(tmp_path / "data" / "models" / "m1.safetensors", random_model(cfg), ModelHeader.from_config(cfg, version="m1"))
    old, new = skew_test.release_env(previous), skew_test.release_env(None)
    names = ("sim_hand", "hand_io", *COMPUTE)
    env_of = {n: old for n in names} | {f"{n}@new": new for n in COMPUTE}
    sysp = launch(services=(), topology="router", log_dir=tmp_path / "logs", env_of=env_of)
    over = {**base, "bus.mode": "client", "bus.connect": sysp.client_overrides["bus.connect"], "bus.listen": []}
    argv = lambda service: [sys.executable, "-m", f"grasp_stabilizer.services.{service}", *_sets(over)]  # noqa: E731
    client = SystemClient(build_config(overrides={k: v for k, v in over.items() if k != "bus.listen"}))
    targets: list[tuple[float, TargetsMsg]] = []
    events: list[tuple[float, HandEvent]] = []
    cmds: list[tuple[float, Command]] = []
    cv = threading.Condition()

    keep = timed_keeper(cv)

    gaps: dict[str, dict[str, float]] = {}
    try:
        for n in names:
            sysp.start(n, argv(n))
        client.wait_up(names, timeout_s=120)
        client.wait_model("m1")
        ds = client.collect(30, seed=3, dataset_id="before-upgrade")  # recorded by 0.1.0's collector
        info = client.bus.query("hand/raw/info", InfoQuery())
        l0 = np.array(info.grasp_posture_m)
        client.bus.subscribe("hand/raw/targets", keep(targets))
        client.bus.subscribe("hand/events", keep(events))
        client.bus.subscribe("hand/command", keep(cmds))
        client.control(op="capture_keep", keep_s=1.0)
        client.sim("start_task")
        client.control(op="set_mode", mode="stabilize", controller="optimizer")
        with cv:
            assert cv.wait_for(lambda: len(cmds) >= 20, timeout=60), "0.1.0's optimizer never took control"
        for n in COMPUTE:  # one at a time, as a rolling upgrade goes
            p = sysp.procs[n]
            t_stop = time.monotonic()
            os.killpg(p.pid, signal.SIGINT)  # what compose's recreate sends (SIGTERM is handled the same)
            p.wait(timeout=30)
            client.wait_gone((n,))
            t_start = time.monotonic()
            sysp.start(f"{n}@new", argv(n))
            client.wait_up((n,), timeout_s=120)
            t_up = time.monotonic()  # (a late command of the old one, still on its way, comes before)
            gaps[n] = {"stopped_s": round(t_start - t_stop, 2), "up_s": round(t_up - t_start, 2)}
            if n == "optimizer":
                with cv:
                    assert cv.wait_for(lambda: any(t > t_up for t, _ in cmds), timeout=60), "the new optimizer never took over"
                    t_control = next(t for t, _ in cmds if t > t_up)
                    n_cmds = len(cmds)
                    assert cv.wait_for(lambda: len(cmds) >= n_cmds + 20, timeout=60)  # and keeps it
                gaps[n]["control_back_s"] = round(t_control - t_stop, 2)
                t_opt_stop = t_stop
        status = client.control(op="status")
        datasets = client.bus.query("dataset/list", DatasetQuery()).ids  # 0.2.0's collector
        model = client.bus.query("model/get", ModelQuery(version="latest"))  # 0.2.0's trainer
        client.control(op="set_mode", mode="hold")
    finally:
        client.close()
        sysp.stop()
    assert not sysp.killed, f"had to be killed: {sysp.killed}"
    for n in COMPUTE:  # the upgraded side ran this release's code, the rest the previous one's
        assert not skew_test.code_of(env_of[f"{n}@new"]).startswith(str(previous.parent))
    assert skew_test.code_of(env_of["hand_io"]).startswith(str(previous.parent))
    lim = cfg.limits
    u = np.array([length_m_to_model(np.array(m.target_length_m) - l0) for _, m in targets])
    assert u.min() >= lim.u_min - 1e-6 and u.max() <= lim.u_max + 1e-6, "a target outside [u_min, u_max] reached the driver"
    du = float(np.abs(np.diff(u, axis=0)).max())
    assert du <= cfg.hand_io.max_du_per_step + 1e-6, f"a step of {du} model units reached the driver"
    holds = [t for t, e in events if e.kind == "watchdog" and t > t_opt_stop]
    assert holds, "the watchdog never held while the optimizer was away"
    assert status.mode == "stabilize" and status.controller == "optimizer"  # no operator action
    assert not any(k.startswith(("dropped:", "callback_error")) for k in status.counters), status.counters
    new_versions = {c.model_version for t, c in cmds if t > t_opt_stop}
    assert new_versions == {"m1"}, new_versions  # the new optimizer runs the model made before
    assert ds in datasets and model.ok and model.version == "m1"  # nothing lost
    report_figures(
        "rolling_upgrade",
        {
            "rate_hz": rate,
            "from": skew_test.PREVIOUS.number,
            "per_service": gaps,
            "optimizer_stop_to_hold_s": round(holds[0] - t_opt_stop, 3),
            "targets_checked": len(targets),
            "max_du_model_units": round(du, 4),
        },
    )

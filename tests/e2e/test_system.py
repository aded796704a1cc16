"""The system as deployed: every service its own process, clients of a router process on loopback.

A short search, a short training run and 50 stabilized steps; the commands name their steps, the
dataset has a row per step, the optimizer uses the trained model, bad requests get errors that
name the problem, and no process is left behind.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from grasp_stabilizer.apps.system import SystemClient, client_config, launch
from grasp_stabilizer.services.sim_hand.hands.flexible import LOADCELL_POS_MM
from grasp_stabilizer.shared.contracts.msgs import DatasetQuery, TrainRequest
from grasp_stabilizer.shared.model.dataset import episodes_from_parquet
from grasp_stabilizer.shared.runtime.bus import BusError


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    base = {
        "data_dir": str(tmp_path_factory.mktemp("e2e")),
        "train.epochs": 5,
        "train.split_block_steps": 20,
        "bus.hand_id": "e2e",
        # online adaptation within a short trial: a fine-tune after 30 steps, then every 15
        "adapt.min_steps": 30,
        "adapt.every_steps": 15,
        "adapt.window_steps": 60,
        "adapt.holdout_steps": 15,
        "adapt.epochs": 5,
        # where the project's hand's load cells sit (its preset's): the models carry the grip
        # forecast's calibration and the optimizer publishes grip/forecast
        "hand.loadcell_pos_mm": [list(p) for p in LOADCELL_POS_MM],
    }
    sysp = launch(base, topology="router", log_dir=tmp_path_factory.mktemp("logs"))
    client = SystemClient(client_config(sysp, base))
    try:
        client.wait_up(timeout_s=60)
        yield sysp, client
    finally:
        client.close()
        sysp.stop()
        for name, p in sysp.procs.items():
            assert p.poll() is not None, f"{name} was left running"
        assert not sysp.killed, f"did not stop on SIGINT and had to be killed: {sysp.killed} (logs in {sysp.logs})"


def test_search_train_stabilize_over_the_bus(system):
    sysp, client = system
    assert {"router", "sim_hand", "hand_io", "search_collector", "trainer", "optimizer"} == set(sysp.procs)
    ds = client.collect(120, seed=1, dataset_id="e2e-search")
    rep = client.bus.query("dataset/get", DatasetQuery(dataset_id=ds))
    assert rep.ok and rep.rows == 120
    episodes = episodes_from_parquet(rep.parquet)
    assert sum(len(e) for e in episodes) == 120 and episodes[0].meta["mode"] == "variable"
    assert episodes[0].s.shape[1] == 13 and episodes[0].u.shape[1] == 4
    # the search ends at the grasp posture, not at its last random command (which could drop the tool)
    assert np.abs(episodes[0].u[-1]).max() > 0.5
    st = client.control(op="status")
    assert st.mode == "hold" and st.u_applied == [0.0] * 4

    version = client.train([ds], epochs=5)
    client.wait_model(version)
    tr = client.trial(50, "optimizer", seed=2)
    assert len(tr.steps) == 50 and tr.steps == list(range(tr.steps[0], tr.steps[0] + 50))
    assert tr.command_steps_ok  # every stabilized step was answered by a command naming it
    assert tr.model_versions == {version}
    assert np.all(np.isfinite(tr.l_eval))
    lim = client.cfg.limits
    assert tr.u.min() >= lim.u_min - 1e-9 and tr.u.max() <= lim.u_max + 1e-9


def test_bad_requests_get_errors_naming_the_problem(system):
    _, client = system
    rep = client.bus.query("train", TrainRequest(dataset_ids=["no-such-dataset"]))
    assert not rep.ok and "no-such-dataset" in rep.error
    short = client.collect(8, seed=3, dataset_id="e2e-short")
    rep = client.bus.query("train", TrainRequest(dataset_ids=[short]))
    assert not rep.ok and "too short" in rep.error and "record at least" in rep.error
    with pytest.raises(BusError, match="exists already"):
        client.collect(8, seed=3, dataset_id="e2e-short")


def test_lockstep_trials_over_the_bus_are_deterministic(system):
    _, client = system
    a = client.trial(30, "feedforward", seed=7)
    b = client.trial(30, "feedforward", seed=7)
    c = client.trial(30, "feedforward", seed=8)
    assert np.array_equal(a.l_eval, b.l_eval) and a.truth["tool_slide_mm"] == b.truth["tool_slide_mm"]
    assert not np.array_equal(a.l_eval, c.l_eval)


def test_hand_io_without_a_driver_says_so_and_exits():
    import subprocess
    import sys

    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "grasp_stabilizer.services.hand_io",
            "--set",
            "hand_io.connect_timeout_s=1",
            "--set",
            'bus.hand_id="nodriver"',
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 1 and "Traceback" not in r.stderr
    # it names what it waited for and the setting that changes the wait
    assert "grasp/nodriver/alive/driver" in r.stderr and "hand_io.connect_timeout_s" in r.stderr, r.stderr


def test_recordings_after_the_same_regrasp_are_identical(system):
    _, client = system
    data = []
    for k in range(2):
        client.reset(seed=5)
        ds = client.collect(30, seed=9, dataset_id=f"e2e-repeat-{k}")
        data.append(episodes_from_parquet(client.bus.query("dataset/get", DatasetQuery(dataset_id=ds)).parquet))
    (a,), (b,) = data
    assert np.array_equal(a.s, b.s) and np.array_equal(a.u, b.u)


def test_a_pre_roll_runs_control_before_the_task_motion_and_stays_deterministic(system):
    _, client = system
    a = client.trial(20, "feedforward", seed=7, pre_roll_steps=10)
    b = client.trial(20, "feedforward", seed=7, pre_roll_steps=10)
    assert len(a.l_eval) == 20 and np.array_equal(a.l_eval, b.l_eval) and a.truth["tool_slide_mm"] == b.truth["tool_slide_mm"]
    assert a.steps == list(range(a.steps[0], a.steps[0] + 20))  # consecutive: the 20 states after the pre-roll's 10
    # the simulator started the motion on the step asked: one period in at the first recorded state, as without a pre-roll
    c = client.trial(20, "feedforward", seed=7)
    assert all(p is not None for p in a.phase_rad)
    assert a.phase_rad[0] == pytest.approx(c.phase_rad[0]) and a.phase_rad[0] > 0


def test_online_adaptation_in_lockstep_is_deterministic_and_swaps_at_fixed_steps(system):
    """The adaptive stabilizer asks the trainer for a fine-tune every 15 steps after 30; the hand
    waits for each (lockstep), so the same seed gives the same commands and the same swaps."""
    _, client = system
    ds = client.collect(120, seed=11, dataset_id="e2e-adapt")
    version = client.train([ds], epochs=5, seed=0)
    runs = []
    for _ in range(2):
        client.configure_optimizer(algorithm="adaptive", model_version=version, seed=4)
        before = client.optimizer_status()
        tr = client.trial(75, "optimizer", seed=6, pre_roll_steps=5)
        after = client.optimizer_status()
        runs.append((tr, after.adapt_swaps - before.adapt_swaps, after.adapt_refused - before.adapt_refused))
    (a, swaps_a, refused_a), (b, swaps_b, refused_b) = runs
    assert a.command_steps_ok and b.command_steps_ok
    # due at 30, 45, 60 and 75 controlled steps (the pre-roll counts): 4 within these 80 states
    assert swaps_a >= 1  # a fine-tune of a 5-epoch model on the task's own steps is kept
    assert swaps_a + refused_a == 4 and (swaps_a, refused_a) == (swaps_b, refused_b)
    assert np.array_equal(a.u, b.u) and np.array_equal(a.l_eval, b.l_eval)
    # the model behind each command (the trial's last state is answered after it ended: no command in it)
    seen = lambda tr: tr.version_per_step[:-1]  # noqa: E731
    changes = lambda v: [k for k in range(1, len(v)) if v[k] != v[k - 1]]  # noqa: E731
    assert changes(seen(a)) == changes(seen(b)) and len(changes(seen(a))) == swaps_a  # every swap at the same step in both
    # fine-tunes are due at controller steps 30, 45, ...: after the 5-step pre-roll, at trial rows 25, 40, ...
    assert set(changes(seen(a))) <= {25, 40, 55, 70}
    assert seen(a)[0] == version and all(v.startswith(version) for v in seen(a))


def test_the_arms_plan_reaches_the_recordings_and_the_optimizer_and_anticipatory_trials_are_deterministic(system):
    """arm/plan from the simulated task: recorded with every row of a search during the task (in
    bouts: motion and rest), a motion-aware model trained on it, and the anticipatory stabilizer
    over that model given the plan at every step (no fallback) - deterministic in lockstep."""
    from grasp_stabilizer.services.sim_hand.sim import HandSim
    from grasp_stabilizer.shared.contracts.msgs import ModelQuery
    from grasp_stabilizer.shared.model.predictive_model import read_artifact

    _, client = system
    tool = {"bout_work_s": 3.0, "bout_rest_s": 2.0}
    during = client.collect_during_task(1, 80, seed=13, task="hammer", tool=tool)
    (ep,) = episodes_from_parquet(client.bus.query("dataset/get", DatasetQuery(dataset_id=during[0])).parquet)
    assert ep.meta["plan_features"] == list(HandSim.PLAN_FEATURES) and ep.plan.shape == (len(ep), 2)
    # the simulator's ground truth beside every row: the grip forecast's labels
    assert ep.truth is not None and np.isfinite(ep.truth).all() and np.abs(ep.truth[:, 0]).max() > 0
    assert (ep.plan[:, 0] > 0).any() and (ep.plan[:, 0] == 0).any()  # work and rest
    static = client.collect(60, seed=14, dataset_id="e2e-plan-static")
    version = client.train(during + [static], epochs=5, seed=0, plan_features=list(HandSim.PLAN_FEATURES))
    header, _ = read_artifact(client.bus.query("model/get", ModelQuery(version=version)).artifact)
    assert header.plan_dim == 2 and header.plan_features == HandSim.PLAN_FEATURES
    assert header.holding_band is not None and len(header.holding_band) == 4  # calibrated on its recordings
    runs, forecasts, seen = [], {}, threading.Event()
    want: set[int] = set()

    def on_forecast(f):
        forecasts[f.step] = f
        if want and want <= set(forecasts):
            seen.set()

    sub = client.bus.subscribe("grip/forecast", on_forecast)
    for _ in range(2):
        forecasts.clear()  # run b's alone are checked below
        client.configure_optimizer(algorithm="anticipatory", model_version=version, seed=4)
        runs.append(client.trial(40, "optimizer", seed=6, tool=tool, pre_roll_steps=5))
    a, b = runs
    # a forecast for every state the optimizer answered, from the model in use, calibrated
    want.update(b.steps[:-1])
    if want <= set(forecasts):  # they may all be in already
        seen.set()
    assert seen.wait(15.0), sorted(want - set(forecasts))[:5]
    sub.undeclare()
    f = forecasts[b.steps[-2]]
    assert f.model_version == version and f.band == [x for lo_hi in header.holding_band for x in lo_hi]
    assert len(f.values) == client.cfg.model.horizon_T * len(f.quantities) and isinstance(f.holds, bool)
    assert a.command_steps_ok and a.model_versions == {version}
    assert a.plan_steps >= 40 and a.plan_fallbacks == 0, (a.plan_steps, a.plan_fallbacks)
    assert a.commands == b.commands and np.array_equal(a.l_eval, b.l_eval)
    lim = client.cfg.limits
    assert a.u.min() >= lim.u_min - 1e-9 and a.u.max() <= lim.u_max + 1e-9
    assert len(a.load_n) == 39 * 80 // 5 and a.load_dt_s == pytest.approx(5 * 0.0025)  # every 5th physics step of 2.5 ms
    # an arm that listens to the forecast: the trial stays deterministic, and the arm did its work
    listening = {**tool, "arm_listens": 1.0}
    c, d = (client.trial(40, "optimizer", seed=6, tool=listening, pre_roll_steps=5) for _ in range(2))
    assert c.commands == d.commands and np.array_equal(c.stroke_scale, d.stroke_scale)
    assert c.truth["arm_path_m"] > 0 and a.truth["arm_path_m"] > 0 and set(a.stroke_scale) == {1.0}

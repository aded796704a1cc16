"""Fault injection on the system as deployed (services as processes over Zenoh): the hand stays
safe and no recorded data is lost. Figures go to runs/faults.json and stdout.

``pytest -m fault`` runs these and the decoder fuzzing of tests/unit/test_fuzz.py."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from grasp_stabilizer.apps.system import SystemClient, client_config, free_port, launch
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.contracts.msgs import Command, HandEvent, InfoQuery, ModelQuery, TargetsMsg
from grasp_stabilizer.shared.model.dataset import DatasetWriter, dataset_bytes
from grasp_stabilizer.shared.model.predictive_model import ModelHeader
from grasp_stabilizer.shared.model.torch_model import save_model
from tests.conftest import random_model, report_figures, timed_keeper

pytestmark = pytest.mark.fault
ROOT = Path(__file__).resolve().parents[2]


def _report(name: str, figures: dict) -> None:
    report_figures(name, figures)
    print(name, json.dumps(figures))


def _kill(sysp, name: str) -> float:
    os.killpg(sysp.procs[name].pid, signal.SIGKILL)
    sysp.procs[name].wait()
    return time.monotonic()


def test_optimizer_killed_mid_hammering_hand_held_then_resumed(tmp_path):
    rate = 10.0
    base = {"control.rate_hz": rate, "sim_hand.clock": "realtime", "data_dir": str(tmp_path), "bus.hand_id": "fault1"}
    cfg = build_config(overrides=base)
    save_model(tmp_path / "models" / "m1.safetensors", random_model(cfg), ModelHeader.from_config(cfg, version="m1"))
    sysp = launch(base, services=("sim_hand", "hand_io", "trainer", "optimizer"), log_dir=tmp_path / "logs")
    client = SystemClient(client_config(sysp, base))
    targets: list[tuple[float, TargetsMsg]] = []
    events: list[tuple[float, HandEvent]] = []
    cmds: list[tuple[float, Command]] = []
    cv = threading.Condition()

    keep = timed_keeper(cv)

    try:
        client.wait_up(("sim_hand", "hand_io", "trainer", "optimizer"))
        client.wait_model("m1")
        info = client.bus.query("hand/raw/info", InfoQuery())
        l0 = np.array(info.grasp_posture_m)
        client.bus.subscribe("hand/raw/targets", keep(targets))
        client.bus.subscribe("hand/events", keep(events))
        client.bus.subscribe("hand/command", keep(cmds))
        client.control(op="capture_keep", keep_s=1.0)
        client.sim("start_task")
        client.control(op="set_mode", mode="stabilize", controller="optimizer")
        with cv:
            assert cv.wait_for(lambda: len(cmds) >= 30, timeout=60), "the optimizer never took control"
        t_kill = _kill(sysp, "optimizer")
        with cv:
            assert cv.wait_for(lambda: any(e.kind == "watchdog" and t > t_kill for t, e in events), timeout=30), "no watchdog"
            t_hold, ev = next((t, e) for t, e in events if e.kind == "watchdog" and t > t_kill)
            last_cmd = max(c.step for t, c in cmds if t <= t_kill)
        held_from = len(targets)
        with cv:  # a few periods of holding
            cv.wait_for(lambda: len(targets) >= held_from + 5, timeout=30)
        held_to = len(targets)
        # while the optimizer is down, wild commands under its name: clamped and rate-limited
        wild = {"n": 0}

        def on_state(st):
            if wild["n"] < 8 and st.mode == "stabilize":
                wild["n"] += 1
                client.bus.publish("hand/command", Command(step=st.step, controller="optimizer", u=[50.0, -50.0, 50.0, -50.0]))

        sub = client.bus.subscribe("hand/state", on_state)
        # (hand-IO writes a command as it arrives and again at the next reading: up to two targets a step)
        with cv:
            cv.wait_for(lambda: wild["n"] >= 8 and len(targets) >= held_to + 18, timeout=30)
        sub.undeclare()
        t_restart = time.monotonic()
        sysp.revive()
        with cv:
            assert cv.wait_for(lambda: any(t > t_restart for t, _ in cmds), timeout=60), (
                "the restarted optimizer never took control"
            )
            t_control = next(t for t, _ in cmds if t > t_restart)
        with cv:
            n = len(cmds)
            assert cv.wait_for(lambda: len(cmds) >= n + 10, timeout=30)  # and keeps it
        status = client.control(op="status")
        client.control(op="set_mode", mode="hold")
    finally:
        client.close()
        sysp.stop()
    lim = cfg.limits
    from grasp_stabilizer.shared.contracts.units import length_m_to_model

    u = np.array([length_m_to_model(np.array(m.target_length_m) - l0) for _, m in targets])  # what reached the driver
    assert u.min() >= lim.u_min - 1e-6 and u.max() <= lim.u_max + 1e-6, "a target outside [u_min, u_max] reached the driver"
    du = np.abs(np.diff(u, axis=0)).max()
    assert du <= cfg.hand_io.max_du_per_step + 1e-6, f"a step of {du} model units reached the driver"
    assert np.ptp(u[held_from - 1 : held_to], axis=0).max() < 1e-9, "the held command moved"
    w = u[held_to : held_to + 18]  # the eight wild steps
    assert np.isclose(w.max(), lim.u_max) and np.isclose(w.min(), lim.u_min), "the wild commands were not clamped to the limits"
    assert np.isclose(du, cfg.hand_io.max_du_per_step), "the wild commands were not rate-limited"
    periods_to_hold = ev.step - last_cmd
    assert periods_to_hold <= cfg.hand_io.watchdog_periods + 1
    assert status.mode == "stabilize" and status.controller == "optimizer"  # no operator action in between
    _report(
        "optimizer_killed",
        {
            "rate_hz": rate,
            "kill_to_hold_s": round(t_hold - t_kill, 3),
            "kill_to_hold_periods": periods_to_hold,
            "watchdog_periods": cfg.hand_io.watchdog_periods,
            "restart_to_control_s": round(t_control - t_restart, 3),
            "targets_checked": len(targets),
            "wild_commands": wild["n"],
            "max_du_model_units": round(float(du), 4),
        },
    )


def test_search_collector_killed_mid_search_keeps_its_rows_and_resumes(tmp_path):
    base = {"data_dir": str(tmp_path), "bus.hand_id": "fault3"}
    sysp = launch(base, services=("sim_hand", "hand_io", "search_collector"), log_dir=tmp_path / "logs")
    client = SystemClient(client_config(sysp, base))
    try:
        client.wait_up(("sim_hand", "hand_io", "search_collector"))
        seen = [0]
        ev = threading.Event()

        def on_progress(p):
            seen[0] = max(seen[0], p.done)
            if p.done >= 130:
                ev.set()

        client.bus.subscribe("collect/progress", lambda p: on_progress(p) if p.job == "cut" else None)
        from grasp_stabilizer.shared.contracts.msgs import CollectRequest

        assert client.bus.query("collect", CollectRequest(steps=400, dataset_id="cut")).ok
        assert ev.wait(120)
        _kill(sysp, "search_collector")
        seen_at_kill = seen[0]
        root = tmp_path / "datasets"
        _, rows = dataset_bytes(root, "cut")  # readable as it was left
        assert rows % 50 == 0 and 100 <= rows <= seen_at_kill + 50 and not (root / "cut" / "done").exists()
        parts = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in (root / "cut").glob("part-*.parquet")}
        client.wait_gone(("search_collector",))
        sysp.revive()
        client.wait_up(("search_collector",))
        client.collect(400, dataset_id="cut", resume=True)
        data, total = dataset_bytes(root, "cut")
        assert total == 400 and (root / "cut" / "done").exists()
        for name, digest in parts.items():  # the old parts are untouched
            assert hashlib.sha256((root / "cut" / name).read_bytes()).hexdigest() == digest
        meta = json.loads((root / "cut" / "meta.json").read_text())
        assert meta["resumed_at_rows"] == [rows]
    finally:
        client.close()
        sysp.stop()
    _report(
        "search_collector_killed",
        {
            "rows_reported_before_kill": seen_at_kill,
            "rows_on_disk_after_kill": rows,
            "rows_after_resume": total,
            "old_parts_unchanged": len(parts),
        },
    )


def test_trainer_killed_mid_training_never_serves_a_partial_model(tmp_path):
    w = DatasetWriter(tmp_path / "datasets", "d1", {"mode": "variable", "tool": "synthetic"})
    rng = np.random.default_rng(0)
    for k in range(300):
        w.add(k, k * 0.2, rng.uniform(0, 1, 13).tolist(), rng.uniform(0, 1, 8).tolist(), rng.uniform(-0.5, 0.5, 4).tolist())
    w.close()
    base = {"data_dir": str(tmp_path), "bus.hand_id": "fault4", "train.split_block_steps": 20}
    sysp = launch(base, services=("search_collector", "trainer"), log_dir=tmp_path / "logs")
    client = SystemClient(client_config(sysp, base))
    try:
        client.wait_up(("search_collector", "trainer"))
        v1 = client.train(["d1"], epochs=2)
        started = threading.Event()
        client.bus.subscribe("train/progress", lambda p: started.set() if p.job != v1 and p.done >= 1 else None)
        from grasp_stabilizer.shared.contracts.msgs import TrainRequest

        rep = client.bus.query("train", TrainRequest(dataset_ids=["d1"], epochs=5000))
        assert rep.ok and started.wait(60)
        _kill(sysp, "trainer")
        client.wait_gone(("trainer",))
        sysp.revive()
        client.wait_up(("trainer",))
        latest = client.bus.query("model/get", ModelQuery(version="latest"))
        assert latest.ok and latest.version == v1
        assert not client.bus.query("model/get", ModelQuery(version=rep.run_id)).ok
        files = sorted(p.name for p in (tmp_path / "models").iterdir())
    finally:
        client.close()
        sysp.stop()
    assert files == [f"{v1}.safetensors"], files
    _report("trainer_killed", {"latest_after_restart": v1, "model_files": files})


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_up_stops_cleanly_and_flushes(tmp_path, sig):
    port = free_port()
    hand = f"fault8{os.getpid()}{int(sig)}"
    rec = tmp_path / "up.rrd"
    sets = [
        f"data_dir={json.dumps(str(tmp_path))}",
        f'bus.hand_id="{hand}"',
        'monitor.sink="file"',
        f"monitor.path={json.dumps(str(rec))}",
        'monitor.recording_id="fault8"',
    ]
    up = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "grasp_stabilizer.apps.cli",
            "up",
            "--router",
            f"tcp/127.0.0.1:{port}",
            *[a for s in sets for a in ("--set", s)],
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    cfg = build_config(
        overrides={"bus.mode": "client", "bus.connect": [f"tcp/127.0.0.1:{port}"], "bus.hand_id": hand, "bus.open_retry_s": 60}
    )
    seen = [0]
    ev = threading.Event()
    try:
        client = SystemClient(cfg)
        try:
            client.wait_up(timeout_s=90)
            from grasp_stabilizer.shared.contracts.msgs import CollectRequest

            def on_progress(p):
                seen[0] = max(seen[0], p.done)
                if p.done >= 120:
                    ev.set()

            client.bus.subscribe("collect/progress", lambda p: on_progress(p) if p.job == "sd" else None)
            assert client.bus.query("collect", CollectRequest(steps=5000, dataset_id="sd")).ok
            assert ev.wait(120)
        finally:
            client.close()
        t0 = time.monotonic()
        os.kill(up.pid, sig)  # to `up` only: it stops its services in order
        out, _ = up.communicate(timeout=60)
        t_stop = time.monotonic() - t0
    finally:
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGKILL)
    assert up.returncode == 0, out
    assert "did not stop" not in out, out
    left = subprocess.run(["pgrep", "-f", hand], capture_output=True, text=True).stdout.split()
    assert not left, f"processes left behind: {left}"
    _, rows = dataset_bytes(tmp_path / "datasets", "sd")
    assert rows >= seen[0], (rows, seen[0])  # every row reported recorded is on disk: the last group was flushed
    from grasp_stabilizer.apps.plots import read_recording

    recd = read_recording(rec)
    assert "/hand/C" in recd and len(recd["/hand/C"]) >= rows
    _report(
        f"clean_shutdown_{sig.name}",
        {
            "stop_s": round(t_stop, 2),
            "rows_reported": seen[0],
            "rows_on_disk": rows,
            "recording_state_rows": len(recd["/hand/C"]),
        },
    )
    assert t_stop <= 5.0 + 1.0, f"stopping took {t_stop:.1f} s"  # 5 s, plus the merge of the recording


def test_router_restarted_mid_run_everything_reconnects(tmp_path):
    rate = 10.0
    base = {"control.rate_hz": rate, "sim_hand.clock": "realtime", "data_dir": str(tmp_path), "bus.hand_id": "fault2"}
    cfg = build_config(overrides=base)
    save_model(tmp_path / "models" / "m1.safetensors", random_model(cfg), ModelHeader.from_config(cfg, version="m1"))
    names = ("sim_hand", "hand_io", "trainer", "optimizer")
    sysp = launch(base, services=names, topology="router", log_dir=tmp_path / "logs")
    client = SystemClient(client_config(sysp, base))
    cmds: list[tuple[float, Command]] = []
    cv = threading.Condition()

    def on_cmd(c):
        with cv:
            cmds.append((time.monotonic(), c))
            cv.notify_all()

    try:
        client.wait_up(names)
        client.wait_model("m1")
        client.bus.subscribe("hand/command", on_cmd)
        client.control(op="capture_keep", keep_s=1.0)
        client.control(op="set_mode", mode="stabilize", controller="optimizer")
        with cv:
            assert cv.wait_for(lambda: len(cmds) >= 20, timeout=60)
        before = client.control(op="status").counters
        t_kill = _kill(sysp, "router")
        with cv:
            last_before = max(c.step for t, c in cmds if t <= t_kill)
        sysp.revive()
        t_back = time.monotonic()
        with cv:  # every service's session finds the new router by itself, and the loop runs again
            assert cv.wait_for(lambda: any(t > t_back for t, _ in cmds), timeout=60), "the loop did not resume"
            t_resume, first_after = next((t, c.step) for t, c in cmds if t > t_back)
            n = len(cmds)
            assert cv.wait_for(lambda: len(cmds) >= n + 20, timeout=30)
        client.wait_up(names, timeout_s=30)  # and their liveliness tokens are back
        after = client.control(op="status")
        assert after.mode == "stabilize" and after.controller == "optimizer"
        missed = after.counters.get("missed", 0) - before.get("missed", 0)
        client.control(op="set_mode", mode="hold")
    finally:
        client.close()
        sysp.stop()
    assert not [n for n in sysp.dead() if n != "router" and sysp.procs[n].returncode not in (0, None)], "a service crashed"
    # the hand's steps went on (real time) while no reading reached hand_io: the outage in steps
    _report(
        "router_restarted",
        {
            "rate_hz": rate,
            "outage_s": round(t_resume - t_kill, 2),
            "steps_without_control": first_after - last_before - 1,
            "missed_counted_by_hand_io": missed,
        },
    )
    assert first_after - last_before - 1 <= (t_resume - t_kill) * rate + 2


def test_sigterm_to_an_experiment_stops_the_services_it_launched(tmp_path):
    """A job scheduler or `timeout` ends a command with SIGTERM: the services an experiment
    launched go with it (as on Ctrl-C), none is left running."""
    import uuid

    mark = uuid.uuid4().hex
    env = {**os.environ, "GS_SIGTERM_TEST": mark}

    def ours() -> list[int]:
        out = []
        for d in os.listdir("/proc"):
            if d.isdigit() and int(d) != exp.pid:
                try:
                    with open(f"/proc/{d}/environ", "rb") as f:
                        if f"GS_SIGTERM_TEST={mark}".encode() in f.read().split(b"\0"):
                            with open(f"/proc/{d}/stat") as g:
                                if g.read().rsplit(")", 1)[1].split()[0] != "Z":
                                    out.append(int(d))
                except OSError:
                    continue
        return out

    exp = subprocess.Popen(
        [sys.executable, "-m", "grasp_stabilizer.apps.cli", "experiment", "hammer", "--quick", "--trials", "1",
         "--conditions", "none", "--cache", str(tmp_path / "cache"), "--json", str(tmp_path / "out.json"),
         "--set", f'bus.hand_id="sigterm{os.getpid()}"'],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while len(ours()) < 3 and exp.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)  # until its services are up (the router and at least two services)
        assert exp.poll() is None and len(ours()) >= 3, "the experiment did not launch its services"
        exp.send_signal(signal.SIGTERM)  # the command alone, not its process group
        exp.wait(timeout=60)
        deadline = time.monotonic() + 20
        while ours() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not ours(), f"left running after SIGTERM: {ours()}"
    finally:
        if exp.poll() is None:
            exp.kill()
        for pid in ours():
            os.kill(pid, signal.SIGKILL)


def test_an_interrupt_while_launching_stops_what_was_started(monkeypatch, tmp_path):
    """SIGTERM (or Ctrl-C) can land while ``launch`` is still starting processes, before the caller
    holds the Launch to stop: what was started is stopped there, nothing is left running (seen in
    the full suite under load: a service of an experiment outlived the experiment's SIGTERM)."""
    import subprocess as sp

    import grasp_stabilizer.apps.system  # noqa: F401 - the package imports its launch module

    launch_mod = sys.modules["grasp_stabilizer.apps.system.launch"]  # the module (the package's name is the function)

    started: list[sp.Popen] = []
    real_popen, real_save = sp.Popen, launch_mod.save_config
    calls = {"n": 0}

    def popen(*a, **k):
        p = real_popen(*a, **k)
        started.append(p)
        return p

    def save(*a, **k):
        calls["n"] += 1
        if calls["n"] == 2:  # the router and the first service are running: the signal comes now
            raise KeyboardInterrupt("signal 15")
        return real_save(*a, **k)

    monkeypatch.setattr(launch_mod.subprocess, "Popen", popen)
    monkeypatch.setattr(launch_mod, "save_config", save)
    with pytest.raises(KeyboardInterrupt):
        launch_mod.launch(
            {"bus.hand_id": f"interrupted{os.getpid()}", "data_dir": str(tmp_path)},
            services=("trainer", "optimizer"),
            topology="router",
        )
    assert len(started) == 2  # the router and the trainer
    assert all(p.poll() is not None for p in started), "a process started before the interrupt is still running"

"""The experiment harness end to end, as deployed (every service its own process): ``--quick``
runs every task, tool variant and condition once, short, and writes the JSON, plots and page;
a trial whose service dies is reported failed with the reason and the next trials still run.
This checks the harness, not the science (docs/results.md has that)."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading

import pytest

from grasp_stabilizer.lab.experiment import VARIANTS, make_plan, run_experiment
from grasp_stabilizer.shared.contracts import controllers
from grasp_stabilizer.shared.contracts.config import build_config
from tests.conftest import SOURCE_TREE

pytestmark = pytest.mark.xdist_group(SOURCE_TREE)  # reads or writes the source tree while it runs (tests/conftest.py)

FIELDS = {
    "seed",
    "l_eval_ma_0s",
    "l_eval_ma_30s",
    "l_eval_ma_60s",
    "tool_slide_mm",
    "tool_slide_abs_mm",
    "tool_rot_deg",
    "released_at_s",
    "l_eval_phase",
    "mean_tension_n",
    "rms_tension_n",
    "peak_tension_n",
    "coupling",
    "tension_coupling",
    "channel_tension_n",
    "slide_p95_mm",
    "slide_max_mm",
    "turn_p95_deg",
    "turn_max_deg",
    "outside_s",
    "slide_end_mm",
    "turn_end_deg",
    "task_tension_n",
    "work_tension_n",
    "rest_tension_n",
    "pred_error",
    "pred_error_T",
    "smoothness",
    "opt_median_ms",
    "opt_p99_ms",
    "forecast",
    "arm_path_m",
    "work_m",
    "stroke_scale_mean",
    "timing",
    "reflex",
    "error",
}


def test_quick_all_runs_end_to_end_and_writes_json_plots_and_page(tmp_path):
    out = tmp_path / "all.json"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "grasp_stabilizer.apps.cli",
            "experiment",
            "all",
            "--quick",
            "--cache",
            str(tmp_path / "cache"),
            "--json",
            str(out),
            "--plots",
            str(tmp_path / "plots"),
            "--doc",
            str(tmp_path / "results.md"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert set(res["experiments"]) == {"hammer", "vacuum", "broom", *VARIANTS}
    plan = make_plan("all", quick=True)
    for run in plan.runs:
        ex = res["experiments"][run.name]
        name = run.name
        # the run's conditions, and at most the firm curve's refinement below its T_min
        assert set(run.conditions or plan.conditions) <= set(ex["conditions"]), name
        assert len(set(ex["conditions"]) - set(run.conditions or plan.conditions)) <= 1, name
        assert ex["frontier"]["points"] and "tension_ratio" in ex["frontier"], name
        assert {"mass_kg", "handle_radius_m", "handle_length_m", "friction", "speed"} <= set(ex["tool"])
        for cond, rows in ex["conditions"].items():
            assert len(rows) == 1 and set(rows[0]) == FIELDS, (name, cond)
            assert rows[0]["error"] is None, (name, cond, rows[0]["error"])
            assert rows[0]["l_eval_ma_0s"] is not None and rows[0]["l_eval_ma_60s"] is None  # 3 s trials
            # the optimiser's time only for a controller that computes (not feedforward, not firm)
            alg, mode, _ = controllers.condition(cond)
            assert (rows[0]["opt_median_ms"] is None) == (not controllers.get(alg).timed)
            r0 = rows[0]
            assert r0["task_tension_n"] > 0 and r0["peak_tension_n"] >= r0["task_tension_n"] and r0["mean_tension_n"] > 0
            assert r0["rms_tension_n"] >= r0["task_tension_n"] and r0["coupling"] is not None
            # the yardstick's figures: the p95 within the max, the end pose within the max, the effort per channel
            assert r0["slide_p95_mm"] <= r0["slide_max_mm"] and r0["slide_end_mm"] <= r0["slide_max_mm"]
            assert r0["turn_p95_deg"] <= r0["turn_max_deg"] and r0["outside_s"] >= 0.0
            assert len(r0["channel_tension_n"]) == 4 and sum(r0["channel_tension_n"]) == pytest.approx(r0["task_tension_n"])
            assert r0["work_tension_n"] is not None  # the hammer works from the motion's start
            assert r0["seed"] in range(50_000, 60_000)  # an evaluation seed
            # the model's error is scored for a condition that runs over a model, never for one without
            assert (rows[0]["pred_error"] is not None) == (mode is not None), (name, cond)
    assert res["experiments"]["hammer-heavy"]["tool"]["mass_kg"] == 0.5
    assert res["seeds"]["range"] == "evaluation" and res["seeds"]["seeds"] == [50_000]  # the JSON names its seed range
    assert res["training"]["curves"]["variable"][0]["test_loss"] and res["training"]["curves"]["constant"][0]["test_loss"]
    pngs = {p.name for p in (tmp_path / "plots").iterdir()}
    assert {"l_eval_hammer.png", "bars_vacuum.png", "success_broom.png", "training.png", "l_eval_vs_slide.png"} <= pngs
    page = (tmp_path / "results.md").read_text()
    assert "## hammer-slick" in page and "](plots/training.png)" in page
    err = " ".join(r.stderr.split())  # rich wraps long lines
    # a fresh cache: per tool of its own (5: the variants in bouts or at an irregular tempo share their
    # tool's models) Variable, Constant, task and plan data and models for the paper's tools, Variable,
    # task and plan for the changed hammers (what their conditions need): 3 x 4 + 2 x 3 = 18 searches,
    # the task and plan models' with episodes during the motion (10); the plan-blind ablation trains
    # on the plan model's data (3 + 2 bout variants' from the cache); the training curves' first
    # seed is the hammer's own pair, reused within the run
    assert err.count("search 2 x 120 steps") == 18 and err.count("episodes during the task motion") == 10
    assert err.count("without the plan") == 3 and err.count("from the cache") == 15

    # again: the models come from the cache, nothing is searched or trained twice
    r2 = subprocess.run(
        [
            sys.executable,
            "-m",
            "grasp_stabilizer.apps.cli",
            "experiment",
            "hammer",
            "--quick",
            "--conditions",
            "none,stabilizer",
            "--cache",
            str(tmp_path / "cache"),
            "--json",
            str(tmp_path / "h.json"),
            "--record",
            str(tmp_path / "h.rrd"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r2.returncode == 0, r2.stderr[-3000:]
    err2 = " ".join(r2.stderr.split())
    assert "variable model" in err2 and err2.count("from the cache") == 1 and "search 2 x" not in err2
    h = json.loads((tmp_path / "h.json").read_text())
    assert set(h["conditions"]) == {"none", "stabilizer"} and h["task"]["name"] == "hammer"
    from grasp_stabilizer.apps.plots import read_recording

    rec = read_recording(tmp_path / "h.rrd")  # every service's part, merged into one recording
    assert {"/hand/C", "/command/u", "/truth/tool_slide_mm"} <= set(rec)


def test_bad_input_is_refused_before_anything_starts(tmp_path):
    for args, msg in (
        (["experiment", "hamer"], "unknown experiment"),
        (["experiment", "hammer", "--trials", "0"], "--trials"),
        (["experiment", "hammer", "--conditions", "none,pid"], "unknown condition"),
        (["experiment", "hammer", "--tool-mass", "-2"], "mass_kg"),
    ):
        r = subprocess.run(
            [sys.executable, "-m", "grasp_stabilizer.apps.cli", *args, "--cache", str(tmp_path / "c")],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert r.returncode == 2 and msg in r.stderr, (args, r.stderr)
        assert not (tmp_path / "c").exists()  # nothing was started or written


def test_a_trial_whose_service_dies_is_reported_and_the_rest_run(tmp_path):
    plan = make_plan("hammer", quick=True, conditions="none,stabilizer,reactive", seconds=8.0)

    def kill_optimizer_mid_trial(h, run, cond, j):
        if cond != "stabilizer":
            return
        # once the optimizer has commanded this trial, kill it: the trial must fail, saying why
        p = h.launch.procs["optimizer"]
        first = threading.Event()
        sub = h.client.bus.subscribe("optimizer/stats", lambda _: first.set())

        def kill():
            if first.wait(60):
                os.killpg(p.pid, signal.SIGKILL)
            sub.undeclare()

        threading.Thread(target=kill, daemon=True).start()

    res = run_experiment(plan, build_config(), tmp_path / "cache", log=lambda *_: None, before_trial=kill_optimizer_mid_trial)
    rows = res["conditions"]
    assert rows["none"][0]["error"] is None
    err = rows["stabilizer"][0]["error"]
    assert err is not None and "optimizer" in err and rows["stabilizer"][0]["l_eval_ma_0s"] is None
    assert rows["reactive"][0]["error"] is None  # the optimizer was restarted and the next trial ran
    assert rows["reactive"][0]["opt_median_ms"] is not None
    assert res["restarts"] == {"optimizer": 1}


def test_trials_dealt_to_two_hands_give_the_rows_of_one(tmp_path):
    """``--hands 2``: the trials run on two simulated hands at once, through one optimizer; each
    lockstep trial's course depends on its seed alone, so every row is the one hand's row."""
    plan = dataclasses.replace(make_plan("hammer", quick=True, conditions="none,firm:2,stabilizer", seconds=4.0), trials=2)
    one = run_experiment(plan, build_config(), tmp_path / "cache", log=lambda *_: None, hands=1)
    lines: list[str] = []
    two = run_experiment(plan, build_config(), tmp_path / "cache", log=lines.append, hands=2)
    assert two["hands"] == 2 and any("from the cache" in x for x in lines)  # the same model, not a new one
    timed = {"opt_median_ms", "opt_p99_ms", "timing", "reflex"}  # wall-clock figures
    for cond, rows in one["conditions"].items():
        assert [r["seed"] for r in two["conditions"][cond]] == [r["seed"] for r in rows] == [50_000, 50_001]  # evaluation seeds
        for a, b in zip(rows, two["conditions"][cond]):
            assert a["error"] is None and b["error"] is None, (cond, a["error"], b["error"])
            assert {k: v for k, v in a.items() if k not in timed} == {k: v for k, v in b.items() if k not in timed}, cond


def test_an_arm_that_listens_gets_a_forecast_calibrated_on_tracked_trials_and_a_slowed_arm_does_less(tmp_path):
    """``anticipatory@listen``: the harness calibrates the forecast of the controller on tracked
    trials (tuning seeds) first, and the arm listens to it; ``anticipatory@arm:0.6`` strokes at
    0.6 of the amplitude, so on the same seed its work is 0.6 of the full arm's."""
    from grasp_stabilizer.services.sim_hand import hands
    from grasp_stabilizer.shared.contracts.config import load_config

    cfg = load_config(None, [f"{k}={json.dumps(v)}" for k, v in hands.preset("flexible").items()])
    plan = make_plan("hammer", quick=True, conditions="anticipatory,anticipatory@listen,anticipatory@arm:0.6", seconds=8.0)
    lines: list[str] = []
    res = run_experiment(plan, cfg, tmp_path / "cache", log=lines.append)["experiments"]["hammer"]["conditions"]
    assert any("calibrated on 3 tracked trials" in x for x in lines), lines
    full, listen, slow = (res[c][0] for c in ("anticipatory", "anticipatory@listen", "anticipatory@arm:0.6"))
    assert all(r["error"] is None for r in (full, listen, slow))
    assert full["work_m"] > 0 and slow["work_m"] == pytest.approx(0.6 * full["work_m"], rel=1e-6)
    assert slow["stroke_scale_mean"] == pytest.approx(0.6) and full["stroke_scale_mean"] == 1.0
    assert 0.5 <= listen["stroke_scale_mean"] <= 1.0 and listen["work_m"] <= full["work_m"] + 1e-9
    # the calibrated forecast's call, stroke by stroke, for the controller with and without the arm
    for r in (full, listen):
        assert r["forecast"] and all(p is not None and 0 <= p <= 1 for p, _ in r["forecast"]["per_stroke"])


def test_heldout_draws_run_end_to_end_with_their_firm_curves(tmp_path):
    """``experiment heldout --quick``: a drawn tool gets its own models, firm curve and conditions on
    evaluation seeds; the JSON holds the draw's tool, its frontier and the summary over draws."""
    out = tmp_path / "heldout.json"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "grasp_stabilizer.apps.cli",
            "experiment",
            "heldout",
            "--quick",
            "--draws",
            "1",
            "--tasks",
            "hammer",
            "--cache",
            str(tmp_path / "cache"),
            "--json",
            str(out),
            "--doc",
            str(tmp_path / "heldout.md"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert list(res["experiments"]) == ["hammer-draw0"]
    ex = res["experiments"]["hammer-draw0"]
    assert ex["tool_overrides"]["mass_kg"] != 0.35 and {"points", "t_min_n", "t_min_level_mm"} <= set(ex["frontier"])
    # every trial ran, the model-based ones over the draw's own models (its tool changes, and its motion)
    errors = [(c, r["error"]) for c, rows in ex["conditions"].items() for r in rows if r["error"]]
    assert not errors, errors
    assert {"plan", "task"} <= set(ex["models"]) and not any("error" in m for m in ex["models"].values())
    assert res["heldout"]["seeds"]["range"] == "heldout" and res["heldout"]["seeds"]["seeds"] == [90_000]
    assert res["seeds"]["range"] == "evaluation"
    summ = res["heldout"]["summary"]
    assert {"none", "anticipatory", "scheduled"} <= set(summ) and summ["none"]["draws"] == 1
    assert "## Held-out tools" in (tmp_path / "heldout.md").read_text()
    # another page shows the held-out summary from this run's JSON, naming the run it came from
    base = {k: v for k, v in res.items() if k != "heldout"}
    base["plan"] = {**base["plan"], "experiment": "hammer"}  # a page of its own, not a held-out run
    (tmp_path / "base.json").write_text(json.dumps(base))
    cli = [sys.executable, "-m", "grasp_stabilizer.apps.cli", "report", str(tmp_path / "base.json")]
    page_args = ["--doc", str(tmp_path / "page.md"), "--plots", str(tmp_path / "plots")]
    r = subprocess.run([*cli, *page_args, "--heldout", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    page = (tmp_path / "page.md").read_text()
    assert "## Held-out tools" in page and "_From `grasp-stabilizer experiment heldout --quick" in page
    assert "The anticipatory stabilizer's held-out goals" in page
    r = subprocess.run([*cli, *page_args, "--heldout", str(tmp_path / "base.json")], capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "is not the JSON of an `experiment heldout` run" in r.stdout + r.stderr

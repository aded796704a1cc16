"""The command line: benchmark output, config errors."""

import json
import subprocess
import sys


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "grasp_stabilizer.apps.cli", *args], capture_output=True, text=True, timeout=300)


def test_bench_optimizer_writes_its_figures(tmp_path):
    out = tmp_path / "b.json"
    r = _cli("bench", "optimizer", "--steps", "30", "--json", str(out))
    assert r.returncode == 0, r.stderr
    data = json.loads(out.read_text())
    for key in ("median_ms", "p99_ms", "flop_limit_ms", "params"):
        assert key in data
    assert data["params"]["c_epoch"] == 10 and data["threads"] == 1
    assert 0 < data["flop_limit_ms"] < data["median_ms"]
    assert data["cpu"] and data["per_hand_vs_flop_limit"] > 1.0 and data["stacked"] is False
    whole = data["controllers_whole_step"]
    assert set(whole) == {"stabilizer", "adaptive"}
    for figs in whole.values():
        assert 0 < figs["median_ms"] <= figs["p99_ms"]
    # one hand's products (26 and 13 rows) through the five layers, BLAS against a compiled small-GEMM
    sp = data["small_products"]
    assert [p["shape"] for p in sp["products"]][:2] == ["26x40x100", "26x100x100"] and len(
        sp["products"]
    ) == 8  # 26 and 13 rows x four products
    assert all(p["blas_gflops"] > 0 and p["compiled_gflops"] > 0 for p in sp["products"])
    assert sp["choice"] in ("BLAS", "compiled small-GEMM") and sp["in_the_kernel"] == "BLAS (np.dot)"


def test_bench_optimizer_stacks_hands_and_runs_a_torch_device(tmp_path):
    out = tmp_path / "b.json"
    r = _cli("bench", "optimizer", "--steps", "20", "--hands", "3", "--controllers", "", "--json", str(out))
    assert r.returncode == 0, r.stderr
    data = json.loads(out.read_text())
    assert data["stacked"] is True and data["blocking"].startswith("3 hands:") and data["controllers_whole_step"] == {}
    r = _cli("bench", "optimizer", "--device", "cpu", "--hands", "2", "--json", str(out))
    assert r.returncode == 0, r.stderr
    (row,) = json.loads(out.read_text())["rows"]
    assert row["hands"] == 2 and row["torch-cpu_per_hand_ms"] > 0 and row["cpu-fused_per_hand_ms"] > 0


def test_bench_sim_writes_medians_of_its_runs(tmp_path):
    out = tmp_path / "s.json"
    r = _cli("bench", "sim", "--seconds", "1", "--runs", "3", "--task", "broom", "--json", str(out))
    assert r.returncode == 0, r.stderr
    broom = json.loads(out.read_text())["tasks"]["broom"]
    rtfs = sorted(e["rtf"] for e in broom["runs"])
    assert len(rtfs) == 3 and broom["rtf_median"] == rtfs[1]
    assert broom["rtf_min"] == rtfs[0] and broom["rtf_max"] == rtfs[2]
    for e in broom["runs"]:
        assert 0 < e["cpu_share"] <= 1.001 and e["rtf_cpu"] >= e["rtf"] * 0.999  # rounded to 3 and 2 places
        assert e["steal_share"] is None or 0 <= e["steal_share"] <= 1


def test_bad_config_value_exits_with_the_field_named():
    r = _cli("config", "--set", "model.horizon_T=-1")
    assert r.returncode == 2
    assert "model.horizon_T" in r.stderr


def test_sim_run_writes_the_documented_figures(tmp_path):
    out = tmp_path / "s.json"
    r = _cli("sim", "run", "--task", "vacuum", "--seconds", "2", "--seed", "1", "--tool-mass", "1.5", "--json", str(out))
    assert r.returncode == 0, r.stderr
    data = json.loads(out.read_text())
    assert data["task"] == "vacuum" and data["seed"] == 1
    assert data["tool"] == {
        "mass_kg": 1.5,
        "handle_radius_m": 0.014,
        "handle_length_m": 0.95,
        "friction": 0.5,
        "speed": 1.0,
        "bout_work_s": 0.0,
        "bout_rest_s": 0.0,
        "tempo_jitter": 0.05,
        "amplitude_jitter": 0.15,
    }
    for key in (
        "rtf",
        "rtf_cpu",
        "cpu_share",
        "tool_slide_mm",
        "tool_rot_deg",
        "released_at_s",
        "l_eval_ma_0s",
        "l_eval_ma_30s",
        "l_eval_ma_60s",
    ):
        assert key in data
    assert data["rtf"] > 0
    # CPU time can't exceed the wall time it was measured in (one thread), so rtf_cpu >= rtf, to
    # within how well two clocks agree: the wall clock (CLOCK_MONOTONIC) is slewed by NTP by up
    # to 500 ppm and the thread's CPU clock is not (a run measured cpu_share 1 + 6.4e-6)
    assert 0 < data["cpu_share"] <= 1.0 + 5e-4 and data["rtf_cpu"] >= data["rtf"] * (1 - 5e-4)


def test_sim_run_refuses_an_unphysical_tool():
    r = _cli("sim", "run", "--task", "hammer", "--handle-radius", "0", "--seconds", "1")
    assert r.returncode == 2 and "handle_radius_m" in r.stderr


def test_hand_brings_its_preset_over_the_file_and_under_the_sets(tmp_path):
    """--hand applies the hand's sizes (from its settings in the file), the file's other values
    stay, a --set wins over the preset; an unknown hand and bad hand settings are one line each."""

    def cfg(*args):
        r = _cli("config", *args)
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout)

    f = tmp_path / "c.json"
    f.write_text(
        json.dumps(
            {"hand": {"n_loadcells": 9}, "stabilizer": {"c_epoch": 3}, "hands": {"myohand": {"loadcells": ["3mcskin_coll_r"]}}}
        )
    )
    got = cfg("--config", str(f), "--hand", "myohand")
    sizes = lambda h: {k: h[k] for k in ("n_muscles", "n_loadcells")}  # noqa: E731
    assert got["sim_hand"]["hand"] == "myohand" and sizes(got["hand"]) == {"n_muscles": 4, "n_loadcells": 1}
    assert got["hand"]["loadcell_pos_mm"] == [[-40.3, 4.6, -10.0]]  # the one cell's place, from the hand's table
    assert got["stabilizer"]["c_epoch"] == 3
    # a --set of the cell count wins; the hand's layout, which no longer describes the cells, goes
    seven = cfg("--hand", "myohand", "--set", "hand.n_loadcells=7")["hand"]
    assert seven["n_loadcells"] == 7 and seven["loadcell_pos_mm"] is None
    assert sizes(cfg("--set", "sim_hand.hand=myohand")["hand"]) == {"n_muscles": 4, "n_loadcells": 19}  # named in the config
    flex = cfg("--hand", "flexible")["hand"]
    assert sizes(flex) == {"n_muscles": 4, "n_loadcells": 9} and len(flex["loadcell_pos_mm"]) == 9
    r = _cli("config", "--hand", "nope")
    assert r.returncode == 2 and "unknown hand 'nope'; choose one of flexible, myohand" in r.stderr
    r = _cli("config", "--hand", "myohand", "--set", 'hands.myohand.tone={"EPL_r": 2}')
    assert r.returncode == 2 and "hands.myohand.tone" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_a_trial_that_cannot_finish_is_one_error_line_not_a_traceback(monkeypatch):
    """Found by the chaos run: every `stabilize` whose services went away mid-trial printed a
    traceback; a user acts on the reason, so it is one red line and exit 1."""
    import contextlib

    from typer.testing import CliRunner

    from grasp_stabilizer.apps import cli
    from grasp_stabilizer.apps.cli import hand
    from grasp_stabilizer.apps.system import TrialFailed

    class Client:
        class cfg:
            class control:
                rate_hz = 5.0

        def has_simulator(self):
            return True

        def trial(self, *args, **kwargs):
            raise TrialFailed("service sim_hand, hand_io went away after 215 of 226 steps")

    monkeypatch.setattr(hand, "_client", lambda config, sets: contextlib.nullcontext(Client()))
    res = CliRunner().invoke(cli.app, ["stabilize", "--seconds", "45"])
    assert res.exit_code == 1 and isinstance(res.exception, SystemExit), res.exception
    assert "error: service sim_hand, hand_io went away after 215 of 226 steps" in res.output
    assert "Traceback" not in res.output

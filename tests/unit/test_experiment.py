"""The experiment harness's pure parts: the plan refuses bad input before anything runs, the cache
key follows what a model depends on, the per-trial figures and their summary, the report."""

import json
import threading

import numpy as np
import pytest

from grasp_stabilizer.lab.experiment import (  # noqa: I001
    COARSE_FRONTIER,
    CONDITIONS,
    VARIANTS,
    ExperimentError,
    cache_key,
    claims,
    failed_row,
    figures,
    make_plan,
    plots,
    report,
    summarize,
    tables,
    trial_row,
)
from grasp_stabilizer.shared.contracts.config import build_config


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(experiment="hamer"), "unknown experiment 'hamer'"),
        (dict(experiment="hammer", conditions="none,stabiliser"), "unknown condition.*'stabiliser'"),
        (dict(experiment="hammer", conditions="none,none"), "named twice"),
        (dict(experiment="hammer", trials=0), "--trials must be a whole number >= 1"),
        (dict(experiment="hammer", trials=-3), "--trials"),
        (dict(experiment="hammer", seconds=0.0), "--seconds"),
        (dict(experiment="hammer", tool={"mass_kg": -1.0}), "mass_kg"),
        (dict(experiment="vacuum", tool={"handle_radius_m": 0.5}), "handle_radius_m"),
        (dict(experiment="broom", tool={"friction": 0.0}), "friction"),
        (dict(experiment="hammer", tool={"speed": 50.0}), "speed"),
        (dict(experiment="all", tool={"mass_kg": 0.5}), "tool overrides go with one task"),
    ],
)
def test_bad_input_is_refused_with_a_clear_message(kwargs, match):
    with pytest.raises(ExperimentError, match=match):
        make_plan(**kwargs)


def test_plans():
    p = make_plan("all")
    assert [r.name for r in p.runs] == ["hammer", "vacuum", "broom", *VARIANTS]
    # every condition but the 4 mm `firm` (firm:4 of the firm curve is the same), and the curve at whole mm
    want = tuple(c for c in CONDITIONS if c != "firm") + COARSE_FRONTIER
    assert p.training and p.trials == 5 and p.conditions == want and "firm-shaped" in CONDITIONS
    assert {r.name: r.seconds for r in p.runs}["vacuum"] == 70.0  # the paper's vacuuming length
    assert all(len(r.tool) > 0 for r in p.runs[3:])  # the variants change the tool
    h = make_plan("hammer", trials=2, seconds=20, conditions="none, mppi", tool={"mass_kg": 0.5, "speed": None})
    assert h.runs[0].tool == {"mass_kg": 0.5} and h.conditions == ("none", "mppi") and not h.training
    q = make_plan("all", trials=5, quick=True)
    assert q.trials == 1 and q.quick and all(r.seconds <= 5 for r in q.runs) and q.training_seeds == 1
    assert make_plan("training").runs == ()


def test_cache_key_follows_what_the_model_depends_on():
    cfg = build_config()
    k = lambda **kw: cache_key(
        cfg,
        **{
            **dict(
                task="hammer",
                tool={},
                mode="variable",
                search_seed=0,
                episodes=5,  # noqa: E731
                episode_steps=180,
                train_seed=0,
                epochs=None,
            ),
            **kw,
        },
    )
    assert k() == k()
    assert k(tool={"mass_kg": 0.35}) == k()  # the default, spelled out, is the same tool
    for change in (
        dict(tool={"mass_kg": 0.5}),
        dict(mode="constant"),
        dict(search_seed=1),
        dict(train_seed=1),
        dict(episodes=4),
        dict(epochs=30),
        dict(task="broom"),
    ):
        assert k(**change) != k(), change
    other = build_config(overrides=["model.hidden=[50,50]"])
    assert cache_key(other, "hammer", {}, "variable", 0, 5, 180, 0, None) != k()


def test_the_task_search_format_keys_the_task_models_only(monkeypatch):
    """A change to what the search during the task records (its rows filled over re-grasps) makes
    the task, plan and plan-blind models anew; the static Variable and Constant models stay."""
    from grasp_stabilizer.lab.experiment import cache as cache_mod

    cfg = build_config()
    k = {m: cache_key(cfg, "broom", {}, m, 0, 5, 180, 0, None) for m in ("variable", "constant", "task", "plan", "plan-blind")}
    monkeypatch.setattr(cache_mod, "TASK_SEARCH_FORMAT", cache_mod.TASK_SEARCH_FORMAT + 1)
    for m, key in k.items():
        again = cache_key(cfg, "broom", {}, m, 0, 5, 180, 0, None)
        assert (again != key) == (m in ("task", "plan", "plan-blind")), m


@pytest.mark.parametrize(("lost_after", "recordings"), [((20, 10**6, 10**6), 3), ((20,) * 6, 6)])
def test_the_search_during_the_task_fills_its_rows_over_re_grasps(monkeypatch, lost_after, recordings):
    """A recording that loses the grip is followed by another until the rows asked for are in, at
    most TASK_SEARCH_MAX_RECORDINGS times as many recordings. The hand here "loses" the tool after a
    set number of readings (the simulated hammer otherwise), so the count does not hang on chaos."""
    from grasp_stabilizer.apps.pipeline import collect_task_search
    from grasp_stabilizer.services.sim_hand import driver
    from grasp_stabilizer.services.sim_hand.scene import tool_params
    from grasp_stabilizer.shared.contracts.config import TASK_SEARCH_MAX_RECORDINGS

    left = iter(lost_after)

    class LosesIt(driver.SimHandDriver):
        def __init__(self, *a, **kw):  # type: ignore[no-untyped-def]
            super().__init__(*a, **kw)
            self.reads, self.lost_after = 0, next(left)

        def read(self):  # type: ignore[no-untyped-def]
            self.reads += 1
            return super().read()

        @property
        def released_at_s(self):  # type: ignore[no-untyped-def]
            return 1.0 if self.reads > self.lost_after else None

    monkeypatch.setattr(driver, "SimHandDriver", LosesIt)
    eps = collect_task_search(build_config(), "hammer", tool_params("hammer"), 2, 40, seed=0)
    rows = [len(e.s) for e in eps]
    assert len(eps) == recordings <= TASK_SEARCH_MAX_RECORDINGS * 2, rows
    assert rows[0] < 40  # the first lost the grip (after the 10 settling readings)
    if recordings == 3:
        assert rows[1:] == [40, 40] and sum(rows) >= 2 * 40


def test_cache_key_follows_the_simulated_physics(tmp_path, monkeypatch):
    """Data recorded on one contact model must not be reused on another: a change of hand.xml
    alone (here: its friction impedance ratio) gives another key, and so does another hand."""
    from grasp_stabilizer.services.sim_hand.hands import flexible

    cfg = build_config()
    before = cache_key(cfg, "hammer", {}, "variable", 0, 5, 180, 0, None)
    other_hand = cache_key(build_config(None, ["sim_hand.hand=myohand"]), "hammer", {}, "variable", 0, 5, 180, 0, None)
    assert other_hand != before
    xml = flexible.HAND_XML.read_text()
    assert 'impratio="100"' in xml
    changed = tmp_path / "hand.xml"
    changed.write_text(xml.replace('impratio="100"', 'impratio="10"'))
    monkeypatch.setattr(flexible, "HAND_XML", changed)
    assert cache_key(cfg, "hammer", {}, "variable", 0, 5, 180, 0, None) != before


def test_trial_row_and_summary():
    rate = 5.0
    le = np.linspace(0.0, 3.0, 16)
    u = np.zeros((16, 4))
    u[1::2] = 0.1  # alternating by 0.1 model units = 1 mm each step
    row = trial_row(7, le, u, {"tool_slide_mm": -2.0, "tool_rot_deg": 3.0, "released_at_s": None}, [1.0, 2.0, 3.0], 3.0, rate)
    assert row["seed"] == 7 and row["error"] is None
    assert row["l_eval_ma_30s"] is None and row["l_eval_ma_60s"] is None  # a 3 s trial has no 30 s figure
    assert row["l_eval_ma_0s"] == pytest.approx(0.0)
    assert row["smoothness"] == pytest.approx(1.0)
    assert row["opt_median_ms"] == 2.0 and row["opt_p99_ms"] == pytest.approx(2.98)
    none = trial_row(8, le, u, {"tool_slide_mm": -4.0, "tool_rot_deg": 1.0, "released_at_s": 2.5}, [], 3.0, rate)
    assert none["opt_median_ms"] is None
    s = summarize({"a": [row, none, failed_row(9, "service optimizer went away")]}, 3.0)["a"]
    assert s["trials"] == 3 and s["failed"] == 1 and s["held_full"] == 1 and s["released_at_s"] == [2.5]
    # the tool's pose over the trials that kept it: the released one's -4 mm is not averaged in; it is counted as a drop
    assert s["tool_slide_mm"] == {"mean": -2.0, "std": 0.0, "n": 1} and s["dropped"] == 1 and not s["holds"]
    json.dumps(s)  # plain JSON


def _fake_results(tmp_path):
    """A results object with the shape run_experiment returns (two conditions, hammer and broom)."""
    rng = np.random.default_rng(0)

    def task(name, seconds):
        conds, series = {}, {}
        for c, lvl in (("none", 8.0), ("stabilizer", 7.0)):
            rows, ser = [], []
            for j in range(3):
                le = np.abs(rng.normal(lvl, 0.5, int(seconds * 5) + 1))
                released = 20.0 + j if (name == "broom" and c == "none") else None
                rows.append(
                    trial_row(
                        j,
                        le,
                        np.zeros((len(le), 4)),
                        {"tool_slide_mm": -lvl, "tool_rot_deg": 1.0, "released_at_s": released},
                        [0.6] if c != "none" else [],
                        seconds,
                        5.0,
                    )
                )
                ser.append({"l_eval_ma": le.tolist(), "tool_slide_mm": np.linspace(0, -lvl, len(le)).tolist()})
            conds[c], series[c] = rows, ser
        return {
            "task": {"name": name, "seconds": seconds, "rate_hz": 5.0},
            "tool": {"mass_kg": 0.35},
            "tool_overrides": {},
            "conditions": conds,
            "summary": summarize(conds, seconds),
            "series": series,
            "models": {},
        }

    curves = {
        m: [{"seed": 0, "train_loss": [0.1, 0.05], "test_loss": [0.1, v], "error": None}]
        for m, v in (("variable", 0.01), ("constant", 0.02))
    }
    return {
        "experiment": "all",
        "command": "grasp-stabilizer experiment all",
        "wall_s": 60.0,
        "restarts": {},
        "machine": {"cpu": "x", "cores": 2, "memory_gib": 1, "platform": "p", "python": "3", "versions": {}, "date": "d"},
        "plan": {"trials": 3, "seed": 0, "search_episodes": 5, "episode_steps": 180},
        "experiments": {"hammer": task("hammer", 60.0), "broom": task("broom", 60.0)},
        "training": {
            "epochs": 2,
            "curves": curves,
            "final_test_loss": {"variable": {"mean": 0.01, "std": 0.0, "n": 1}, "constant": {"mean": 0.02, "std": 0.0, "n": 1}},
        },
    }


def test_report_checks_plots_and_page(tmp_path):
    res = _fake_results(tmp_path)
    got = {c: ok for c, ok, _ in claims.paper_claims(res)}
    assert got["hammer: stabilizer's mean L_eval at 60 s below none's"] is True
    assert got["broom: the stabilizer keeps the broom the full run in more trials than none"] is True
    assert got["training: final test L_origin on Variable Search data at or below Constant's"] is True
    files = plots.write_plots(res, tmp_path / "plots")
    names = {f.name for f in files}
    assert {
        "l_eval_hammer.png",
        "bars_hammer.png",
        "slide_hammer.png",
        "success_broom.png",
        "training.png",
        "l_eval_vs_slide.png",
    } <= names
    assert all(f.stat().st_size > 5000 for f in files)
    page = report.write_results_md(res, tmp_path / "results.md", files, tmp_path / "r.json").read_text()
    assert "| `stabilizer` |" in page and "plots/l_eval_hammer.png" in page and "Release times" in page
    assert "| hammer: stabilizer's mean L_eval at 60 s below none's | yes |" in page
    # the page says which experiment made it, and names a discussion only where one was included
    assert "_Generated by `grasp-stabilizer experiment all`; do not edit by hand._" in page
    (tmp_path / "results-notes.md").write_text("## Discussion\n\nhand-written")
    res["experiment"] = "hammer"
    page = report.write_results_md(res, tmp_path / "results.md", files, tmp_path / "r.json").read_text()
    assert "_Generated by `grasp-stabilizer experiment hammer`" in page and "`results-notes.md` beside this page" in page
    assert "hand-written" in page


def test_spearman():
    assert tables.spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert tables.spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    assert tables.spearman([1, 2], [1, 2]) is None


def _row(seed, slide, turn, phase, tension, released=None):
    r = failed_row(seed, "")
    r.update(
        error=None,
        tool_slide_mm=slide,
        tool_slide_abs_mm=abs(slide),
        tool_rot_deg=turn,
        released_at_s=released,
        l_eval_phase=phase,
        mean_tension_n=tension,
        l_eval_ma_60s=phase,
        slide_p95_mm=abs(slide),
        turn_p95_deg=turn,
        task_tension_n=tension,
    )
    return r


def test_goals_summary_table_and_long_run_have_known_answers():
    """The adaptive goals, the at-a-glance table's bold and the long run's windows, on made-up rows."""

    def run(name, rows_of):
        conds = {c: [_row(j, *v) for j in range(2)] for c, v in rows_of.items()}
        return {"task": {"name": name, "seconds": 60.0, "rate_hz": 5.0}, "summary": summarize(conds, 60.0), "conditions": conds}

    hammer = run(
        "hammer",
        {
            "none": (-10, 50, 8.0, 170),
            "stabilizer": (-6, 40, 7.0, 180),
            "firm": (-0.5, 1, 0.3, 240),
            "adaptive": (-5, 30, 5.0, 200),
            "reactive": (-4, 45, 9.0, 190),
            "mppi": (-7, 42, 6.0, 185),
        },
    )
    broom = run("broom", {"none": (-80, 15, 11.0, 150, 20.0), "adaptive": (-70, 14, 10.0, 160)})
    lr = {
        "seconds": 180.0,
        "rate_hz": 5.0,
        "conditions": {
            "adaptive": {
                "swaps": 9,
                "tool_slide_mm": -3.0,
                "l_eval_ma": [5.0] * 300 + [4.0] * 600,
                "pred_error_T": [[t / 5, 0.2 if t < 300 else 0.1] for t in range(900)],
            },
            "adaptive-frozen": {
                "swaps": 0,
                "tool_slide_mm": -4.0,
                "l_eval_ma": [5.0] * 900,
                "pred_error_T": [[t / 5, 0.2] for t in range(900)],
            },
        },
    }
    res = {"experiments": {"hammer": hammer, "broom": broom}, "long_run": lr}
    got = {g: (ok, figs) for g, ok, figs in claims.adaptive_goals(res)}
    assert got["hammer: adaptive has the lowest mean L_eval at phase"][0] is False  # firm's 0.3 is lower
    assert "firm 0.30" in got["hammer: adaptive has the lowest mean L_eval at phase"][1]
    assert (
        got["hammer: adaptive's mean p95 |slide| at most none's, stabilizer's, reactive's, mppi's"][0] is False
    )  # reactive 4 < 5
    assert got["hammer: adaptive's mean p95 |turn| at most none's, stabilizer's, reactive's, mppi's"][0] is True
    assert got["hammer: adaptive's mean tension below firm's"][0] is True
    assert got["broom: adaptive keeps the tool in every trial"] == (True, "2/2")
    assert got["broom: adaptive has the lowest mean L_eval at phase"][0] is True
    f = figures.long_run_figures(lr)
    assert f["adaptive"]["pred_error_first_60s"] == pytest.approx(0.2) and f["adaptive"]["pred_error_last_60s"] == pytest.approx(
        0.1
    )
    assert f["adaptive"]["l_eval_60_120s"] == pytest.approx(4.0) and f["adaptive"]["l_eval_last_60s"] == pytest.approx(4.0)
    long_goals = {g: ok for g, ok, _ in claims.adaptive_goals(res) if g.startswith("long")}
    assert all(long_goals.values()) and len(long_goals) == 2
    table = tables.summary_table(res)
    firm = next(line for line in table if line.startswith("| `firm`"))
    assert "**0.30**" in firm and "**0.5**" in firm  # the lowest L_eval at phase and slide of the hammer columns
    # the least effort among the conditions that hold (firm alone): none's 170 N slides the hammer 10 mm
    assert "**240**" in firm and "**170**" not in next(line for line in table if line.startswith("| `none`"))
    assert "**2/2**" in next(line for line in table if line.startswith("| `adaptive`"))  # kept the broom


def test_a_fault_of_the_harness_in_one_lane_stops_the_lanes_and_is_raised():
    """A trial's failure is its row; an exception of the harness itself in a lane thread must not
    be lost (the run would end on a KeyError for the missing row): the lanes stop, it is raised."""
    from types import SimpleNamespace

    from grasp_stabilizer.lab.experiment.run import Harness

    class HarnessFault(Exception):
        pass

    calls: list[tuple[str, int, str]] = []

    def trial(run, cond, seed, models, client=None, settings=None):  # type: ignore[no-untyped-def]
        calls.append((cond, seed, client))
        if (cond, seed) == ("b", 50_001):  # an evaluation seed: experiments run on those
            raise HarnessFault("a fault of the harness")
        return failed_row(seed, "a trial that failed: a row"), {}

    h = Harness(launch=None, client="hand0", cfg=build_config(), cache=None, log=lambda *_: None, lanes=["hand0", "hand1"])
    h.trial = trial  # type: ignore[method-assign]
    with pytest.raises(HarnessFault):
        h.run_trials(
            SimpleNamespace(trials=5, seed=0, seed_range="evaluation"),
            SimpleNamespace(name="t", seconds=1.0),
            ("a", "b"),
            {},
            {},
            {},
        )
    assert len(calls) < 10 and {c for _, _, c in calls} <= {"hand0", "hand1"}  # the lanes took no more trials


def test_a_lane_offered_mid_deal_takes_trials_from_the_same_queue_and_the_rows_stay_in_trial_order():
    """The first lane, done making a tool's models, joins the trials that are running: it takes
    jobs from the same queue (none twice, none lost), no lane ever runs two trials at once, and
    the rows are in trial order whoever ran them."""
    import time
    from types import SimpleNamespace

    from grasp_stabilizer.lab.experiment.run import Harness

    joined = threading.Event()
    calls: list[tuple[str, int, str]] = []
    busy: dict[str, int] = {}
    overlaps: list[str] = []
    lock = threading.Lock()

    def trial(run, cond, seed, models, client=None, settings=None):  # type: ignore[no-untyped-def]
        with lock:
            calls.append((cond, seed, client))
            busy[client] = busy.get(client, 0) + 1
            if busy[client] > 1:
                overlaps.append(client)  # one client driven by two threads: its trials would mix
            first = len(calls) == 1
        if first:
            h.offer_lane("hand0")  # the model maker is done: its lane comes free
        if client == "hand0":
            joined.set()
        else:
            joined.wait(5.0)  # hand1 leaves work for hand0 until it has joined
        time.sleep(0.02)  # long enough for two threads on one lane to overlap
        with lock:
            busy[client] -= 1
        return failed_row(seed, f"ran on {client}"), {}

    h = Harness(launch=None, client="hand0", cfg=build_config(), cache=None, log=lambda *_: None, lanes=["hand0", "hand1"])
    h.trial = trial  # type: ignore[method-assign]
    conditions: dict = {}
    plan = SimpleNamespace(trials=6, seed=0, seed_range="evaluation")
    run = SimpleNamespace(name="t", seconds=1.0)
    h.run_trials(plan, run, ("a", "b"), {}, conditions, {}, lanes=["hand1"])  # the first lane is away, making models
    assert joined.is_set() and {c for _, _, c in calls} == {"hand0", "hand1"} and not overlaps
    assert len({(c, s) for c, s, _ in calls}) == len(calls) == 12  # every job once
    assert [r["seed"] for r in conditions["a"]] == [s for c, s, _ in sorted(calls, key=lambda x: x[1]) if c == "a"]
    # an offer of a lane the deal already has is not taken: never two threads on one client
    h.offer_lane("hand1")
    calls.clear()
    h.run_trials(SimpleNamespace(trials=4, seed=0, seed_range="evaluation"), run, ("a",), {}, {}, {})
    assert len(calls) == 4 and not overlaps


def test_the_yardstick_changes_mark_what_moved_against_a_condition():
    old = {
        "experiments": {
            "hammer": {
                "summary": {"a": {"holds": True}, "b": {"holds": False}, "firm:3": {"holds": True}},
                "frontier": {"t_min_n": 226.0, "t_min_level_mm": 3.0, "tension_ratio": {"a": 0.90, "b": 0.80}},
            }
        }
    }
    new = {
        "experiments": {
            "hammer": {
                "summary": {"a": {"verdict": "not shown"}, "b": {"verdict": "slides"}, "firm:3": {"verdict": "holds"}},
                "frontier": {
                    "t_min_n": 221.5,
                    "t_min_sampled_n": 226.0,
                    "t_min_level_mm": 3.0,
                    "tension_ratio": {"a": 0.95, "b": 0.78},
                    "tension_ratio_ci": {"a": (0.93, 0.97), "b": None},
                },
            }
        }
    }
    rows = tables.yardstick_changes(old, new)
    a = next(r for r in rows if "`a`" in r)
    b = next(r for r in rows if "`b`" in r)
    assert a.endswith("| holding, ratio |") and "0.95 [0.93, 0.97]" in a and "221.5, 226.0 N (3 mm)" in a
    assert b.endswith("| - |")  # it did not hold before either, and its ratio fell
    assert not any("`firm:3`" in r for r in rows)  # the curve's own levels are not conditions


def test_services_are_restarted_on_one_long_lived_thread_whichever_lane_found_them_dead():
    """A service stops with the thread that started it (launch sets PR_SET_PDEATHSIG, which
    Linux fires when the spawning thread ends): a lane's thread ends with its deal, so a restart
    must never run on it. Every restart runs on the harness's one spawner thread."""
    from grasp_stabilizer.lab.experiment.run import Harness

    class Launch:
        def __init__(self):
            self.deaths, self.threads = 2, []

        def dead(self):
            return ["optimizer"] if self.deaths else []

        def revive(self):
            self.deaths -= 1
            self.threads.append(threading.current_thread())

    class Lane:
        cfg = build_config()

        def wait_gone(self, names, timeout_s):
            pass

        def wait_up(self, names, timeout_s):
            pass

    launch = Launch()
    h = Harness(launch=launch, client=Lane(), cfg=build_config(), cache=None, log=lambda *_: None)
    for _ in range(2):  # two lanes' threads, each finding a death and ending
        t = threading.Thread(target=h.revive)
        t.start()
        t.join()
    a, b = launch.threads
    assert a is b and a is not threading.main_thread() and a.is_alive()  # the same thread, still there


@pytest.mark.parametrize("mode", ["variable", "plan-blind"])
def test_models_cached_looks_up_exactly_the_keys_model_would_take_from_the_cache(mode):
    from types import SimpleNamespace

    from grasp_stabilizer.lab.experiment.plan import Plan, TaskRun
    from grasp_stabilizer.lab.experiment.run import Harness

    class Cache:  # every key a hit; records what is asked
        def __init__(self, hits=True):
            self.asked, self.hits = [], hits

        def get(self, k):
            self.asked.append(k)
            return {"model_version": f"m-{k[:6]}", "datasets": ["d"]} if self.hits else None

        def put(self, k, v):
            raise AssertionError("nothing is made from a full cache")

    class Client:  # a model/get that finds every version; anything that would make a model fails
        bus = SimpleNamespace(query=lambda key, req, timeout_s=0: SimpleNamespace(ok=True))

        def __getattr__(self, name):
            raise AssertionError(f"model() made a model ({name}) although the cache has it")

    plan = Plan(experiment="all", runs=(), training=False, trials=1, seed=0, conditions=("none",))
    run = TaskRun(
        "hammer-bouts", "hammer", {"bout_work_s": 10.0, "bout_rest_s": 10.0}, 60.0
    )  # a motion field: left out of the key
    via_model, via_lookup = Cache(), Cache()
    Harness(launch=None, client=Client(), cfg=build_config(), cache=via_model, log=lambda *_: None).model(plan, run, mode, 3)
    h = Harness(launch=None, client=Client(), cfg=build_config(), cache=via_lookup, log=lambda *_: None)
    assert h.models_cached(plan, run, [mode], 3)
    assert set(via_lookup.asked) == set(via_model.asked) and len(set(via_model.asked)) == (2 if mode == "plan-blind" else 1)
    # an empty cache, or --fresh before this run made them: not cached
    assert not Harness(launch=None, client=Client(), cfg=build_config(), cache=Cache(hits=False)).models_cached(
        plan, run, [mode], 3
    )
    assert not Harness(launch=None, client=Client(), cfg=build_config(), cache=Cache(), fresh=True).models_cached(
        plan, run, [mode], 3
    )

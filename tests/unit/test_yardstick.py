"""The yardstick's measures against known answers (docs/method.md, "The yardstick")."""

from __future__ import annotations

import numpy as np
import pytest

from grasp_stabilizer.lab import seeds
from grasp_stabilizer.lab.yardstick import (
    bootstrap_mean_ci,
    excursion,
    forecast_hits,
    interpolated_t_min,
    stroke_coupling,
    strokes_of,
    verdict,
    wilson_ci,
)

BOUNDS = {"slide_p95_mm": 1.0, "turn_p95_deg": 15.0}


def _pt(level, tension, slide, turn, kept=5, trials=5):
    return {
        "level_mm": level,
        "mean_tension_n": tension,
        "slide_p95_mm": slide,
        "turn_p95_deg": turn,
        "kept": kept,
        "trials": trials,
    }


# --- excursion ---------------------------------------------------------------------------------------
def test_excursion_takes_the_p95_and_max_over_the_task_not_the_end_pose():
    x = np.concatenate([np.zeros(50), np.linspace(0, 30, 25), np.linspace(30, 0, 25)])  # swings 30 and comes back
    e = excursion(-x, 0.2, bound=15.0)
    assert e["end"] == 0.0 and e["max"] == 30.0
    assert e["p95"] == pytest.approx(np.quantile(x, 0.95))
    assert e["p95"] > 25.0  # the end pose says "held"; the p95 does not
    assert e["outside_s"] == pytest.approx(np.count_nonzero(x > 15.0) * 0.2)


def test_excursion_known_quantile_and_skip():
    e = excursion(np.arange(100.0), 0.1, bound=89.5)
    assert e["p95"] == pytest.approx(94.05) and e["max"] == 99.0 and e["outside_s"] == pytest.approx(1.0)
    assert excursion(np.arange(100.0), 0.1, skip_s=5.0)["p95"] == pytest.approx(np.quantile(np.arange(50.0, 100.0), 0.95))
    assert excursion([], 0.1) == {"p95": None, "max": None, "end": None, "outside_s": None}


# --- T_min -------------------------------------------------------------------------------------------
def test_t_min_interpolates_between_the_levels_that_bracket_the_crossing():
    pts = [_pt(1.5, 190.0, 3.0, 25.0), _pt(2.0, 200.0, 1.5, 12.0), _pt(2.5, 210.0, 0.5, 10.0)]
    t = interpolated_t_min(pts, BOUNDS)
    assert t["t_min_sampled_n"] == 210.0 and t["t_min_level_mm"] == 2.5 and t["t_min_below_level_mm"] == 2.0
    assert t["t_min_n"] == pytest.approx(205.0)  # slide 1.5 -> 0.5 crosses 1.0 half-way


def test_t_min_every_figure_must_be_met_the_latest_crossing_counts():
    # slide crosses at 0.5 of the way, turn at 0.8: both met only from 0.8
    pts = [_pt(2.0, 200.0, 1.5, 23.0), _pt(2.5, 210.0, 0.5, 13.0)]
    assert interpolated_t_min(pts, BOUNDS)["t_min_n"] == pytest.approx(208.0)


def test_t_min_sampled_where_no_line_can_be_followed():
    assert (
        interpolated_t_min([_pt(0.0, 170.0, 0.2, 3.0), _pt(0.5, 180.0, 0.1, 2.0)], BOUNDS)["t_min_n"] == 170.0
    )  # lightest holds
    dropped = [_pt(2.0, 200.0, 0.3, 3.0, kept=4), _pt(2.5, 210.0, 0.5, 10.0)]
    t = interpolated_t_min(dropped, BOUNDS)
    assert t["t_min_n"] == 210.0 and t["t_min_below_level_mm"] == 2.0  # a drop gives no figure to interpolate
    assert interpolated_t_min([_pt(2.0, 200.0, 1.5, 3.0)], BOUNDS)["t_min_n"] is None  # none holds


# --- coupling ----------------------------------------------------------------------------------------
DT, STROKE = 0.02, 1.0
TT = np.arange(0, 60, DT)


def _load(t):
    return 10.0 + 5.0 * np.sin(2 * np.pi * t / STROKE) + 2.0 * np.sin(4 * np.pi * t / STROKE + 0.7)


def test_coupling_known_lag_lead_and_gain():
    lagged = stroke_coupling(200.0 + 2.0 * _load(TT - 0.2), _load(TT), DT, STROKE)
    assert (
        lagged["coupled"] and lagged["lead_s"] == pytest.approx(-0.2, abs=DT) and lagged["gain"] == pytest.approx(2.0, rel=0.05)
    )
    assert lagged["corr"] > 0.95
    leading = stroke_coupling(150.0 + 0.5 * _load(TT + 0.14), _load(TT), DT, STROKE)
    assert (
        leading["coupled"]
        and leading["lead_s"] == pytest.approx(0.14, abs=DT)
        and leading["gain"] == pytest.approx(0.5, rel=0.05)
    )


def test_coupling_a_constant_squeeze_or_noise_is_no_coupling():
    rng = np.random.default_rng(3)
    const = stroke_coupling(np.full(TT.size, 226.0) + rng.normal(0, 0.05, TT.size), _load(TT), DT, STROKE)
    assert not const["coupled"] and const["lead_s"] is None and "does not move" in const["why"]
    noise = stroke_coupling(200.0 + rng.normal(0, 3.0, TT.size), _load(TT), DT, STROKE)
    assert not noise["coupled"] and noise["lead_s"] is None and "not the load" in noise["why"]
    # a squeeze that only drifts slowly (a level change over the trial) is not coupling either
    drift = stroke_coupling(200.0 + 0.5 * TT, _load(TT), DT, STROKE)
    assert not drift["coupled"]


# --- intervals ---------------------------------------------------------------------------------------
def test_wilson_known_values():
    lo, hi = wilson_ci(10, 10)
    assert lo == pytest.approx(0.7225, abs=1e-3) and hi == 1.0
    lo, hi = wilson_ci(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-3) and hi == pytest.approx(0.7634, abs=1e-3)
    assert wilson_ci(0, 0) is None


def test_bootstrap_interval_covers_and_shrinks():
    assert bootstrap_mean_ci([3.0, 3.0, 3.0]) == (3.0, 3.0)
    assert bootstrap_mean_ci([1.0]) is None
    rng = np.random.default_rng(0)
    v = rng.normal(10.0, 2.0, 40)
    lo, hi = bootstrap_mean_ci(v)
    assert lo < v.mean() < hi and 2 * 1.96 * 2 / np.sqrt(40) * 0.7 < hi - lo < 2 * 1.96 * 2 / np.sqrt(40) * 1.3
    assert bootstrap_mean_ci(v) == (lo, hi)  # seeded


def test_verdict_only_where_the_interval_is_on_one_side():
    assert verdict((0.2, 0.9), 1.0) == "below" and verdict((1.1, 2.0), 1.0) == "above"
    assert verdict((0.8, 1.2), 1.0) == "not shown" and verdict(None, 1.0) == "not shown"


# --- seeds -------------------------------------------------------------------------------------------
def test_seed_ranges_are_disjoint_and_a_study_refuses_an_evaluation_seed():
    names = list(seeds.RANGES)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            assert not set(seeds.RANGES[a]) & set(seeds.RANGES[b])
    assert seeds.tuning_seeds(2) == [10_000, 10_001]
    with pytest.raises(seeds.SeedRangeError, match="evaluation seed"):
        seeds.tuning_seeds(2, first=seeds.EVALUATION.start)
    with pytest.raises(seeds.SeedRangeError, match="tuning seeds only"):
        seeds.tuning_seeds(3, first=seeds.TUNING.stop - 1)
    assert seeds.evaluation_seeds(3, seed=1) == [50_100, 50_101, 50_102]
    with pytest.raises(seeds.SeedRangeError):
        seeds.evaluation_seeds(101)


@pytest.mark.parametrize("study", ["anticipation_study", "grip_timing", "reflex_rate"])
def test_a_study_script_refuses_an_evaluation_seed(study):
    """Every script that chooses a setting takes tuning seeds only: it stops at once, naming the ranges."""
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, "-m", f"grasp_stabilizer.lab.studies.{study}", "--first-seed", str(seeds.EVALUATION.start + 3)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "is an evaluation seed" in r.stderr and "tuning seeds only" in r.stderr, r.stderr[-2000:]


def test_the_model_study_refuses_recordings_on_evaluation_seeds():
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, "-m", "grasp_stabilizer.lab.studies.model_choices", "--seed", "5"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "reach the evaluation seeds" in r.stderr, r.stderr[-2000:]


def test_a_condition_holds_slides_or_is_not_shown_by_its_intervals():
    from grasp_stabilizer.lab.experiment.figures import summarize
    from grasp_stabilizer.shared.model.evaluation import HoldingRule

    def rows(slides, turn=3.0, released=None):
        return [
            {"error": None, "released_at_s": released if j == 0 else None, "slide_p95_mm": s, "turn_p95_deg": turn, "seed": j}
            for j, s in enumerate(slides)
        ]

    s = summarize(
        {
            "tight": rows([0.2, 0.3, 0.25, 0.35, 0.3]),
            "loose": rows([2.0, 2.5, 3.0, 2.2, 2.8]),
            "across": rows([0.2, 1.9, 0.4, 1.6, 0.3]),  # mean 0.88, interval across 1 mm
            "turning": rows([0.2, 0.3, 0.2, 0.3, 0.2], turn=40.0),
            "dropper": rows([0.2, 0.3, 0.2, 0.3, 0.2], released=12.0),
            "one": rows([0.2]),  # no interval from one trial
        },
        60.0,
        HoldingRule(),
    )
    assert [s[c]["verdict"] for c in ("tight", "loose", "across", "turning", "dropper", "one")] == [
        "holds",
        "slides",
        "not shown",
        "turns",
        "drops",
        "not shown",
    ]
    assert s["tight"]["holds"] and not s["across"]["holds"]
    lo, hi = s["dropper"]["ci"]["kept"]
    assert lo == pytest.approx(0.376, abs=2e-3) and hi == pytest.approx(0.964, abs=2e-3)  # Wilson, 4 of 5


def test_coupling_in_anti_phase_is_no_coupling_and_ties_go_to_the_smallest_lead():
    anti = stroke_coupling(200.0 - 2.0 * _load(TT), _load(TT), DT, STROKE)
    assert not anti["coupled"]  # a quarter stroke each way never reaches the half-stroke shift
    same = stroke_coupling(200.0 + 2.0 * _load(TT), _load(TT), DT, STROKE)
    assert same["coupled"] and same["lead_s"] == 0.0


def test_the_commanded_coupling_a_constant_squeeze_cannot_pass():
    from grasp_stabilizer.lab.yardstick import commanded_coupling

    period, per = 0.2, 16  # the control period and the load samples in it (12.5 ms)
    load = _load(np.arange(0, 60, period / per))
    steps = 60 * 5 + 1
    const = np.full((steps, 4), -0.3)  # 3 mm throughout: its tendons' passive tension may move, the command does not
    assert not commanded_coupling(const, load, period / per, period, STROKE)["coupled"]
    # a squeeze that follows the period's mean load, rising 0.1 mm per N: coupled, no lead, gain 0.1
    per_period = load[: per * (steps - 1)].reshape(steps - 1, per).mean(axis=1)
    u = np.zeros((steps, 4))
    u[:-1] = -0.01 * per_period[:, None]  # -0.01 model units = 0.1 mm tighter per N
    c = commanded_coupling(u, load, period / per, period, STROKE)
    assert c["coupled"] and c["lead_s"] == 0.0 and c["gain"] == pytest.approx(0.1, rel=1e-6)
    assert commanded_coupling(u, [], 0.0, period, STROKE) is None  # no load samples: nothing to say


def test_t_min_a_missing_figure_below_gives_the_sampled_level():
    pts = [_pt(2.0, 200.0, None, 20.0), _pt(2.5, 210.0, 0.5, 10.0)]
    assert interpolated_t_min(pts, BOUNDS)["t_min_n"] == 210.0


def test_the_bootstrap_interval_is_as_wide_as_students_for_few_trials():
    v = [0.2, 0.9, 0.4, 0.7, 0.3]
    lo, hi = bootstrap_mean_ci(v)
    s = np.std(v, ddof=1)
    half_t = 2.776 * s / np.sqrt(5)
    assert hi - lo == pytest.approx(2 * half_t, rel=0.2)  # the plain percentile interval is ~35 % narrower


def test_experiment_runs_on_tuning_seeds_only_when_asked_and_never_for_a_page():
    from grasp_stabilizer.lab.experiment import ExperimentError, make_plan

    assert make_plan("hammer", trials=2, tuning=True).seed_range == "tuning"
    assert make_plan("hammer", trials=2).seed_range == "evaluation"
    with pytest.raises(ExperimentError, match="makes a page"):
        make_plan("all", tuning=True)
    with pytest.raises(ExperimentError, match="--seed must be at most 9"):
        make_plan("hammer", seed=10)


def test_strokes_split_where_the_phase_wraps_and_skip_the_pauses():
    ph = [0.0, 2.0, 4.0, 6.0, 0.5, 3.0, None, None, 1.0, 5.0, 0.2]
    assert strokes_of(ph) == [[0, 1, 2, 3], [4, 5], [8, 9], [10]]
    assert strokes_of([None, None]) == []
    # in bouts the phase runs on at rest: a cycle planned at amplitude 0 is no stroke (NaN: no plan, kept)
    amp = [0.1, 0.1, 0.1, 0.1, 0.0, 0.0, 0.0, 0.0, np.nan, 0.0, 0.1]
    assert strokes_of(ph, amp) == [[0, 1, 2, 3], [8, 9], [10]]


def test_forecast_hits_judge_each_strokes_forecast_on_its_own_horizon():
    ph = [0.0, 3.0, 6.0] * 5  # five strokes of three steps, starting at 0, 3, 6, 9, 12
    # the tool slips 2 mm between steps 7 and 8, then stays: only horizons that span 7 -> 8 move
    slide = [0.0] * 8 + [2.0] * 7
    turn = [0.0] * 15
    holds = [True, None, None, False, None, None, True, None, None, True, None, None, True, None, None]
    got = forecast_hits(holds, ph, slide, turn, 2, 1.0, 15.0)
    # stroke at 0 (horizon 1-2): said holds, held; at 3 (4-5): warned, held (a false alarm); at 6
    # (7-8): said holds, slipped (a miss); at 9 (10-11): said holds, held; at 12: its horizon
    # (13-14) is inside the series: said holds, held
    assert got == {
        "strokes": 5,
        "hit_rate": pytest.approx(3 / 5),
        "said_holds": pytest.approx(4 / 5),
        "held": pytest.approx(4 / 5),
        "missed": 1,
        "false_alarms": 1,
        "per_stroke": None,
    }
    # with the classifier's p_slip: each judged stroke's, beside whether it held
    p = [0.1, None, None, 0.7, None, None, 0.2, None, None, 0.3, None, None, None, None, None]
    got = forecast_hits(holds, ph, slide, turn, 2, 1.0, 15.0, p_slip=p)
    assert got["per_stroke"] == [[0.1, True], [0.7, True], [0.2, False], [0.3, True], [None, True]]
    # a release within a horizon, or before it, is a grip that did not hold, whatever the bounds
    # (the broom's rule has none): released at step 5, only the stroke at 0 (horizon 1-2) held; the
    # one at 3 warned (right), those at 6, 9 and 12 said it holds (three misses)
    got = forecast_hits(holds, ph, [0.0] * 15, turn, 2, None, None, released_index=5)
    assert got["held"] == pytest.approx(1 / 5) and got["missed"] == 3 and got["hit_rate"] == pytest.approx(2 / 5)
    # a horizon past the series' end is not judged; no forecast at all: None
    assert forecast_hits(holds, ph, slide, turn, 3, 1.0, 15.0)["strokes"] == 4
    assert forecast_hits([None] * 15, ph, slide, turn, 2, 1.0, 15.0) is None


def test_slip_onsets_need_a_quiet_spell_before_each():
    from grasp_stabilizer.lab.yardstick import SLIP_QUIET_S, slip_onsets

    t = np.arange(0, 2.0, 0.0125)
    slide = np.zeros_like(t)
    slide[t >= 0.5] += (t[t >= 0.5] - 0.5) * 50.0  # 50 mm/s from 0.5 s ...
    slide[t >= 0.6] = slide[t >= 0.6][0]  # ... for 0.1 s, then still
    slide[t >= 0.7] += (t[t >= 0.7] - 0.7) * 50.0  # again 0.1 s later: the same slip (within the quiet spell)
    slide[t >= 0.75] = slide[t >= 0.75][0]
    slide[t >= 1.5] += (t[t >= 1.5] - 1.5) * 50.0  # a new one after SLIP_QUIET_S of stillness
    assert 1.5 - 0.75 > SLIP_QUIET_S
    on = slip_onsets(t, slide, np.zeros_like(t))
    assert [round(float(t[i]), 4) for i in on] == [0.5125, 1.5125]


def test_the_reflex_latency_runs_from_the_slips_onset_on_the_wall_clock_to_the_first_squeeze():
    from types import SimpleNamespace as NS

    from grasp_stabilizer.lab.yardstick import ANSWER_WINDOW_S, reflex_latency

    # readings every 20 ms (50 Hz), each with its pose samples every 12.5 ms of the hand's clock;
    # reading r goes out at wall time 1000 + r x 0.020 (its instant on the hand's clock: r x 0.020)
    samples = np.arange(0.0125, 2.0, 0.0125)
    slide = np.where(samples >= 1.0, (samples - 1.0) * 100.0, 0.0)  # a slip from 1.0 s
    truths = []
    for r in range(1, 101):
        t_r = r * 0.020
        mine = (samples > t_r - 0.020) & (samples <= t_r)
        truths.append(
            NS(
                step=r,
                sample_t_s=samples[mine].tolist(),
                slide_samples_mm=slide[mine].tolist(),
                rot_samples_deg=[0.0] * int(mine.sum()),
                hand_time_s=t_r,
                sent_s=1000.0 + t_r,
            )
        )
    onset_wall = 1000.0 + samples[samples > 1.0][0]  # the first sample that shows the speed
    rec = [NS(at_s=onset_wall + 0.030, reading=51), NS(at_s=onset_wall + 0.060, reading=52)]
    out = reflex_latency(truths, rec)
    assert out["slips"] == 1 and out["answered"] == 1
    assert out["latency_ms"]["median"] == pytest.approx(30.0, abs=1e-6)
    # the loop's share: from reading 51 (1000 + 1.02 s) and 52 going out to each squeeze
    want = sorted([(onset_wall + 0.030 - 1001.02) * 1e3, (onset_wall + 0.060 - 1001.04) * 1e3])
    assert [out["loop_ms"]["median"]] == pytest.approx([float(np.median(want))])
    late = reflex_latency(truths, [NS(at_s=onset_wall + ANSWER_WINDOW_S + 0.1, reading=None)])
    assert late["slips"] == 1 and late["answered"] == 0 and late["latency_ms"] is None
    assert reflex_latency([], rec) is None

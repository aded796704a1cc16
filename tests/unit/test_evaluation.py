"""The measures of a trial on scripted trajectories with known answers."""

import numpy as np
import pytest

from grasp_stabilizer.shared.model.evaluation import (
    EVAL_MARKS_S,
    l_eval_marks,
    l_eval_phase,
    mark_key,
    marks_within,
    tension_figures_n,
    trial_steps,
)


def test_marks_names_and_lengths():
    assert [mark_key(m) for m in EVAL_MARKS_S] == ["l_eval_ma_0s", "l_eval_ma_30s", "l_eval_ma_60s"]
    assert trial_steps(60.0, 5.0) == 301 and trial_steps(3.0, 50.0) == 151
    assert marks_within(30.0) == (0.0, 30.0)
    le = np.ones(trial_steps(30.0, 5.0))
    assert l_eval_marks(le, 30.0, 5.0) == {"l_eval_ma_0s": 1.0, "l_eval_ma_30s": 1.0, "l_eval_ma_60s": None}


def test_l_eval_phase_takes_one_reading_per_cycle_at_the_mark_over_the_last_30_s():
    rate = 5.0
    k = np.arange(301)
    phase = [None] * 10 + list(2 * np.pi * ((k[10:] - 10) / 5 % 1))  # the task starts at step 10; 1 s cycles
    le = k.astype(float)  # L_eval = the step index: the answer is the mean of the steps picked
    # last 30 s = steps 151..300; cycles start at steps 10, 15, ...: complete ones from 155 to 295 (the last runs off the end)
    assert l_eval_phase(le, phase, 0.0, rate) == pytest.approx(np.mean(np.arange(155, 300, 5)))
    # the mark half-way through the cycle picks the reading 2 or 3 steps in (phase 0.8 pi or 1.2 pi: equally near, first wins)
    assert l_eval_phase(le, phase, np.pi, rate) == pytest.approx(np.mean(np.arange(157, 300, 5)))
    # within-stroke loading does not move it: a spike between the marks changes nothing
    spiky = le + np.where((k - 10) % 5 == 2, 100.0, 0.0)
    assert l_eval_phase(spiky, phase, 0.0, rate) == l_eval_phase(le, phase, 0.0, rate)
    assert l_eval_phase(le[:20], phase[:20], 0.0, rate) is None  # one cycle begun, none complete
    assert l_eval_phase(le, [None] * len(le), 0.0, rate) is None  # no task motion: no cycle


def test_tension_figures():
    assert tension_figures_n([10.0, 30.0, 20.0]) == (20.0, 30.0)
    assert tension_figures_n([]) == (None, None)

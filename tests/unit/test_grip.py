"""The grip forecast's classifier (shared/model/grip.py): its labels, its fit, the recordings'
ground truth it comes from, and the trainer's fit of it on a model's own predictions."""

from __future__ import annotations

import json

import numpy as np
import pytest

from grasp_stabilizer.services.sim_hand import hands
from grasp_stabilizer.services.trainer.core import fit_grip_classifier
from grasp_stabilizer.shared.contracts import units
from grasp_stabilizer.shared.contracts.config import load_config
from grasp_stabilizer.shared.contracts.holding import NAMES, HoldingLayout
from grasp_stabilizer.shared.model import dataset as ds
from grasp_stabilizer.shared.model import grip


def test_a_window_held_when_the_tool_moved_less_than_the_bounds_over_the_horizon():
    slide = np.array([0.0, 0.2, 0.4, 0.6, 2.0, 2.1, 2.2, np.nan, 2.3])
    turn = np.zeros_like(slide)
    turn[3] = 20.0  # a turn that comes back is still a turn
    got = grip.held_labels(np.column_stack([slide, turn]), 2, slide_mm=1.0, turn_deg=15.0)
    # t=0: 0.2, 0.4 ok; t=1: turn 20 at 3; t=2: turn, then 2.0-0.4 > 1; t=3: 1.4 > 1; t=4: 0.1, 0.2;
    # t=5: a step without truth; t=6: likewise
    assert got[:5].tolist() == [1.0, 0.0, 0.0, 0.0, 1.0]
    assert np.isnan(got[5]) and np.isnan(got[6]) and len(got) == 7


def test_the_past_change_is_the_largest_over_the_last_horizon():
    q = np.array([[0.0], [1.0], [3.0], [2.0], [2.0], [2.0]])
    assert grip.past_change(q, 2)[:, 0].tolist() == [0.0, 1.0, 3.0, 1.0, 1.0, 0.0]
    qp = np.zeros((1, 3, 1))
    qp[0, 1, 0] = -4.0
    f = grip.features(qp, [[1.0]], [0.5], [[2.0]])
    assert f.tolist() == [[5.0, 0.5, 2.0]]  # predicted change, from the grasp, past change


def test_the_classifier_learns_a_rule_it_can_see_and_scores_itself_on_the_test_split():
    rng = np.random.default_rng(0)
    nf = len(grip.FEATURES)
    X = rng.normal(size=(1200, nf))
    held = (X[:, 1] + 0.5 * X[:, 6] < 0.3).astype(float)  # some features say it, the rest is noise
    clf = grip.fit_classifier(X[:800], held[:800], X[800:], held[800:], 10, 1.0, 15.0)
    assert clf is not None and clf.train_windows == 800 and clf.test_windows == 400
    assert clf.test_accuracy > 0.9 and clf.test_held == pytest.approx(held[800:].mean())
    p = clf.p_slip(X[800:])
    assert np.all((p >= 0) & (p <= 1)) and np.mean((p < 0.5) == (held[800:] == 1)) == clf.test_accuracy
    # nothing to tell apart: no classifier
    assert grip.fit_classifier(X[:800], np.ones(800), X[800:], held[800:], 10, 1.0, 15.0) is None


def test_a_recording_carries_its_ground_truth_and_reads_it_back(tmp_path):
    w = ds.DatasetWriter(tmp_path, "g1", {"truth_fields": list(ds.TRUTH_FIELDS)}, group_steps=4)
    for k in range(6):
        w.add(k, 0.2 * k, [0.1] * 3, [0.2] * 4, [0.0] * 2, truth=None if k == 2 else [0.1 * k, 1.0])
    w.close()
    (ep,) = ds.load_episodes(tmp_path, "g1")
    assert ep.truth.shape == (6, 2) and np.isnan(ep.truth[2]).all()
    assert ep.truth[5].tolist() == pytest.approx([0.5, 1.0])
    # a recording without ground truth (a real hand without a tracker): none
    w = ds.DatasetWriter(tmp_path, "g2", {}, group_steps=4)
    for k in range(3):
        w.add(k, 0.2 * k, [0.1] * 3, [0.2] * 4, [0.0] * 2)
    w.close()
    assert ds.load_episodes(tmp_path, "g2")[0].truth is None


class _NoChange:
    """A model that predicts no change: the reading now for every step ahead."""

    def __init__(self, contact_dim: int, T: int):
        self.c, self.T = contact_dim, T

    def __call__(self, x):
        import torch

        return torch.tile(x[:, : self.c], (1, self.T))


def test_the_trainer_fits_it_on_labelled_windows_with_the_models_predictions():
    """A scripted plant: the tool slides while the net normal force across the handle is pushed
    far from the grasp's; the recording's ground truth says so, and the classifier learns to read it."""
    cfg = load_config(None, [f"{k}={json.dumps(v)}" for k, v in hands.preset("flexible").items()])
    lay = HoldingLayout.from_config(cfg.hand)
    n_m, n_c, T = cfg.hand.n_muscles, cfg.hand.n_loadcells, cfg.model.horizon_T
    rng = np.random.default_rng(1)
    eps = []
    for _ in range(3):
        n = 400
        base = np.full(n_c, 3.0)
        # a slow random push of the cells along the layout's x direction (the net_x quantity)
        push = np.cumsum(rng.normal(0, 0.4, n))
        push -= push[0]
        x_dir = lay.pos_mm[:, 0] / (np.abs(lay.pos_mm[:, 0]).max() + 1e-9)
        cells_n = base + np.outer(np.clip(push, -6, 6), x_dir) * 0.3
        net_x = lay.quantities(cells_n)[:, 1]
        sliding = np.abs(net_x - net_x[0]) > np.percentile(np.abs(net_x - net_x[0]), 50)
        slide = np.cumsum(np.where(sliding, 0.6, 0.0))
        s = np.concatenate([np.full((n, n_m), 0.5), units.loadcell_n_to_model(cells_n)], axis=1)
        eps.append(
            ds.Episode(
                s=s,
                i=np.zeros((n, cfg.hand.control_dim)),
                u=np.zeros((n, n_m)),
                truth=np.column_stack([slide, np.zeros(n)]),
            )
        )
    clf = fit_grip_classifier(_NoChange(cfg.hand.contact_dim, T), eps, cfg)
    assert clf is not None and clf.horizon_T == T
    assert 0.2 < clf.train_held < 0.8 and clf.test_windows > 0
    assert clf.test_accuracy > max(clf.test_held, 1 - clf.test_held) + 0.1  # beyond the base rate
    # the first features come from the model's predictions: this one predicts no change, so they
    # carry nothing, and the measured ones (the distance from the grasp, the last changes) the call
    n_q = len(NAMES)
    assert clf.weights[:n_q] == pytest.approx([0.0] * n_q, abs=1e-4) and max(map(abs, clf.weights[n_q:])) > 0.1
    # recordings without ground truth give none
    assert fit_grip_classifier(_NoChange(cfg.hand.contact_dim, T), [ds.Episode(e.s, e.i, e.u) for e in eps], cfg) is None


def test_the_forecaster_keeps_each_hands_last_readings_and_starts_again_after_a_gap():
    from grasp_stabilizer.services.optimizer.service.forecast import GripForecaster

    fc = GripForecaster(HoldingLayout(np.zeros((3, 3))), 4, 0.2)
    got = [fc.past_change("a", k, np.array([float(v)]), 2)[0] for k, v in enumerate([0, 1, 3, 2, 2, 2])]
    assert got == grip.past_change(np.array([[0.0], [1.0], [3.0], [2.0], [2.0], [2.0]]), 2)[:, 0].tolist()
    assert fc.past_change("b", 6, np.array([9.0]), 2)[0] == 0.0  # another hand: its own history
    assert fc.past_change("a", 9, np.array([7.0]), 2)[0] == 0.0  # a gap (a new trial): from scratch
    assert fc.past_change("a", 10, np.array([8.0]), 2)[0] == 1.0


def test_the_warning_threshold_is_chosen_per_tool_alike_on_tuning_seeds_only():
    from grasp_stabilizer.lab.studies import forecast_threshold as ft

    # tool a: slips above p 0.3; tool b: slips above p 0.6 (fewer strokes: it counts the same)
    per_tool = {
        "a": [(0.1, True), (0.2, True), (0.35, False), (0.5, False), (0.9, False)] * 4,
        "b": [(0.1, True), (0.55, True), (0.7, False)],
    }
    res = ft.choose(per_tool)
    assert res["hit_rate"]["0.3"] == {"a": 1.0, "b": pytest.approx(2 / 3)}
    assert res["hit_rate"]["0.6"] == {"a": pytest.approx(0.6), "b": 1.0}
    assert 0.3 <= res["chosen"] <= 0.35  # both tools right but b's middle stroke: the nearest 0.5 of them
    run = {"experiments": {"a": {"conditions": {"c": [{"seed": 50_000, "forecast": {"per_stroke": [[0.1, True]]}}]}}}}
    with pytest.raises(SystemExit, match="not a tuning seed"):
        ft.strokes(run)


def test_a_calibration_labels_each_tracked_step_and_fits_on_all_trials_but_the_last():
    from grasp_stabilizer.lab.experiment import calibration
    from grasp_stabilizer.shared.model.evaluation import HoldingRule

    nf = len(grip.ALL_FEATURES)  # what a forecast publishes
    feats = [None] + [[float(k)] * nf for k in range(1, 8)]  # the first step had no forecast
    slide = [0.0, 0.0, 0.0, 0.0, 3.0, 3.0, 3.0, 3.0]
    X, held = calibration.labelled_steps(feats, slide, [0.0] * 8, 2, HoldingRule())
    # steps 1..5 have a horizon inside the trial: 1 (2, 3) held, 2 and 3 see the slip at 4, 4 and 5 held
    assert held.tolist() == [1.0, 0.0, 0.0, 1.0, 1.0] and X[:, 0].tolist() == [1.0, 2.0, 3.0, 4.0, 5.0]
    # released at step 5: a horizon that reaches it did not hold
    _, held = calibration.labelled_steps(feats, slide, [0.0] * 8, 2, HoldingRule(), released_index=5)
    assert held.tolist() == [1.0, 0.0, 0.0, 0.0]  # and the steps from the release on are no grip to call
    # the broom's rule has no bounds: kept is held
    _, held = calibration.labelled_steps(feats, slide, [0.0] * 8, 2, HoldingRule(slide_mm=None, turn_deg=None, why="x"))
    assert held.tolist() == [1.0] * 5
    # a tool that held throughout: the constant call "holds", scored on the last trial
    always = (np.ones((30, nf)), np.ones(30))
    clf = calibration.fit([always, always, (np.ones((10, nf)), np.r_[np.ones(8), np.zeros(2)])], 10, HoldingRule())
    assert clf is not None and clf.train_windows == 60 and clf.test_accuracy == pytest.approx(0.8)
    assert np.all(clf.p_slip(np.ones((3, nf))) < 0.05) and clf.features == grip.ALL_FEATURES
    assert calibration.arm_scales(0.5) == (1.0, 0.5, 0.75)
    assert calibration.fit([], 10, HoldingRule()) is None
    # its seeds are tuning seeds that the fits of the baselines never take
    from grasp_stabilizer.lab import seeds

    cs = calibration.calibration_seeds(0)
    assert all(seeds.range_of(s) == "tuning" for s in cs) and min(cs) >= seeds.TUNING.start + 90

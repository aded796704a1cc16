"""The grip forecast calibrated on tracked trials of the controller itself (on tuning seeds).

The classifier a model carries is fitted on the search's recordings (shared/model/grip.py), where
the commands were random. Under a controller the grip is another matter: the search chooses its
commands so that the *predicted* grip stays at ``s_keep``'s, and it squeezes harder than the random
search did, so a classifier fitted on the search reads trials wrongly (docs/holding.md has the
figures). A lab with a tracker calibrates it where it will be used: a few trials of the controller
over the model, the tool's pose tracked; every step's forecast features (``grip/forecast``'s
``features``) labelled by whether the tool then held over the horizon. The classifier fitted on
them goes to the optimizer with the controller (``OptimizerControl.grip_classifier``).

The trials run on tuning seeds that no other choice uses (:data:`CALIBRATION_K`: the last of each
``--seed``'s hundred), before any trial that reports a figure, with the arm not listening but at
the strokes a listening arm spans (:func:`arm_scales`: full, its least, and halfway, the last
scoring the fit): the features carry the arm's planned stroke amplitude, so the classifier learns
what a gentler stroke does to the grip as well.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from grasp_stabilizer.lab.seeds import PER_SEED, TUNING, tuning_seeds
from grasp_stabilizer.shared.model import grip
from grasp_stabilizer.shared.model.evaluation import HoldingRule

#: tracked trials per calibration: all but the last fit, the last scores it
CALIBRATION_TRIALS = 3
#: where in each ``--seed``'s hundred tuning seeds they start (the fits of lab/experiment/fitting.py take the first ones)
CALIBRATION_K = 90
#: a rule without a bound (the broom's: kept is holding) labels by the release alone
UNBOUNDED = 1e9


def arm_scales(min_scale: float) -> tuple[float, ...]:
    """The arm's stroke scale in each calibration trial: the full stroke, the listening arm's least
    (``sim_hand.listening.min_scale``) and halfway between (the scored one)."""
    return (1.0, float(min_scale), round((1.0 + float(min_scale)) / 2, 4))


def _bounds(rule: HoldingRule) -> tuple[float, float]:
    """The rule's (slide mm, turn deg) bounds for labelling; a missing bound is :data:`UNBOUNDED`."""
    return (
        rule.slide_mm if rule.slide_mm is not None else UNBOUNDED,
        rule.turn_deg if rule.turn_deg is not None else UNBOUNDED,
    )


def calibration_seeds(seed: int, count: int = CALIBRATION_TRIALS) -> list[int]:
    """The tuning seeds of a run's calibration trials (run ``--seed`` ``seed``)."""
    return tuning_seeds(count, TUNING.start + PER_SEED * seed + CALIBRATION_K)


def labelled_steps(
    features: Sequence[Sequence[float] | None],
    slide_mm: Any,
    turn_deg: Any,
    horizon_T: int,
    rule: HoldingRule,
    released_index: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One trial's (features, held) per step that has a forecast and a horizon inside the trial:
    held where the tool stayed in the hand over the ``horizon_T`` steps after it and moved by no
    more than the rule's bounds (a release within the horizon: not held)."""
    sl, tu = np.asarray(slide_mm, dtype=np.float64), np.asarray(turn_deg, dtype=np.float64)
    n = min(len(features), len(sl), len(tu))
    held = grip.held_labels(
        np.column_stack([sl[:n], tu[:n]]),
        horizon_T,
        *_bounds(rule),
    )
    last = len(held)
    if released_index is not None:
        held[max(0, released_index - horizon_T) :] = 0.0
        last = min(last, released_index)  # after the release the cells read nothing: no grip to call
    rows = [k for k in range(last) if features[k] and np.isfinite(held[k])]
    if not rows:
        return np.zeros((0, len(grip.ALL_FEATURES))), np.zeros(0)
    return np.array([features[k] for k in rows], dtype=np.float64), held[rows]


def fit(trials: Sequence[tuple[np.ndarray, np.ndarray]], horizon_T: int, rule: HoldingRule) -> grip.GripClassifier | None:
    """The classifier from calibration trials' labelled steps: fitted on all but the last, scored
    on the last. However rare a kind of step in them, it is fitted (a tool that held throughout
    gets the constant call "holds"); None without a labelled step."""
    if not trials:
        return None
    fit_on, score_on = (trials[:-1], trials[-1:]) if len(trials) > 1 else (trials, [])
    width = len(grip.ALL_FEATURES)
    cat_X = lambda ts: np.concatenate([t[0] for t in ts]) if ts else np.zeros((0, width))  # noqa: E731
    cat_y = lambda ts: np.concatenate([t[1] for t in ts]) if ts else np.zeros(0)  # noqa: E731
    return grip.fit_classifier(
        cat_X(fit_on),
        cat_y(fit_on),
        cat_X(score_on),
        cat_y(score_on),
        horizon_T,
        *_bounds(rule),
        min_per_class=0,
        names=grip.ALL_FEATURES,
    )

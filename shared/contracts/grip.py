"""Will the grip hold? The grip forecast classifier's contract: its features and its fitted form.

A model carries one (``ModelHeader.grip_classifier``), and a calibration on tracked trials sends
one to the optimizer (``OptimizerControl.grip_classifier``); both fit it with
grasp_stabilizer.shared.model.grip, which says how. The features, per window of the horizon:

* for each holding quantity (shared/contracts/holding.py), the largest change the model
  *predicts* over its horizon from the reading now, ``max_k |q_pred[k] - q_now|``;
* how far the reading now already is from the grasp's, ``|q_now - q_ref|`` (the grasp is the
  recording's first reading, and in a trial ``s_keep``);
* the largest change the load cells *measured* over the last horizon, ``max_k |q_now - q[-k]|``;
* and, for a calibration on tracked trials (where the arm's strokes vary), the arm's planned stroke
  amplitude over the horizon (:data:`PLAN_FEATURE`, m; 0 without a plan): how hard the arm will
  work is half of whether the grip survives it.

Every forecast publishes all of them (:data:`ALL_FEATURES`); a classifier names the ones it takes
(``GripClassifier.features``), and :func:`select` picks them.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field

from grasp_stabilizer.shared.contracts.holding import NAMES

#: the features, in order: the largest predicted change of each quantity, its distance from the
#: grasp, and its largest measured change over the last horizon
FEATURES: tuple[str, ...] = (
    tuple(f"change_max_{n}" for n in NAMES)
    + tuple(f"from_grasp_{n}" for n in NAMES)
    + tuple(f"past_change_max_{n}" for n in NAMES)
)


#: the arm's planned stroke amplitude over the horizon, m (the mean of the plan's ``amplitude_m``)
PLAN_FEATURE = "plan_amplitude_m"
#: what every forecast publishes, in order
ALL_FEATURES: tuple[str, ...] = FEATURES + (PLAN_FEATURE,)


def select(all_features: ArrayLike, names: tuple[str, ...] | list[str]) -> NDArray[np.float64]:
    """The columns ``names`` of rows of :data:`ALL_FEATURES` ``(W, len(ALL_FEATURES))``."""
    return np.asarray(all_features, dtype=np.float64)[:, [ALL_FEATURES.index(n) for n in names]]


def plan_amplitude_m(plan: ArrayLike | None, plan_features: tuple[str, ...] | list[str]) -> float:
    """:data:`PLAN_FEATURE` of an arm's plan window ``(T, len(plan_features))`` (0 without one)."""
    if plan is None or "amplitude_m" not in plan_features:
        return 0.0
    rows = np.asarray(plan, dtype=np.float64).reshape(-1, len(plan_features))
    return float(rows[:, list(plan_features).index("amplitude_m")].mean())


def features(q_pred: ArrayLike, q_now: ArrayLike, q_ref: ArrayLike, past_change: ArrayLike) -> NDArray[np.float64]:
    """The classifier's features (:data:`FEATURES`) of windows: ``q_pred (W, T, Q)`` the predicted
    quantities over the horizon, ``q_now (W, Q)`` those of each window's reading, ``q_ref (W, Q)``
    or ``(Q,)`` the grasp's, ``past_change (W, Q)`` from :func:`past_change`. ``(W, 3 Q)``."""
    qp, qn, qr, pc = (np.asarray(a, dtype=np.float64) for a in (q_pred, q_now, q_ref, past_change))
    change = np.abs(qp - qn[:, None, :]).max(axis=1)
    return np.concatenate([change, np.abs(qn - qr), pc], axis=1)


def past_change(q: ArrayLike, horizon_T: int) -> NDArray[np.float64]:
    """Per reading of a series ``q (N, Q)``, the largest change of each quantity from the readings
    of the last ``horizon_T`` steps, ``max_k |q[t] - q[t-k]|`` (over those there are: 0 at the first)."""
    qs = np.asarray(q, dtype=np.float64)
    out = np.zeros_like(qs)
    for k in range(1, min(horizon_T, len(qs) - 1) + 1):
        out[k:] = np.maximum(out[k:], np.abs(qs[k:] - qs[:-k]))
    return out


class GripClassifier(BaseModel):
    """The fitted classifier a model carries (``ModelHeader.grip_classifier``): see the module doc."""

    # finite throughout, like every message that carries it (OptimizerControl)
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    features: tuple[str, ...] = Field(FEATURES, description="The features, in order (grasp_stabilizer.shared.model.grip).")
    horizon_T: int = Field(..., ge=1, description="The horizon it judges, control steps (the model's).")
    slide_mm: float = Field(..., gt=0, description="A window held if the slide changed by at most this, mm ...")
    turn_deg: float = Field(..., gt=0, description="... and the turn by at most this, deg.")
    mean: list[float] = Field(..., description="The features' means in the training windows (standardisation).")
    std: list[float] = Field(..., description="... and their standard deviations.")
    weights: list[float] = Field(..., description="The logistic regression's weights on the standardised features.")
    bias: float = Field(..., description="... and its bias (log-odds that the grip will not hold).")
    train_windows: int = Field(..., ge=0, description="Labelled windows it was fitted on (the training split).")
    train_held: float = Field(..., ge=0, le=1, description="The share of them that held.")
    test_windows: int = Field(0, ge=0, description="Labelled windows of the test split (never fitted on).")
    test_held: float | None = Field(None, ge=0, le=1, description="The share of them that held (the base rate).")
    test_accuracy: float | None = Field(None, ge=0, le=1, description="The share of them it called right.")

    def p_slip(self, X: ArrayLike) -> NDArray[np.float64]:
        """The probability that the grip will not hold, per row of features ``X (W, F)``."""
        z = (np.asarray(X, dtype=np.float64) - np.asarray(self.mean)) / np.asarray(self.std)
        return 1.0 / (1.0 + np.exp(-np.clip(z @ np.asarray(self.weights) + self.bias, -30, 30)))

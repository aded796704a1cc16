"""Will the grip hold? The grip forecast's classifier, fitted per model on its own labelled recordings.

The trainer fits it (services/trainer/core.py) and the optimizer applies it (the grip forecast,
``grip/forecast``); both compute the very same features here:

* for each of the holding quantities (shared/contracts/holding.py), the largest change the model
  predicts over its horizon from the reading now, ``max_k |q_pred[k] - q_now|``;
* how far the reading now already is from the grasp's, ``|q_now - q_ref|`` (the grasp is the
  recording's first reading, and in a trial ``s_keep``);
* and the largest change the load cells *measured* over the last horizon, ``max_k |q_now - q[-k]|``
  (a tool that has been moving tends to go on). This one is no prediction: the search chooses its
  commands to keep the predicted grip at ``s_keep``'s, so the predicted changes under them are
  small by construction, whatever the tool then does.

A window *held* when the tool's ground truth (a recording's ``truth`` columns: the simulator's, or a
tracker's) moved by no more than ``slide_mm`` along the handle and ``turn_deg`` over the horizon,
as the yardstick's default holding rule judges a trial. A logistic regression (standardised
features, an L2 penalty, Newton's method: nothing a library would add at this size) gives the
probability that the grip will not hold, ``p_slip``; the forecast says it holds where
``p_slip < 0.5``. The model's *predictions* make the features in fitting too, so what it learns to
read is what the forecast will see. Where a hand records no ground truth (a real hand without a
tracker), no classifier is fitted and the forecast falls back to the recorded band.
"""

from __future__ import annotations

from typing import Any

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
#: the fewest windows of each kind (held, not held) a classifier is fitted from
MIN_PER_CLASS = 20
L2 = 1.0  # the penalty on the standardised weights (a few hundred to thousands of windows: mild)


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


def held_labels(truth: ArrayLike, horizon_T: int, slide_mm: float, turn_deg: float) -> NDArray[np.float64]:
    """Per window start t (``len(truth) - horizon_T`` of them): 1 where the tool held over t+1..t+T
    (the slide and turn changed from t's by at most the bounds), 0 where it did not, NaN where a
    step of it has no ground truth. ``truth (N, 2)``: slide mm and turn deg per step."""
    tr = np.asarray(truth, dtype=np.float64)
    n = len(tr) - horizon_T
    if n <= 0:
        return np.zeros(0)
    idx = np.arange(n)[:, None] + np.arange(1, horizon_T + 1)[None, :]
    moved = np.abs(tr[idx] - tr[:n, None, :])  # (n, T, 2)
    ok = (moved[..., 0].max(axis=1) <= slide_mm) & (moved[..., 1].max(axis=1) <= turn_deg)
    out = ok.astype(np.float64)
    known = np.isfinite(tr[:n]).all(axis=1) & np.isfinite(tr[idx]).all(axis=(1, 2))
    out[~known] = np.nan
    return out


def fit_logistic(X: ArrayLike, y: ArrayLike, l2: float = L2, iters: int = 50) -> tuple[NDArray[np.float64], float]:
    """Weights and bias of a logistic regression of ``y`` (1: the event) on ``X`` (already
    standardised), by Newton's method with an L2 penalty on the weights (not the bias)."""
    A = np.column_stack([np.asarray(X, dtype=np.float64), np.ones(len(X))])
    t = np.asarray(y, dtype=np.float64)
    w = np.zeros(A.shape[1])
    pen = np.full(A.shape[1], l2)
    pen[-1] = 0.0
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-np.clip(A @ w, -30, 30)))
        grad = A.T @ (p - t) + pen * w
        H = (A * (p * (1 - p))[:, None]).T @ A + np.diag(pen) + 1e-9 * np.eye(A.shape[1])
        step = np.linalg.solve(H, grad)
        w -= step
        if np.max(np.abs(step)) < 1e-8:
            break
    return w[:-1], float(w[-1])


class GripClassifier(BaseModel):
    """The fitted classifier a model carries (``ModelHeader.grip_classifier``): see the module doc."""

    model_config = ConfigDict(frozen=True, extra="forbid")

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

    @classmethod
    def fit(
        cls,
        X_train: ArrayLike,
        held_train: ArrayLike,
        X_test: ArrayLike,
        held_test: ArrayLike,
        horizon_T: int,
        slide_mm: float,
        turn_deg: float,
        min_per_class: int = MIN_PER_CLASS,
    ) -> "GripClassifier | None":
        """Fitted on the training windows, scored on the test ones; None where either kind of
        training window is rarer than ``min_per_class`` (nothing to tell apart). With
        ``min_per_class`` 0 and one kind only, the classifier is that kind's constant (its
        log-odds set by the count, as with one more window of the other kind)."""
        Xf, yf = np.asarray(X_train, dtype=np.float64), np.asarray(held_train, dtype=np.float64)
        n_held, n_slip = int(np.sum(yf == 1)), int(np.sum(yf == 0))
        if Xf.ndim != 2 or len(yf) == 0 or n_held < min_per_class or n_slip < min_per_class:
            return None
        mean, std = Xf.mean(axis=0), Xf.std(axis=0)
        # a feature that does not vary (to float32's rounding of N, N m, mm) is left unscaled: scaled
        # up, its rounding noise would pass for a signal
        std = np.where(std > 1e-5, std, 1.0)
        if n_held == 0 or n_slip == 0:
            w, b = np.zeros(Xf.shape[1]), float(np.log((n_slip + 0.5) / (n_held + 0.5)))
        else:
            w, b = fit_logistic((Xf - mean) / std, 1.0 - yf)  # the event is "does not hold"
        out: dict[str, Any] = dict(
            horizon_T=horizon_T,
            slide_mm=slide_mm,
            turn_deg=turn_deg,
            mean=mean.tolist(),
            std=std.tolist(),
            weights=w.tolist(),
            bias=b,
            train_windows=len(yf),
            train_held=float(np.mean(yf)),
        )
        clf = cls(**out)
        Xt, yt = np.asarray(X_test, dtype=np.float64), np.asarray(held_test, dtype=np.float64)
        if len(yt):
            said_holds = clf.p_slip(Xt) < 0.5
            clf = clf.model_copy(
                update=dict(
                    test_windows=len(yt), test_held=float(np.mean(yt)), test_accuracy=float(np.mean(said_holds == (yt == 1)))
                )
            )
        return clf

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
``p_slip < optimizer.forecast_warn_p`` (0.5). The model's *predictions* make the features in fitting too, so what it learns to
read is what the forecast will see. Where a hand records no ground truth (a real hand without a
tracker), no classifier is fitted and the forecast falls back to the recorded band.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

# the contract's pieces, here beside the fit for whoever fits or applies one
from grasp_stabilizer.shared.contracts.grip import ALL_FEATURES, FEATURES, GripClassifier, features, past_change

__all__ = [
    "ALL_FEATURES",
    "FEATURES",
    "GripClassifier",
    "features",
    "past_change",
    "held_labels",
    "fit_logistic",
    "fit_classifier",
]

#: the fewest windows of each kind (held, not held) a classifier is fitted from
MIN_PER_CLASS = 20
L2 = 1.0  # the penalty on the standardised weights (a few hundred to thousands of windows: mild)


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


def fit_classifier(
    X_train: ArrayLike,
    held_train: ArrayLike,
    X_test: ArrayLike,
    held_test: ArrayLike,
    horizon_T: int,
    slide_mm: float,
    turn_deg: float,
    min_per_class: int = MIN_PER_CLASS,
    names: tuple[str, ...] = FEATURES,
) -> GripClassifier | None:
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
        features=tuple(names),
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
    clf = GripClassifier(**out)
    Xt, yt = np.asarray(X_test, dtype=np.float64), np.asarray(held_test, dtype=np.float64)
    if len(yt):
        said_holds = clf.p_slip(Xt) < 0.5
        clf = clf.model_copy(
            update=dict(test_windows=len(yt), test_held=float(np.mean(yt)), test_accuracy=float(np.mean(said_holds == (yt == 1))))
        )
    return clf

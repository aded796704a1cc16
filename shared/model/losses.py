"""The paper's losses (§III-C, §III-D) on numpy arrays in model units.

* ``L_origin``: mean squared error of the prediction (training).
* ``L_grasp``: asymmetric squared error against ``s_keep``, weight 1 where the prediction is at or
  above ``s_keep`` and ``C_loss`` where it is below. (choice) The weight applies per sensor
  element: losing contact on a single load cell must cost, even if another presses harder.
* ``L_opt``: ``L_grasp + C_min*||u||^2 + C_adj*||u[t..t+T-2] - u[t+1..t+T-1]||^2``.
* ``L_eval``: ``L_grasp`` of the current measured state alone, the stability metric.

The torch training loop uses ``torch.nn.functional.mse_loss`` for ``L_origin``; the fast optimiser
inlines ``L_opt`` with its gradient (grasp_stabilizer.services.optimizer.engine.core) and is checked against these.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def asymmetric_weight(s: ArrayLike, s_keep: ArrayLike, c_loss: float) -> NDArray[np.float64]:
    """Per-element weight: 1 where ``s >= s_keep``, ``c_loss`` where ``s < s_keep``."""
    s = np.asarray(s, dtype=np.float64)
    return np.where(s >= np.asarray(s_keep, dtype=np.float64), 1.0, float(c_loss))


def l_origin(s_pred: ArrayLike, s_true: ArrayLike) -> float:
    """Mean squared error between predicted and measured contact sequences."""
    d = np.asarray(s_pred, dtype=np.float64) - np.asarray(s_true, dtype=np.float64)
    return float(np.mean(d * d))


def l_grasp(s_pred_seq: ArrayLike, s_keep: ArrayLike, c_loss: float) -> NDArray[np.float64] | float:
    """``L_grasp`` of a predicted sequence ``(..., T, contact_dim)`` against ``s_keep (contact_dim,)``.

    Returns one value per leading index (a float for a single sequence).
    """
    s = np.asarray(s_pred_seq, dtype=np.float64)
    d = s - np.asarray(s_keep, dtype=np.float64)
    w = np.where(d >= 0.0, 1.0, float(c_loss))
    out = np.sum(w * d * d, axis=(-1, -2)) / s.shape[-2]
    return float(out) if np.ndim(out) == 0 else out


def l_eval(s_current: ArrayLike, s_keep: ArrayLike, c_loss: float) -> NDArray[np.float64] | float:
    """``L_eval = w_0 * ||s_current - s_keep||^2`` (per element weight); works on ``(..., dim)``."""
    d = np.asarray(s_current, dtype=np.float64) - np.asarray(s_keep, dtype=np.float64)
    w = np.where(d >= 0.0, 1.0, float(c_loss))
    out = np.sum(w * d * d, axis=-1)
    return float(out) if np.ndim(out) == 0 else out


def u_regularisers(u_seq: ArrayLike, c_min: float, c_adj: float) -> NDArray[np.float64] | float:
    """``C_min*||u||^2 + C_adj*||u[k] - u[k+1]||^2`` for ``u_seq (..., T, n_muscles)``."""
    u = np.asarray(u_seq, dtype=np.float64)
    du = u[..., :-1, :] - u[..., 1:, :]
    out = c_min * np.sum(u * u, axis=(-1, -2)) + c_adj * np.sum(du * du, axis=(-1, -2))
    return float(out) if np.ndim(out) == 0 else out


def l_opt(
    s_pred_seq: ArrayLike, s_keep: ArrayLike, u_seq: ArrayLike, c_loss: float, c_min: float, c_adj: float
) -> NDArray[np.float64] | float:
    """``L_opt = L_grasp + C_min*||u||^2 + C_adj*||du||^2`` (paper eq. opt-loss)."""
    return l_grasp(s_pred_seq, s_keep, c_loss) + u_regularisers(u_seq, c_min, c_adj)


def moving_average(x: ArrayLike, window: int) -> NDArray[np.float64]:
    """Trailing moving average (the paper's 2 s average); the first values average what exists."""
    x = np.asarray(x, dtype=np.float64)
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    c = np.cumsum(np.concatenate([[0.0], x]))
    idx = np.arange(1, len(x) + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def l_eval_ma_at(l_eval_series: ArrayLike, seconds: float, rate_hz: float, window_s: float = 2.0) -> float:
    """The paper's figure: the ``window_s`` moving average of L_eval, ``seconds`` after the start
    (index ``seconds * rate_hz``; the last value when the series is shorter)."""
    ma = moving_average(l_eval_series, max(1, round(window_s * rate_hz)))
    return float(ma[min(len(ma) - 1, round(seconds * rate_hz))])

"""The model's prediction error against what the hand then did: the signal online adaptation
must bring down. Pure numpy: no bus, no torch.

For state t, once the T commands applied from t on are known (state k's ``u_applied`` is the
command in effect from k to k+1, as in a training window), the model predicts s[t+1..t+T] and the
states that came are the truth. The error is the RMS over the contact state, model units, one
step ahead and T steps ahead.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np


class PredictionTracker:
    """Keeps the last T+1 states of a trial and scores the model on them as they complete."""

    def __init__(self, horizon_T: int):
        self.T = horizon_T
        self.history: deque[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]] = deque(maxlen=horizon_T + 1)

    def reset(self) -> None:
        self.history.clear()

    def add(
        self, step: int, s: Any, i: Any, u_applied: Any, net: Any, plan: Any = None, score: bool = True
    ) -> tuple[float, float] | None:
        """Add state ``step``; (error 1 step ahead, error T steps ahead) of the prediction made
        from the state T steps back, or None until there is one (or without a model). ``plan``:
        the arm's plan ``(T, P)`` the controller acted on at this step (for a motion-aware model;
        a prediction from a step without one is not scored). ``score=False``: keep the state
        for later scores but make no prediction now (None): the forward pass is the cost."""
        if self.history and step != self.history[-1][0] + 1:
            self.history.clear()  # a gap (a skipped state, a new trial): windows never span it
        self.history.append(
            (
                step,
                np.asarray(s, np.float64),
                np.asarray(i, np.float64),
                np.asarray(u_applied, np.float64),
                None if plan is None else np.asarray(plan, np.float64),
            )
        )
        if not score or net is None or len(self.history) < self.T + 1:
            return None
        h = list(self.history)
        _, s0, i0, _, p0 = h[0]
        plan_dim = getattr(getattr(net, "header", None), "plan_dim", 0)
        if plan_dim and p0 is None:
            return None
        u_seq = np.stack([x[3] for x in h[:-1]])  # u[t..t+T-1]
        actual = np.stack([x[1] for x in h[1:]])  # s[t+1..t+T]
        pred = np.asarray(net.predict(s0, i0, u_seq, plan=p0) if plan_dim else net.predict(s0, i0, u_seq), dtype=np.float64)
        err = np.sqrt(np.mean((pred - actual) ** 2, axis=-1))
        return float(err[0]), float(err[-1])

"""The model's prediction error, on a scripted hand whose next state the model knows exactly."""

import numpy as np
import pytest

from grasp_stabilizer.services.optimizer.service.prediction import PredictionTracker


class Exact:
    """A 'model' that is right: s[t+k] = s[t] + sum of u[t..t+k-1] (first muscle) on every element."""

    def predict(self, s_t, i_t, u_seq):
        return np.asarray(s_t)[None, :] + np.cumsum(np.asarray(u_seq)[:, 0])[:, None]


class OffByOne(Exact):
    def predict(self, s_t, i_t, u_seq):
        return super().predict(s_t, i_t, u_seq) + 1.0


def _run(net, steps=20, T=3, gap_at=None):
    tr = PredictionTracker(T)
    s = np.zeros(2)
    out = []
    for k in range(steps):
        u = np.array([0.1 * (k % 4), 0.0])
        if gap_at is not None and k == gap_at:
            continue
        out.append(tr.add(k, s.copy(), np.zeros(1), u, net))
        s = s + u[0]  # the hand: exactly what Exact predicts
    return out


def test_a_right_model_has_no_error_and_a_wrong_one_its_offset():
    exact = _run(Exact())
    assert exact[:3] == [None, None, None] and all(e == pytest.approx((0.0, 0.0), abs=1e-12) for e in exact[3:])
    assert all(e == pytest.approx((1.0, 1.0)) for e in _run(OffByOne())[3:])


def test_no_window_spans_a_gap_and_no_model_gives_none():
    out = _run(Exact(), gap_at=10)
    assert out[9] == pytest.approx((0.0, 0.0), abs=1e-12)  # before the gap: scored as usual
    assert out[10:13] == [None, None, None]  # after the gap: T+1 new states first
    assert _run(None)[5] is None

"""The losses of the paper, on small hand-checked numbers."""

import numpy as np
import pytest

from grasp_stabilizer.shared.model.losses import asymmetric_weight, l_eval, l_grasp, l_opt, moving_average, u_regularisers


def test_below_s_keep_costs_c_loss_times_more():
    s_keep = np.array([1.0, 1.0])
    above = l_eval(np.array([1.5, 1.0]), s_keep, 10.0)
    below = l_eval(np.array([0.5, 1.0]), s_keep, 10.0)
    assert above == pytest.approx(0.25)
    assert below == pytest.approx(10 * above)


def test_weight_is_per_element():
    w = asymmetric_weight([0.5, 1.5, 1.0], [1.0, 1.0, 1.0], 10.0)
    assert w.tolist() == [10.0, 1.0, 1.0]
    # one sensor losing contact costs even if another presses harder by the same amount
    assert l_eval([0.5, 1.5], [1.0, 1.0], 10.0) == pytest.approx(10 * 0.25 + 0.25)


def test_l_grasp_averages_over_the_horizon():
    s_keep = np.zeros(3)
    seq = np.ones((4, 3))  # above s_keep everywhere: weight 1
    assert l_grasp(seq, s_keep, 10.0) == pytest.approx(3.0)
    batch = np.stack([seq, -seq])
    assert np.allclose(l_grasp(batch, s_keep, 10.0), [3.0, 30.0])


def test_l_opt_adds_size_and_smoothness_penalties():
    u = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0]])
    reg = u_regularisers(u, c_min=0.1, c_adj=0.5)
    assert reg == pytest.approx(0.1 * (1 + 1 + 4) + 0.5 * (1 + 4))
    s = np.zeros((3, 2))
    assert l_opt(s, np.zeros(2), u, 10.0, 0.1, 0.5) == pytest.approx(reg)


def test_moving_average_is_trailing():
    x = np.arange(6, dtype=float)
    assert moving_average(x, 2).tolist() == [0.0, 0.5, 1.5, 2.5, 3.5, 4.5]
    with pytest.raises(ValueError):
        moving_average(x, 0)

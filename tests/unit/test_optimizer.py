"""The grasping stabilizer: correctness against a plain reference, and the properties a user relies on."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from grasp_stabilizer.services.optimizer.engine.core import GraspStabilizer, LOptObjective, StabilizerInputError
from grasp_stabilizer.shared.model.losses import l_opt
from grasp_stabilizer.shared.model.predictive_model import ModelHeader
from grasp_stabilizer.shared.model.torch_model import fold
from tests.conftest import random_model
from tests.unit.reference_stabilizer import reference_step


@pytest.fixture
def model(cfg):
    return random_model(cfg, seed=3)


def _net(model, cfg, dtype="float64"):
    return fold(model, ModelHeader.from_config(cfg), dtype)


def _objective(model, cfg, state, max_batch):
    net = _net(model, cfg)
    sc = cfg.stabilizer
    obj = LOptObjective(net, sc.c_loss, sc.c_min, sc.c_adj, max_batch=max_batch)
    obj.bind(*state)
    return net, obj


def test_input_gradient_equals_finite_differences(model, cfg64, state):
    _, obj = _objective(model, cfg64, state, 80)
    u = np.random.default_rng(1).uniform(-0.5, 2.0, 40)
    obj.evaluate(u[None].copy())
    g = obj.gradient(0).copy()
    eps = 1e-6
    E = np.eye(40) * eps
    fd = (obj.evaluate(u + E) - obj.evaluate(u - E)) / (2 * eps)
    assert np.allclose(g, fd, rtol=1e-5, atol=1e-7)


def test_objective_equals_the_plain_loss(model, cfg64, state):
    s_t, i_t, s_keep = state
    sc = cfg64.stabilizer
    net, obj = _objective(model, cfg64, state, 8)
    U = np.random.default_rng(2).uniform(-0.5, 2.0, (8, 10, 4))
    want = l_opt(net.predict(s_t, i_t, U), s_keep, U, sc.c_loss, sc.c_min, sc.c_adj)
    assert np.allclose(obj.evaluate(U.reshape(8, -1)), want, rtol=1e-10)


def test_fast_step_matches_the_reference(model, cfg64, state):
    s_t, i_t, s_keep = state
    stab = GraspStabilizer(_net(model, cfg64), cfg64, rng=0)
    rng = np.random.default_rng(7)
    u_prev = np.zeros((10, 4))
    u_sent = np.zeros(4)
    for step in range(4):  # several steps, so the shifted candidates matter
        noise = stab.draw_noise()
        s = s_t + rng.normal(0, 0.05, 13)
        res = stab.step(s, i_t, s_keep, u_sent=u_sent, noise=noise)
        u_ref, l_ref, l0_ref = reference_step(model, cfg64, s, i_t, s_keep, u_prev, u_sent, noise)
        assert np.allclose(res.u_seq, u_ref, atol=1e-6), f"step {step}"
        assert res.l_opt == pytest.approx(l_ref, rel=1e-6)
        assert res.l_opt_initial == pytest.approx(l0_ref, rel=1e-6)
        u_prev, u_sent = u_ref, u_ref[1]


def test_float32_fast_path_agrees_with_float64(model, cfg, cfg64, state):
    s_t, i_t, s_keep = state
    a = GraspStabilizer(_net(model, cfg, "float32"), cfg, rng=0).step(s_t, i_t, s_keep)
    b = GraspStabilizer(_net(model, cfg64), cfg64, rng=0).step(s_t, i_t, s_keep)
    assert np.allclose(a.u_seq, b.u_seq, atol=2e-3)


def test_first_step_is_never_changed_and_next_is_sent(model, cfg, state):
    s_t, i_t, s_keep = state
    stab = GraspStabilizer(_net(model, cfg, "float32"), cfg, rng=1)
    u_sent = np.array([0.3, -0.2, 1.0, 0.0])
    for _ in range(5):
        res = stab.step(s_t, i_t, s_keep, u_sent=u_sent)
        assert np.allclose(res.u_seq[0], u_sent, atol=1e-6)
        assert np.array_equal(res.u_next, res.u_seq[1])
        u_sent = res.u_next


def test_first_step_defaults_to_what_the_last_step_sent(model, cfg, state):
    s_t, i_t, s_keep = state
    stab = GraspStabilizer(_net(model, cfg, "float32"), cfg, rng=1)
    first = stab.step(s_t, i_t, s_keep)
    assert np.allclose(first.u_seq[0], 0.0)  # t = 0: the feedforward posture
    second = stab.step(s_t, i_t, s_keep)
    assert np.allclose(second.u_seq[0], first.u_next, atol=1e-6)


@settings(max_examples=25, deadline=None)
@given(
    shift=st.floats(-2.0, 2.0),
    scale=st.floats(0.0, 3.0),
    seed=st.integers(0, 2**16),
    sent=st.lists(st.floats(-5.0, 5.0), min_size=4, max_size=4),
)
def test_every_output_lies_within_limits_and_never_worse_than_the_start(shift, scale, seed, sent):
    from grasp_stabilizer.shared.contracts.config import build_config

    cfg = build_config()
    stab = GraspStabilizer(_net(_MODEL_CACHE.setdefault("m", random_model(cfg, 5)), cfg, "float32"), cfg, rng=seed)
    rng = np.random.default_rng(seed)
    s_keep = rng.uniform(0, 2, 13)
    s_t = s_keep * scale + shift
    i_t = rng.normal(9, 1, 8)
    for _ in range(2):
        res = stab.step(s_t, i_t, s_keep, u_sent=np.array(sent))
        assert res.u_seq.min() >= cfg.limits.u_min - 1e-6 and res.u_seq.max() <= cfg.limits.u_max + 1e-6
        assert res.l_opt <= res.l_opt_initial + 1e-6 * abs(res.l_opt_initial)


_MODEL_CACHE: dict = {}


def test_same_seed_same_result_different_seed_differs(model, cfg, state):
    s_t, i_t, s_keep = state

    def run(seed):
        stab = GraspStabilizer(_net(model, cfg, "float32"), cfg, rng=seed)
        return np.stack([stab.step(s_t, i_t, s_keep).u_seq for _ in range(3)])

    assert np.array_equal(run(11), run(11))
    assert not np.array_equal(run(11), run(12))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_state_raises_instead_of_commanding(model, cfg, state, bad):
    s_t, i_t, s_keep = state
    stab = GraspStabilizer(_net(model, cfg, "float32"), cfg)
    s_bad = s_t.copy()
    s_bad[3] = bad
    with pytest.raises(StabilizerInputError, match="s_t"):
        stab.step(s_bad, i_t, s_keep)
    i_bad = i_t.copy()
    i_bad[0] = bad
    with pytest.raises(StabilizerInputError, match="i_t"):
        stab.step(s_t, i_bad, s_keep)
    with pytest.raises(StabilizerInputError, match="shape"):
        stab.step(s_t[:5], i_t, s_keep)


def test_optimiser_improves_on_the_initial_candidates(model, cfg64, state):
    s_t, i_t, s_keep = state
    res = GraspStabilizer(_net(model, cfg64), cfg64, rng=0).step(s_t, i_t, s_keep)
    assert res.epochs_run == cfg64.stabilizer.c_epoch
    assert res.l_opt < res.l_opt_initial  # gradient steps found something better on a random model

"""The fused kernel (one compiled call per step, many hands per call) against the plain reference and
the numpy core, and the promise batching makes: a hand's commands are the same alone or in a batch."""

import numpy as np
import pytest

from grasp_stabilizer.services.optimizer.engine import fused
from grasp_stabilizer.services.optimizer.engine.batch import step_batch
from grasp_stabilizer.services.optimizer.engine.core import GraspStabilizer, StabilizerInputError
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.model.predictive_model import ModelHeader
from grasp_stabilizer.shared.model.torch_model import fold
from tests.conftest import random_model
from tests.unit.reference_stabilizer import reference_step

pytestmark = pytest.mark.skipif(not fused.available()[0], reason=f"fused kernel unavailable: {fused.available()[1]}")


@pytest.fixture(scope="module")
def model():
    return random_model(build_config(), seed=3)


_NETS: dict = {}


def _stab(model, cfg, seed=0):
    """A stabilizer on ``model`` (folded once per model and dtype: hands on one model share it, as in the service)."""
    k = (id(model), cfg.stabilizer.dtype)
    if k not in _NETS:
        _NETS[k] = (model, fold(model, ModelHeader.from_config(cfg), cfg.stabilizer.dtype))
    return GraspStabilizer(_NETS[k][1], cfg, rng=seed)


def _states(cfg, n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        s_keep = rng.uniform(0.2, 1.5, cfg.hand.contact_dim)
        out.append((s_keep + rng.normal(0, 0.15, cfg.hand.contact_dim), rng.normal(9.0, 0.3, cfg.hand.control_dim), s_keep))
    return out


def test_the_default_float32_stabilizer_runs_fused_and_numpy_when_asked(model, cfg):
    assert _stab(model, cfg).fused is not None
    assert _stab(model, build_config(overrides=["stabilizer.cpu_kernel=numpy"])).fused is None
    assert _stab(model, build_config(overrides=["stabilizer.dtype=float64"])).fused is None
    with pytest.raises(ValueError, match="cpu_kernel=fused cannot run.*float32"):
        _stab(model, build_config(overrides=["stabilizer.dtype=float64", "stabilizer.cpu_kernel=fused"]))


def test_fused_steps_match_the_autograd_reference(model, cfg, state):
    """Several steps, each fed the reference's own previous solution: float32 against float64. The
    loss agrees to float32 precision at every step; the sequence too, except where two candidates
    tie in L_opt to ~1e-7 (rounding picks either: the numpy core in float32 does the same)."""
    s_t, i_t, s_keep = state
    stab = _stab(model, cfg)
    cfg64 = build_config(overrides=["stabilizer.dtype=float64"])
    rng = np.random.default_rng(7)
    u_prev, u_sent = np.zeros((10, 4)), np.zeros(4)
    exact = 0
    for step in range(6):
        noise = stab.draw_noise()
        s = s_t + rng.normal(0, 0.05, 13)
        stab.u_prev = u_prev.copy()
        res = stab.step(s, i_t, s_keep, u_sent=u_sent, noise=noise)
        u_ref, l_ref, l0_ref = reference_step(model, cfg64, s, i_t, s_keep, u_prev, u_sent, noise)
        assert res.l_opt == pytest.approx(l_ref, rel=2e-6), f"step {step}"
        assert res.l_opt_initial == pytest.approx(l0_ref, rel=2e-6)
        dev = np.abs(res.u_seq - u_ref).max()
        assert dev < 1e-5 or abs(res.l_opt / l_ref - 1) < 1e-6, f"step {step}: u off by {dev} without a tie"
        exact += dev < 1e-5
        u_prev, u_sent = u_ref, u_ref[1]
    assert exact >= 4  # ties are the exception


@pytest.mark.parametrize("weight_per", ["element", "step"])
def test_fused_equals_the_numpy_core_in_float32(model, weight_per):
    a_cfg = build_config(overrides=[f"stabilizer.weight_per={weight_per}"])
    b_cfg = build_config(overrides=[f"stabilizer.weight_per={weight_per}", "stabilizer.cpu_kernel=numpy"])
    from grasp_stabilizer.services.optimizer.service.factory import make_controller

    net = fold(model, ModelHeader.from_config(a_cfg), "float32")
    a, b = make_controller("stabilizer", a_cfg, net, 4), make_controller("stabilizer", b_cfg, net, 4)
    assert a.fused is not None and b.fused is None
    for s_t, i_t, s_keep in _states(a_cfg, 6, seed=2):
        ra, rb = a.step(s_t, i_t, s_keep), b.step(s_t, i_t, s_keep)
        assert np.allclose(ra.u_seq, rb.u_seq, atol=1e-4)
        assert ra.l_opt == pytest.approx(rb.l_opt, rel=1e-4)
        assert ra.epochs_run == rb.epochs_run and ra.rows_evaluated == rb.rows_evaluated
        b.u_prev = a.u_prev.copy()  # keep the two on one trajectory (float32 rounding differs)


ALONE = ["stabilizer.stack_hands=false"]


def test_stacked_hands_get_their_commands_alone_to_float32_rounding(model, cfg):
    """Sixteen hands on identical inputs, stacked (every blocking the tuner may pick) against each
    hand alone. BLAS rounds a row differently beside other rows, so the results differ in the last
    bits: L_opt agrees to 1e-5 relative at every step, and the sequence to 1e-6 except where two
    candidates tie in L_opt to that rounding and the other one wins (then L_opt still agrees)."""
    fn = _stab(model, cfg).fused
    fs = _stab(model, cfg).fused_search
    assert fn is not None
    hands, trials, ties, checked = 16, 12, 0, 0
    for bl in (
        fused.Blocking(),
        fused.Blocking(per_call_init=4, per_call_line=4),
        fused.Blocking(per_call_init=2, per_call_line=8, stack_min=8),
    ):
        for trial in range(trials):
            args = fused._synthetic(fn, fs, hands, seed=trial)
            st = fused.search_hands(fn, fs, *args, bl)
            al = [fused.search_hands(fn, fs, *(a[h : h + 1] for a in args), fused.Blocking()) for h in range(hands)]
            for h in range(hands):
                checked += 1
                assert np.array_equal(st[3][h], al[h][3][0])  # the same epochs and rows
                assert abs(st[1][h] - al[h][1][0]) <= 1e-5 * abs(al[h][1][0]), (bl, trial, h)
                assert abs(st[2][h] - al[h][2][0]) <= 1e-5 * abs(al[h][2][0]), (bl, trial, h)
                if np.abs(st[0][h] - al[h][0][0]).max() > 1e-6:
                    ties += 1
    assert ties <= 0.02 * checked, f"{ties} of {checked} steps took another candidate"


def test_stacked_hands_through_step_batch_match_clones_stepped_alone(model, cfg):
    """The same through the controllers, on the service's path (inputs stacked, each hand's noise
    drawn from its own stream): each step, each hand's clone (the same plan, step and a copy of its
    random stream) stepped alone gives the batched hand's L_opt to 1e-5 relative."""
    import copy

    n, steps = 6, 5
    states = [_states(cfg, steps, seed=30 + h) for h in range(n)]
    ctrls = [_stab(model, cfg, seed=h) for h in range(n)]
    for k in range(steps):
        clones = []
        for c in ctrls:
            twin = _stab(model, cfg, seed=0)
            twin.u_prev, twin.step_index, twin.rng = c.u_prev.copy(), c.step_index, copy.deepcopy(c.rng)
            clones.append(twin)
        res = step_batch([(c, (*states[h][k], None)) for h, c in enumerate(ctrls)])
        for h, r in enumerate(res):
            alone = clones[h].step(*states[h][k])
            assert r.info.get("batch_hands") == n
            assert abs(r.l_opt - alone.l_opt) <= 1e-5 * abs(alone.l_opt), (h, k)
            assert clones[h].rng.bit_generator.state == ctrls[h].rng.bit_generator.state  # the same draws


def test_a_hand_gets_the_same_commands_alone_or_batched(model):
    """With ``stabilizer.stack_hands=false``: five hands, each its own seed and states, stepped
    together for several steps, against each stepped alone: bit-identical, whatever else shares the call."""
    cfg = build_config(overrides=ALONE)
    n, steps = 5, 6
    states = [_states(cfg, steps, seed=10 + h) for h in range(n)]
    alone = []
    for h in range(n):
        st = _stab(model, cfg, seed=h)
        alone.append([st.step(*states[h][k]).u_seq for k in range(steps)])
    ctrls = [_stab(model, cfg, seed=h) for h in range(n)]
    for k in range(steps):
        # a different subset shares each call: hand k % n sits this step out, then catches up alone
        skip = k % n
        batch = [h for h in range(n) if h != skip]
        res = step_batch([(ctrls[h], (*states[h][k], None)) for h in batch])
        for h, r in zip(batch, res):
            assert not isinstance(r, BaseException)
            assert r.info.get("batch_hands") == len(batch)
            assert np.array_equal(r.u_seq, alone[h][k]), f"hand {h} step {k}"
        (r,) = step_batch([(ctrls[skip], (*states[skip][k], None))])
        assert np.array_equal(r.u_seq, alone[skip][k])


@pytest.mark.parametrize("stacked", [False, True])
def test_a_refused_hand_in_a_batch_leaves_the_others_alone(model, stacked):
    """A hand whose state holds a NaN gets its error, before its random stream moves; the others get
    the commands they get alone (bit for bit unstacked; stacked, to float32 rounding)."""
    cfg = build_config(overrides=[] if stacked else ALONE)
    (good1, good2) = _states(cfg, 2, seed=5)
    bad = (np.full(13, np.nan), good1[1], good1[2])
    a, b, c = _stab(model, cfg, 1), _stab(model, cfg, 2), _stab(model, cfg, 3)
    out = step_batch([(a, (*good1, None)), (b, (*bad, None)), (c, (*good2, None))])
    assert isinstance(out[1], StabilizerInputError) and "s_t" in str(out[1])
    for r, (seed, good) in zip((out[0], out[2]), ((1, good1), (3, good2))):
        alone = _stab(model, cfg, seed).step(*good)
        if stacked:
            assert r.info["batch_hands"] == 2 and abs(r.l_opt - alone.l_opt) <= 1e-5 * abs(alone.l_opt)
        else:
            assert np.array_equal(r.u_seq, alone.u_seq)
    assert b.step_index == 0  # the refused hand's plan did not move
    assert b.rng.bit_generator.state == np.random.default_rng(2).bit_generator.state  # nor its random stream


def test_a_hand_the_kernel_refuses_is_named_and_the_others_searched_alone(model, cfg):
    """A non-finite previous solution passes the state checks but not the kernel's: the stacked call
    is refused, every hand of it is searched on its own with the noise it drew, and the broken one
    gets an error that says what is wrong."""
    (g1, g2) = _states(cfg, 2, seed=6)
    a, b = _stab(model, cfg, 1), _stab(model, cfg, 2)
    b.reset(np.full((cfg.model.horizon_T, cfg.hand.n_muscles), np.nan))
    b.step_index = 1
    out = step_batch([(a, (*g1, None)), (b, (*g2, np.zeros(cfg.hand.n_muscles)))])
    assert isinstance(out[1], StabilizerInputError) and "previous solution" in str(out[1])
    assert np.array_equal(out[0].u_seq, _stab(model, cfg, 1).step(*g1).u_seq)  # searched alone: bit for bit


def test_hands_on_different_models_are_grouped_per_model(model, cfg):
    other = random_model(cfg, seed=9)
    a, b = _stab(model, cfg, 0), _stab(other, cfg, 0)
    s = _states(cfg, 1, seed=3)[0]
    ra, rb = step_batch([(a, (*s, None)), (b, (*s, None))])
    assert np.array_equal(ra.u_seq, _stab(model, cfg, 0).step(*s).u_seq)
    assert np.array_equal(rb.u_seq, _stab(other, cfg, 0).step(*s).u_seq)
    assert "batch_hands" not in ra.info  # one hand per model: two calls


def test_a_diverged_model_stops_the_search_as_the_numpy_core_does(model, cfg):
    st = _stab(model, cfg)
    s_t, i_t, s_keep = _states(cfg, 1)[0]
    net = st.fused.net
    bad = type(net)(**{**net.__dict__, "out_c": np.full_like(net.out_c, np.inf)})
    st.use_model(bad)
    res = st.step(s_t, i_t, s_keep)
    assert res.epochs_run == 1  # no finite gradient: the search ends at once
    assert res.u_seq.min() >= cfg.limits.u_min and res.u_seq.max() <= cfg.limits.u_max


def test_the_adaptive_stabilizer_batched_keeps_its_window_and_target(model):
    """A subclass adds its work in the step's hooks: stepped in a batch it keeps its window, its
    model's errors and its risk-aware target, exactly as stepped alone (unstacked, to compare bits)."""
    cfg = build_config(overrides=ALONE)
    from grasp_stabilizer.services.optimizer.controllers.adaptive import AdaptiveStabilizer

    net = _stab(model, cfg).fused.net
    a, b = AdaptiveStabilizer(net, cfg, rng=3), AdaptiveStabilizer(net, cfg, rng=3)
    other = _stab(model, cfg, seed=8)
    assert a.fused is not None
    for s_t, i_t, s_keep in _states(cfg, 25, seed=4):
        ra = a.step(s_t, i_t, s_keep)
        rb, _ = step_batch([(b, (s_t, i_t, s_keep, None)), (other, (s_t, i_t, s_keep, None))])
        assert np.array_equal(ra.u_seq, rb.u_seq) and ra.info["target_offset_l1"] == rb.info["target_offset_l1"]
    assert len(b.history) == 25 and len(b.residuals) == 25 - cfg.model.horizon_T
    assert rb.info["target_offset_l1"] > 0  # the risk-aware target moved off s_keep

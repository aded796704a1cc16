"""Online adaptation: the fine-tune is validated on held-out recent steps and a worse one is never
kept; the risk-aware target has known answers; a swap keeps the running plan."""

from __future__ import annotations

import numpy as np
import pytest

from grasp_stabilizer.apps.pipeline import collect_search, synthetic_plant
from grasp_stabilizer.services.optimizer.controllers.adaptive import (
    AdaptiveStabilizer,
    risk_offset,
    risk_offset_bisection,
    risk_offset_newton,
)
from grasp_stabilizer.services.trainer.core import TrainingDataError, finetune, split_recent, train_model
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.model.dataset import Episode
from grasp_stabilizer.shared.model.predictive_model import ModelHeader
from grasp_stabilizer.shared.model.torch_model import fold
from tests.conftest import random_model


@pytest.fixture(scope="module")
def base_and_task():
    """A model trained on the static search of the synthetic hand, and a window of search while it hammers."""
    from grasp_stabilizer.services.sim_hand.synthetic import HammerTask, SyntheticHandDriver

    cfg = build_config(overrides=["train.epochs=20"])
    static = collect_search(cfg, synthetic_plant(cfg), 600, 150, seed=0)
    base = train_model(static, cfg).model
    hammering = collect_search(
        cfg, lambda seed, _: SyntheticHandDriver(task=HammerTask(), rate_hz=5.0, seed=seed), 200, 200, seed=5
    )
    return cfg, base, hammering[0]


def _state(model):
    return {k: v.clone() for k, v in model.state_dict().items()}


def test_a_fine_tune_on_the_task_is_kept_and_predicts_the_held_out_steps_better(base_and_task):
    cfg, base, window = base_and_task
    before = _state(base)
    res = finetune(base, window, cfg, seed=1)
    assert res.accepted and res.new_error < (1 - cfg.adapt.margin) * res.base_error
    assert res.n_holdout == cfg.adapt.holdout_steps - cfg.model.horizon_T
    after = base.state_dict()
    assert all(np.array_equal(before[k].numpy(), after[k].numpy()) for k in before)  # the base is never changed


@pytest.mark.parametrize("corruption", ["labels", "learning_rate"])
def test_a_corrupted_fine_tune_is_refused(base_and_task, corruption):
    """Training on garbage (the older steps' contact states replaced by noise), or with a learning
    rate that wrecks the weights, predicts the untouched held-out steps worse: it must not be kept."""
    cfg, base, window = base_and_task
    if corruption == "labels":
        rng = np.random.default_rng(0)
        s = window.s.copy()
        cut = len(s) - cfg.adapt.holdout_steps
        s[:cut] = rng.uniform(-5, 5, size=s[:cut].shape)
        window = Episode(s, window.i, window.u, {})
        res = finetune(base, window, cfg, seed=1, epochs=30, lr=3e-3)
    else:
        res = finetune(base, window, cfg, seed=1, lr=50.0)
    assert not res.accepted
    assert not (res.new_error < res.base_error)  # NaN or worse


def test_a_fine_tune_is_deterministic_for_a_seed(base_and_task):
    cfg, base, window = base_and_task
    a, b = finetune(base, window, cfg, seed=3), finetune(base, window, cfg, seed=3)
    assert a.new_error == b.new_error and a.base_error == b.base_error
    sa, sb = a.model.state_dict(), b.model.state_dict()
    assert all(np.array_equal(sa[k].numpy(), sb[k].numpy()) for k in sa)


def test_held_out_windows_never_touch_a_trained_on_step():
    cfg = build_config()
    n, hold, T = 120, 30, cfg.model.horizon_T
    t = np.arange(n, dtype=float)[:, None]
    ep = Episode(np.tile(t, (1, 13)), np.zeros((n, 8)), np.zeros((n, 4)))
    win, cut = split_recent(ep, T, hold)
    assert cut == n - hold
    assert win.x_train[:, 0].max() + T < cut <= win.x_test[:, 0].min()  # training windows end before the cut
    assert win.x_test[:, 0].max() + T == n - 1  # the newest window ends at the newest step
    with pytest.raises(TrainingDataError):
        split_recent(ep, T, 5)  # shorter than one window


def test_risk_offset_known_answers():
    c = 10.0
    assert np.allclose(risk_offset(np.zeros((20, 3)), c), 0.0, atol=1e-9)
    # errors of +-a, equally often: (mu + a) + c (mu - a) = 0 -> mu = a (c - 1) / (c + 1): aim above
    a = 0.2
    r = np.array([[a], [-a]] * 10)
    assert risk_offset(r, c)[0] == pytest.approx(a * (c - 1) / (c + 1), abs=1e-7)
    # a state that always comes 0.3 above the prediction: aim 0.3 lower, exactly
    assert risk_offset(np.full((10, 2), 0.3), c) == pytest.approx([-0.3, -0.3], abs=1e-7)
    # symmetric loss (c = 1): the mean error, negated
    r = np.random.default_rng(1).normal(0.1, 0.5, size=(500, 1))
    assert risk_offset(r, 1.0)[0] == pytest.approx(-r.mean(), abs=1e-6)


@pytest.mark.parametrize("c_loss", [1.0, 3.0, 10.0, 100.0])
def test_the_closed_form_risk_offset_is_the_bisections_minimiser(c_loss):
    """On residuals like the controller's (1000 x 13, skewed, with ties and a constant column), the
    closed form and a 60-step bisection agree to 1e-9, and the closed form's mu is the minimiser:
    the expected asymmetric loss is no lower a little to either side."""
    rng = np.random.default_rng(int(c_loss))
    r = np.concatenate(
        [
            rng.gamma(2.0, 0.05, (1000, 5)) - 0.08,
            rng.normal(0, 0.2, (1000, 6)),
            np.round(rng.normal(0, 1, (1000, 1)), 1),
            np.full((1000, 1), 0.25),
        ],
        axis=1,
    )
    mu = risk_offset(r, c_loss)
    assert mu == pytest.approx(risk_offset_bisection(r, c_loss, iters=60), abs=1e-9)
    # Newton's method, from nothing and from a nearby start (the controller's previous offset),
    # settling on its own: its fallback (the closed form) is not called
    from grasp_stabilizer.services.optimizer.controllers import adaptive

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(adaptive, "risk_offset", lambda *a: pytest.fail("Newton fell back to the closed form"))
        assert risk_offset_newton(r, c_loss) == pytest.approx(mu, abs=1e-9)
        assert risk_offset_newton(r, c_loss, mu + 0.05) == pytest.approx(mu, abs=1e-9)

    def expected(m):
        d = m + r
        return np.sum(np.where(d < 0, c_loss, 1.0) * d * d, axis=0)

    assert np.all(expected(mu) <= expected(mu + 1e-4)) and np.all(expected(mu) <= expected(mu - 1e-4))


def test_the_adaptive_step_time_includes_its_target(cfg, state, monkeypatch):
    """elapsed_ms runs from the start of the subclass's prepare (window, prediction error, target) to
    the end of its finish: a slow hook shows in the step's time."""
    import time

    from grasp_stabilizer.services.optimizer.controllers import adaptive

    s_t, i_t, s_keep = state
    net = fold(random_model(cfg, seed=2), ModelHeader.from_config(cfg), "float32")
    st = AdaptiveStabilizer(net, cfg, rng=0)
    real = adaptive.risk_offset_newton
    monkeypatch.setattr(adaptive, "risk_offset_newton", lambda r, c, m: (time.sleep(0.02), real(r, c, m))[1])  # a slow target
    for _ in range(cfg.model.horizon_T + 12):
        res = st.step(s_t, i_t, s_keep)
    assert res.info["target_offset_l1"] > 0 and res.elapsed_ms >= 20.0


def test_the_adaptive_stabilizer_swaps_models_without_restarting_its_plan(cfg, state):
    cfg = build_config(overrides=["adapt.min_steps=20", "adapt.every_steps=10"])
    net_a = fold(random_model(cfg, seed=1), ModelHeader.from_config(cfg), cfg.stabilizer.dtype)
    net_b = fold(random_model(cfg, seed=2), ModelHeader.from_config(cfg), cfg.stabilizer.dtype)
    ctrl = AdaptiveStabilizer(net_a, cfg, rng=0)
    assert ctrl.sc.c_min == ctrl.settings.c_min  # its own C_min, the paper's stays in cfg.stabilizer
    s_t, i_t, s_keep = state
    due = []
    for _ in range(25):
        ctrl.step(s_t, i_t, s_keep)
        due.append(ctrl.due())
    assert [k + 1 for k, d in enumerate(due) if d] == [20]  # after 20 steps, then every 10
    plan, index = ctrl.u_prev.copy(), ctrl.step_index
    ctrl.use_model(net_b)
    assert np.array_equal(ctrl.u_prev, plan) and ctrl.step_index == index and ctrl.net is net_b
    s, i, u = ctrl.window()
    assert len(s) == len(i) == len(u) == 25
    assert len(ctrl.residuals) == 25 - cfg.model.horizon_T
    # a constant state with a model that predicts otherwise: the target moved off s_keep
    assert np.abs(ctrl.offset).sum() > 0


def test_the_trainer_serves_fine_tunes_keeps_the_better_and_refuses_bad_windows(base_and_task, tmp_path):
    """``train/finetune`` on the in-memory bus: an honest window gives a stored, servable version
    (never "latest"); a window of the wrong width or with NaN is refused naming the problem."""
    import threading

    from grasp_stabilizer.services.trainer.node import TrainerNode
    from grasp_stabilizer.shared.contracts.msgs import FinetuneRequest, ModelQuery
    from grasp_stabilizer.shared.model.predictive_model import FoldedNetwork
    from grasp_stabilizer.shared.model.torch_model import save_model
    from grasp_stabilizer.shared.runtime.bus import InMemoryBus

    cfg, base, window = base_and_task
    cfg = cfg.model_copy(update={"data_dir": str(tmp_path)})
    bus = InMemoryBus()
    node = TrainerNode(bus, cfg, threading.Event())
    save_model(node.models / "base.safetensors", base, ModelHeader.from_config(cfg, version="base"))
    req = dict(base_version="base", s=window.s.tolist(), i=window.i.tolist(), u=window.u.tolist(), seed=1)
    rep = bus.query("train/finetune", FinetuneRequest(**req))
    assert rep.ok and rep.accepted and rep.new_error < rep.base_error and rep.version.startswith("base+a")
    FoldedNetwork.load(rep.artifact, cfg)  # a valid artifact of the hand's dims
    assert bus.query("model/get", ModelQuery(version=rep.version)).ok
    assert bus.query("model/get", ModelQuery(version="latest")).version == "base"  # a fine-tune is one optimizer's
    # a fine-tune of the fine-tune: its base comes from the trainer's store too
    assert bus.query("train/finetune", FinetuneRequest(**{**req, "base_version": rep.version})).ok
    bad = bus.query("train/finetune", FinetuneRequest(**{**req, "s": [row[:5] for row in req["s"]]}))
    assert not bad.ok and "dims" in bad.error
    assert not bus.query("train/finetune", FinetuneRequest(**{**req, "base_version": "nope"})).ok
    node.close()

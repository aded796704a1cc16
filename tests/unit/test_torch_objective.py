"""The optimiser on a torch device: the same objective, gradient and choices as the numpy core
(checked on torch's CPU device here; the compute box runs the same code on CUDA)."""

import numpy as np
import pytest

from grasp_stabilizer.services.optimizer.engine.core import GraspStabilizer, LOptObjective
from grasp_stabilizer.services.optimizer.engine.torch_objective import TorchLOptObjective, resolve_device
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.model.predictive_model import ModelHeader
from grasp_stabilizer.shared.model.torch_model import fold
from tests.conftest import random_model

pytest.importorskip("torch")


def _net(cfg, dtype):
    return fold(random_model(cfg), ModelHeader.from_config(cfg), dtype)


def test_same_losses_and_gradients_as_the_numpy_core():
    cfg = build_config()
    net = _net(cfg, "float64")
    rng = np.random.default_rng(1)
    s, i, keep = rng.uniform(0.2, 1.5, 13), rng.uniform(5, 12, 8), rng.uniform(0.2, 1.5, 13)
    U = rng.uniform(-0.5, 2.0, (26, 40))
    a, b = LOptObjective(net, 10, 0.1, 0.1, 26), TorchLOptObjective(net, 10, 0.1, 0.1, 26, "cpu")
    for obj in (a, b):
        obj.begin_step(s, i, keep, np.zeros(4), -0.5, 2.0)
    np.testing.assert_allclose(b.evaluate(U), a.evaluate(U), rtol=1e-10, atol=1e-10)
    for k in (0, 7, 25):
        np.testing.assert_allclose(b.gradient(k), a.gradient(k), rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize("name", ["stabilizer", "mppi"])
def test_every_model_based_controller_makes_the_same_choices_on_a_torch_device(name):
    from grasp_stabilizer.services.optimizer.service.factory import make_controller

    cfg_np = build_config(overrides=['stabilizer.dtype="float64"', 'stabilizer.device="numpy"'])
    cfg_t = build_config(overrides=['stabilizer.dtype="float64"', 'stabilizer.device="cpu"'])
    net = _net(cfg_np, "float64")
    a, b = make_controller(name, cfg_np, net, seed=3), make_controller(name, cfg_t, net, seed=3)
    # the objective comes from the one factory: stabilizer.device reaches MPPI too
    assert type(a.objective).__name__ == "LOptObjective" and type(b.objective).__name__ == "TorchLOptObjective"
    assert GraspStabilizer(net, cfg_np, rng=3).device == "numpy"
    rng = np.random.default_rng(2)
    keep = rng.uniform(0.2, 1.5, 13)
    for _ in range(4):
        s, i = keep + rng.normal(0, 0.1, 13), rng.uniform(5, 12, 8)
        ra, rb = a.step(s, i, keep), b.step(s, i, keep)
        np.testing.assert_allclose(rb.u_seq, ra.u_seq, atol=1e-9)
        assert rb.l_opt == pytest.approx(ra.l_opt, rel=1e-9)


def test_device_choice():
    assert resolve_device("numpy") == "numpy"
    import torch

    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "numpy")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            resolve_device("cuda")
    with pytest.raises(ValueError, match="not a torch device"):
        resolve_device("warp-drive")


def test_per_step_weight_is_the_plain_loss_with_its_gradient_on_both_devices():
    """``stabilizer.weight_per = "step"`` (the paper's w_i per time step): a step whose summed
    deviation from s_keep is negative is weighted C_loss as a whole; numpy and torch agree, and the
    gradient is the loss's (finite differences, away from a step's sign change)."""
    cfg = build_config()
    net = _net(cfg, "float64")
    rng = np.random.default_rng(4)
    s, i, keep = rng.uniform(0.2, 1.5, 13), rng.uniform(5, 12, 8), rng.uniform(0.2, 1.5, 13)
    U = rng.uniform(-0.5, 2.0, (8, 40))
    a = LOptObjective(net, 10, 0.1, 0.1, 81, weight_per="step")
    b = TorchLOptObjective(net, 10, 0.1, 0.1, 81, "cpu", weight_per="step")
    for obj in (a, b):
        obj.begin_step(s, i, keep, np.zeros(4), -0.5, 2.0)
    pred = net.predict(s, i, U.reshape(8, 10, 4))  # (8, T, 13)
    d = pred - keep
    w = np.where(d.sum(axis=2, keepdims=True) < 0, 10.0, 1.0)
    uu = U.reshape(8, 10, 4)
    want = (
        (w * d * d).sum(axis=(1, 2)) / 10 + 0.1 * (uu * uu).sum(axis=(1, 2)) + 0.1 * (np.diff(uu, axis=1) ** 2).sum(axis=(1, 2))
    )
    np.testing.assert_allclose(a.evaluate(U), want, rtol=1e-10)
    np.testing.assert_allclose(b.evaluate(U), want, rtol=1e-10)
    assert not np.allclose(LOptObjective(net, 10, 0.1, 0.1, 8).evaluate(U), want)  # per element is another loss
    u = U[0]
    a.evaluate(u[None].copy())
    g = a.gradient(0).copy()
    b.evaluate(u[None].copy())
    np.testing.assert_allclose(b.gradient(0), g, rtol=1e-9, atol=1e-10)
    eps = 1e-6
    E = np.eye(40) * eps
    fd = (a.evaluate(u + E) - a.evaluate(u - E)) / (2 * eps)
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="weight_per"):
        LOptObjective(net, 10, 0.1, 0.1, 8, weight_per="vector")


def test_hands_on_a_torch_device_are_searched_together_and_match_the_numpy_core():
    """Five hands on the torch objective (torch's CPU device, float64) stepped in one batched pass
    (torch_search) against each hand alone on the numpy core: the same commands to 1e-9, and the
    batch really was one pass."""
    from grasp_stabilizer.services.optimizer.engine.batch import step_batch

    cfg_np = build_config(overrides=['stabilizer.dtype="float64"', 'stabilizer.device="numpy"'])
    cfg_t = build_config(overrides=['stabilizer.dtype="float64"', 'stabilizer.device="cpu"'])
    net = _net(cfg_np, "float64")
    from grasp_stabilizer.services.optimizer.service.factory import make_controller

    n = 5
    alone = [make_controller("stabilizer", cfg_np, net, seed=h) for h in range(n)]
    batched = [make_controller("stabilizer", cfg_t, net, seed=h) for h in range(n)]
    assert all(c.torch_batch for c in batched)
    rng = np.random.default_rng(4)
    keep = [rng.uniform(0.2, 1.5, 13) for _ in range(n)]
    for _ in range(4):
        states = [(keep[h] + rng.normal(0, 0.1, 13), rng.uniform(5, 12, 8), keep[h]) for h in range(n)]
        res = step_batch([(c, (*states[h], None)) for h, c in enumerate(batched)])
        for h, r in enumerate(res):
            ref = alone[h].step(*states[h])
            assert not isinstance(r, BaseException) and r.info.get("batch_hands") == n
            np.testing.assert_allclose(r.u_seq, ref.u_seq, atol=1e-9)
            assert r.l_opt == pytest.approx(ref.l_opt, rel=1e-9) and r.epochs_run == ref.epochs_run
            assert r.rows_evaluated == ref.rows_evaluated

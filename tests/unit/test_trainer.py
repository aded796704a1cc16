"""Training: windows, the split by time block, and learning the synthetic plant."""

import numpy as np
import pytest

from grasp_stabilizer.apps.pipeline import collect_search, synthetic_plant
from grasp_stabilizer.services.trainer.core import TrainingDataError, make_windows, resolve_device, split_labels, train_model
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.model.dataset import Episode


def _episode(n, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n, dtype=float)[:, None]
    return Episode(s=np.tile(t, (1, 13)), i=rng.normal(size=(n, 8)), u=np.tile(t, (1, 4)) + 0.5)


def test_windows_line_up_state_command_and_future():
    cfg = build_config()
    win = make_windows([_episode(300)], cfg)
    x, y = win.x_train[0], win.y_train[0]
    t0 = x[0]  # s_t is the step index in this fake episode
    assert np.allclose(x[21:].reshape(10, 4), (t0 + np.arange(10))[:, None] + 0.5)  # u[t..t+T-1]
    assert np.allclose(y.reshape(10, 13), (t0 + np.arange(1, 11))[:, None])  # s[t+1..t+T]
    assert np.allclose(win.y_test_hold.reshape(-1, 10, 13)[:, 0, 0], win.x_test[:, 0])


def test_split_is_by_time_block_without_leakage():
    cfg = build_config()
    ep = _episode(1000)
    win = make_windows([ep], cfg)
    train_steps = set(np.concatenate([win.x_train[:, 0] + k for k in range(11)]).astype(int))
    test_steps = set(np.concatenate([win.x_test[:, 0] + k for k in range(11)]).astype(int))
    assert not train_steps & test_steps  # no step is seen by both splits
    labels = split_labels(1000, 50, 0.8)
    assert labels.mean() == pytest.approx(0.8)


def test_too_short_data_is_an_error_naming_the_problem():
    cfg = build_config()
    with pytest.raises(TrainingDataError, match="too short"):
        make_windows([_episode(12)], cfg)
    bad = Episode(s=np.zeros((100, 12)), i=np.zeros((100, 8)), u=np.zeros((100, 4)))
    with pytest.raises(TrainingDataError, match="dims"):
        make_windows([bad], cfg)
    with pytest.raises(ValueError, match="non-finite"):
        Episode(s=np.full((5, 13), np.nan), i=np.zeros((5, 8)), u=np.zeros((5, 4)))


def test_training_beats_predicting_no_change():
    cfg = build_config(overrides=["train.epochs=40"])
    episodes = collect_search(cfg, synthetic_plant(cfg), 900, 180, seed=0)
    seen = []
    res = train_model(episodes, cfg, progress=lambda e, n, tr, te: seen.append(e))
    assert seen == list(range(1, 41))
    assert len(res.test_loss) == len(res.train_loss) == 40
    assert res.test_loss[-1] < 0.6 * res.hold_test_loss
    assert res.test_loss[-1] < res.test_loss[0]


def test_cuda_request_without_cuda_is_refused():
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    assert resolve_device("auto") == "cpu"
    with pytest.raises(ValueError, match="CUDA"):
        resolve_device("cuda")

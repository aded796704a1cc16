"""Shared fixtures: small models at the paper's sizes, built without training."""

from __future__ import annotations

import numpy as np
import pytest

from grasp_stabilizer.shared.config import Config, build_config


@pytest.fixture
def cfg() -> Config:
    return build_config()


@pytest.fixture
def cfg64() -> Config:
    return build_config(overrides=["stabilizer.dtype=float64"])


def random_model(cfg: Config, seed: int = 0):
    """A torch PredictiveModel at cfg's sizes with non-trivial normalisation and BN statistics."""
    import torch

    from grasp_stabilizer.shared.torch_model import PredictiveModel

    torch.manual_seed(seed)
    model = PredictiveModel.from_config(cfg)
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(200, cfg.model_input_dim, generator=g) * 0.5 + 1.0
    y = torch.rand(200, cfg.model_output_dim, generator=g) * 2.0
    model.set_normalisation(x, y)
    model.train()
    with torch.no_grad():
        for _ in range(5):
            model(torch.randn(50, cfg.model_input_dim, generator=g) + 1.0)
    return model.eval()


@pytest.fixture
def state(cfg: Config):
    rng = np.random.default_rng(42)
    s_keep = rng.uniform(0.2, 1.5, cfg.hand.contact_dim)
    s_t = s_keep + rng.normal(0, 0.1, cfg.hand.contact_dim)
    i_t = rng.normal(9.0, 0.3, cfg.hand.control_dim)
    return s_t, i_t, s_keep

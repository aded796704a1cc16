"""``bench train``: training at the paper's settings on synthetic-plant search data."""

from __future__ import annotations

from typing import Any

from grasp_stabilizer.shared.contracts.config import Config


def bench_train(cfg: Config, seed: int = 0, progress: Any = None) -> dict[str, Any]:
    """Train at the paper's settings on synthetic-plant search data; returns the time and losses."""
    from grasp_stabilizer.apps.pipeline import collect_search, synthetic_plant
    from grasp_stabilizer.services.trainer.core import train_model

    episodes = collect_search(cfg, synthetic_plant(cfg), cfg.search.steps, 180, seed)
    res = train_model(episodes, cfg, progress=progress)
    return {
        "seconds": res.seconds,
        "device": res.device,
        "samples": cfg.search.steps,
        "train_windows": res.n_train,
        "test_windows": res.n_test,
        "epochs": cfg.train.epochs,
        "batch_size": cfg.train.batch_size,
        "final_train_loss": res.train_loss[-1],
        "final_test_loss": res.test_loss[-1],
        "hold_test_loss": res.hold_test_loss,
    }

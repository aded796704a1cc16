"""The cache of datasets and models, keyed by everything a trained model depends on."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

from grasp_stabilizer.lab.experiment.plan import CACHE_FORMAT, TASK_MODES, TASK_SEARCH_FORMAT
from grasp_stabilizer.shared.contracts.config import Config


# --- the cache of datasets and models -------------------------------------------------------------
def cache_key(
    cfg: Config,
    task: str,
    tool: dict[str, float],
    mode: str,
    search_seed: int,
    episodes: int,
    episode_steps: int,
    train_seed: int,
    epochs: int | None,
) -> str:
    """A digest of everything a trained model depends on: the resolved tool, the search, the data's
    size and seeds, the hand, limits, model and training configuration, and the simulated physics
    itself (:func:`physics_digest`: the hand model, the task code, MuJoCo's version)."""
    from grasp_stabilizer.services.sim_hand.scene import physics_digest, tool_params

    tp = tool_params(task, **tool).model_dump()  # type: ignore[arg-type]
    material = {
        "format": CACHE_FORMAT,
        "physics": physics_digest(cfg.sim_hand.hand),
        "hand_settings": cfg.hands.get(cfg.sim_hand.hand, {}),
        "task": task,
        "tool": tp,
        "mode": mode,
        "search_seed": search_seed,
        "episodes": episodes,
        "episode_steps": episode_steps,
        "train_seed": train_seed,
        "epochs": epochs or cfg.train.epochs,
        "cfg": {k: getattr(cfg, k).model_dump(mode="json") for k in ("hand", "limits", "model", "search", "train", "control")},
    }
    # the sensors' rate is how the hand is read while it is used, not how the model's data were
    # recorded (at the control rate, as always): a model serves either
    material["cfg"]["control"].pop("sensor_rate_hz", None)
    if mode in TASK_MODES:
        # a search during the task fills its rows over several recordings (TASK_SEARCH_MAX_RECORDINGS)
        material["task_search"] = TASK_SEARCH_FORMAT
    return hashlib.sha256(json.dumps(material, sort_keys=True).encode()).hexdigest()[:16]


class ModelCache:
    """``index.json`` beside the services' data: cache key -> datasets, model version, curves."""

    def __init__(self, root: str | Path):
        self.path = Path(root) / "experiment-cache.json"
        self.entries: dict[str, Any] = json.loads(self.path.read_text()) if self.path.exists() else {}

    def get(self, k: str) -> dict[str, Any] | None:
        return self.entries.get(k)

    def put(self, k: str, entry: dict[str, Any]) -> None:
        self.entries[k] = entry
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.entries, indent=1))
        os.replace(tmp, self.path)  # atomic: an interrupted run never leaves half an index

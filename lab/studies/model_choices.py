"""Two choices of the model, settled by held-out prediction error (one process, MuJoCo hand, no bus):

* the command window's alignment: a dataset row t holds ``u[t]``, the command in effect from t to
  t+1; the model's window is ``u[t..t+T-1]``. Trained one step later or earlier instead?
* the loss's units: training minimises MSE on standardised outputs; the paper's ``L_origin`` is
  MSE in model units. Trained on model units instead?

    python -m grasp_stabilizer.lab.studies.model_choices [--task hammer] [--epochs 300] [--seed 0]

Data: 900 steps of static Variable Search plus search during the task motion (as the adaptive
model's); held out: two more episodes during the motion and one static episode, never trained on.
Prints ``L_origin`` (model units^2) of each variant on both.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from grasp_stabilizer.apps.pipeline import collect_search, collect_task_search, mujoco_plant
from grasp_stabilizer.lab import seeds
from grasp_stabilizer.services.sim_hand.scene import tool_params
from grasp_stabilizer.services.trainer.core import train_model
from grasp_stabilizer.shared.contracts.config import Config, build_config
from grasp_stabilizer.shared.model.dataset import Episode
from grasp_stabilizer.shared.model.predictive_model import ModelHeader
from grasp_stabilizer.shared.model.torch_model import fold


def during_task(cfg: Config, task: str, episodes: int, steps: int, seed: int) -> list[Episode]:
    """Search while the task motion runs, in the task range; an episode ends when the tool is let go."""
    return collect_task_search(cfg, task, tool_params(task), episodes, steps, seed)


def shifted(eps: list[Episode], k: int) -> list[Episode]:
    """Each row's command replaced by the one k steps later (k < 0: earlier)."""
    if k == 0:
        return eps
    return [Episode(e.s[:-k], e.i[:-k], e.u[k:], {}) if k > 0 else Episode(e.s[-k:], e.i[-k:], e.u[:k], {}) for e in eps]


def held_out_error(net, eps: list[Episode], T: int) -> float:  # type: ignore[no-untyped-def]
    errs = [
        np.mean((net.predict(e.s[t], e.i[t], e.u[t : t + T]) - e.s[t + 1 : t + T + 1]) ** 2)
        for e in eps
        for t in range(len(e) - T)
    ]
    return float(np.mean(errs))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="hammer")
    ap.add_argument("--epochs", type=int, default=300)
    ap.add_argument(
        "--seed", type=int, default=0, help="Another set of seeds for every recording (0: the set docs/adaptive.md quotes)."
    )
    a = ap.parse_args()
    base = 10 * a.seed
    try:  # a study chooses settings: never on the seeds the pages report
        seeds.refuse_reported(1000 * base, 1000 * (base + 10), f"--seed {a.seed}")
    except seeds.SeedRangeError as err:
        ap.error(str(err))
    cfg = build_config(overrides={"train.epochs": a.epochs})
    T = cfg.model.horizon_T
    static = collect_search(cfg, mujoco_plant(cfg, a.task, tool_params(a.task)), 900, 180, seed=base)
    task = during_task(cfg, a.task, 5, 180, seed=base)
    hold_task = during_task(cfg, a.task, 2, 180, seed=base + 7)
    hold_static = collect_search(cfg, mujoco_plant(cfg, a.task, tool_params(a.task)), 180, 180, seed=base + 9)
    print(
        f"data: static {sum(map(len, static))} steps, during the task {sum(map(len, task))}; held out: task {sum(map(len, hold_task))}, static {sum(map(len, hold_static))}"
    )
    header = ModelHeader.from_config(cfg)
    out = {}
    for name, k in (("u as recorded (u[t] in effect t -> t+1)", 0), ("u one step later", 1), ("u one step earlier", -1)):
        net = fold(train_model(shifted(static + task, k), cfg).model, header)
        out[name] = (held_out_error(net, shifted(hold_task, k), T), held_out_error(net, shifted(hold_static, k), T))
        print(f"{name:<42} held-out L_origin: task {out[name][0]:.5f}  static {out[name][1]:.5f}", flush=True)
    from grasp_stabilizer.shared.model import torch_model as tm

    standardise = tm.PredictiveModel.set_normalisation

    def model_units(self, x, y, min_std=1e-3):  # type: ignore[no-untyped-def]
        standardise(self, x, y, min_std)  # inputs stay standardised; outputs in model units, as L_origin
        self.out_mean.zero_()
        self.out_std.fill_(1.0)

    tm.PredictiveModel.set_normalisation = model_units  # type: ignore[method-assign]
    net = fold(train_model(static + task, cfg).model, header)
    name = "loss in model units (L_origin itself)"
    out[name] = (held_out_error(net, hold_task, T), held_out_error(net, hold_static, T))
    print(f"{name:<42} held-out L_origin: task {out[name][0]:.5f}  static {out[name][1]:.5f}")
    print(json.dumps({k: {"task": v[0], "static": v[1]} for k, v in out.items()}))


if __name__ == "__main__":
    main()

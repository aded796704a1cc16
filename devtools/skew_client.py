"""The lab's side of a skew run: collect, train and run one stabilized trial over a running system,
with whichever release is on the path (the skew run starts it under the compute side's release,
as a lab upgrades its client with its compute box). It uses only calls every release since 0.1.0
has, and prints one JSON line of what happened. Not installed; run by devtools/skew_test.py."""

from __future__ import annotations

import json
import sys

import numpy as np

from grasp_stabilizer.apps.system import SystemClient
from grasp_stabilizer.shared.contracts.config import build_config


def main() -> None:
    spec = json.loads(sys.argv[1])
    cfg = build_config(overrides=spec["overrides"])
    client = SystemClient(cfg)
    try:
        client.wait_up(timeout_s=spec["up_timeout_s"])
        ds = client.collect(spec["search_steps"], seed=spec["seed"], dataset_id=spec["dataset_id"])
        version = client.train([ds], epochs=spec["epochs"])
        client.wait_model(version)
        tr = client.trial(spec["trial_steps"], "optimizer", seed=spec["seed"] + 1)
        status = client.control(op="status")
        lim = cfg.limits
        out = {
            "release": getattr(sys.modules.get("grasp_stabilizer.shared.contracts.release"), "RELEASE", "0.1.0"),
            "model_version": version,
            "model_versions": sorted(tr.model_versions),
            "steps": len(tr.steps),
            "command_steps_ok": bool(tr.command_steps_ok),
            "released_at_s": tr.truth.get("released_at_s"),
            "slide_p95_mm": float(np.percentile(np.abs(tr.tool_slide_mm), 95)) if len(tr.tool_slide_mm) else None,
            "u_within_limits": bool(tr.u.min() >= lim.u_min - 1e-9 and tr.u.max() <= lim.u_max + 1e-9),
            "hand_io_counters": dict(status.counters),
            "client_counters": client.bus.counters(),
        }
    finally:
        client.close()
    print("SKEW " + json.dumps(out), flush=True)


if __name__ == "__main__":
    main()

"""`grasp-stabilizer demo`'s story at a small size, every service its own process: the trainer
works beside the hand (the next search, the trials that need no new model), yet each trial runs
over the model it names: the paper's stabilizer over the first model, though the motion-aware one
is trained and announced meanwhile."""

from __future__ import annotations

from grasp_stabilizer.apps.system import run_demo
from grasp_stabilizer.shared.contracts.config import build_config


def test_the_demo_tells_its_story_with_each_trial_over_its_own_model(tmp_path):
    cfg = build_config(
        overrides=[
            f"data_dir={tmp_path / 'data'}",
            "train.split_block_steps=20",
            "search.task_episodes=1",
            "bus.hand_id=demo-test",
        ]
    )
    lines: list[str] = []
    out = run_demo(
        cfg,
        episodes=2,
        episode_steps=120,
        trial_seconds=3.0,
        epochs=3,
        log=lines.append,
        log_dir=tmp_path / "logs",
        pre_roll_s=1.0,
    )
    assert set(out["conditions"]) == {"none", "stabilizer", "adaptive", "anticipatory"}
    versions = (out["model_version"], out["task_model_version"], out["plan_model_version"])
    assert len(set(versions)) == 3, versions
    assert out["task_datasets"] and out["plan_datasets"] and not set(out["task_datasets"]) & set(out["plan_datasets"])
    # the stabilizer ran while the motion-aware model trained: only its own model steered it
    assert out["model_versions_used"] == [out["model_version"]]
    # the adaptive one over the task model (and its fine-tunes), never the others
    used = set(out["adaptive_model_versions"])
    assert out["task_model_version"] in used and not used & {out["model_version"], out["plan_model_version"]}
    for name, row in out["conditions"].items():
        assert row["commands_named_their_step"], name
        assert row["mean_tension_n"] > 0, name
    text = "\n".join(lines)
    assert "demo over the bus" in text and "motion-aware model" in text

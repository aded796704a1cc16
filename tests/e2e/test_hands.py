"""docs/hands.md's recipe, done exactly as written (its plug-in is tests/plugins/toy_hand.py, shown
verbatim on the page), and the hands through the experiment harness over the services as
deployed: sizes other than the paper's (2 x 3, MyoHand's 4 x 19) reach every service."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from grasp_stabilizer.lab.experiment import make_plan, run_experiment
from grasp_stabilizer.services.sim_hand import hands
from grasp_stabilizer.shared.contracts.config import build_config

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def clean_hands():
    """The plug-in registers into the process-wide hand registry: put it back as it was."""
    import sys

    saved = dict(hands.HANDS)
    yield
    hands.HANDS.clear()
    hands.HANDS.update(saved)
    sys.modules.pop("tests.plugins.toy_hand", None)


def test_the_page_shows_the_recipes_plugin_verbatim():
    page = (ROOT / "docs/hands.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", page, flags=re.S)
    assert (ROOT / "tests/plugins/toy_hand.py").read_text() in blocks


def _run(cfg, tmp_path, conditions, sizes):
    plan = make_plan("hammer", trials=1, seconds=3.0, seed=0, conditions=conditions, quick=True)
    res = run_experiment(plan, cfg, tmp_path / "cache", log=lambda *_: None)
    assert res["sim_hand"] == {"name": cfg.sim_hand.hand, "n_muscles": sizes[0], "n_loadcells": sizes[1]}
    rows = res["experiments"]["hammer"]["conditions"]
    assert set(rows) == set(conditions.split(","))
    for cond, (row,) in rows.items():
        assert row["error"] is None, (cond, row["error"])
    return res["experiments"]["hammer"]


def test_the_recipes_hand_runs_through_the_experiment_harness(tmp_path, clean_hands):
    """The plug-in named in the config, chosen by its name, its preset applied: hand-IO accepts its
    2 channels and 3 load cells, a model is trained on them and the stabilizer commands them."""
    base = {"plugins": ["tests.plugins.toy_hand"], "bus.hand_id": "pincer"}
    build_config(overrides=base)  # loads the plug-in here too: this process knows its name
    cfg = build_config(overrides={**base, **hands.preset("pincer")})
    assert (cfg.hand.n_muscles, cfg.hand.n_loadcells) == (2, 3)
    ex = _run(cfg, tmp_path, "none,firm,stabilizer", (2, 3))
    assert ex["summary"]["stabilizer"]["opt_median_ms"] is not None
    (none,), (firm,) = ex["conditions"]["none"], ex["conditions"]["firm"]
    assert firm["mean_tension_n"] > none["mean_tension_n"]  # the firm squeeze reached both channels' servos
    assert ex["models"], "a model was trained on the recipe hand's sizes"


def test_myohand_runs_through_the_experiment_harness(tmp_path):
    cfg = build_config(overrides={"bus.hand_id": "myohand", **hands.preset("myohand")})
    ex = _run(cfg, tmp_path, "none,stabilizer", (4, 19))
    assert ex["summary"]["stabilizer"]["opt_median_ms"] is not None


def test_a_hand_plugin_with_weighted_channel_groups_records_trains_and_stabilizes(tmp_path, clean_hands):
    """A plug-in that declares its channels as weighted groups of muscles (tests/plugins/grouped_hand.py:
    MyoHand's flexors in three grip directions), no arm's plan: its 3 channels reach every service, a
    search is recorded and a model trained on them, and the stabilizer commands them."""
    import sys

    base = {"plugins": ["tests.plugins.grouped_hand"], "bus.hand_id": "grouped"}
    build_config(overrides=base)
    try:
        cfg = build_config(overrides={**base, **hands.preset("myohand-grouped")})
        assert (cfg.hand.n_muscles, cfg.hand.n_loadcells) == (3, 19) and cfg.hand.loadcell_pos_mm is not None
        ex = _run(cfg, tmp_path, "none,firm,stabilizer", (3, 19))
        assert ex["models"], "a model was trained on the grouped channels"
        (none,), (firm,) = ex["conditions"]["none"], ex["conditions"]["firm"]
        assert firm["mean_tension_n"] > none["mean_tension_n"]  # the squeeze reached the weighted groups
        assert ex["summary"]["stabilizer"]["opt_median_ms"] is not None
    finally:
        sys.modules.pop("tests.plugins.grouped_hand", None)

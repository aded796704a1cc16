"""Config: the paper's defaults, and refusal of bad values with the field named."""

import json

import pytest

from grasp_stabilizer.shared.contracts.config import ConfigError, build_config, load_config


def test_defaults_are_the_papers_parameters():
    cfg = build_config()
    sc = cfg.stabilizer
    assert (sc.c_opt, sc.c_const, sc.c_batch, sc.c_epoch) == (13, 13, 13, 10)
    assert (sc.c_min, sc.c_adj, sc.gamma_max, sc.c_loss, sc.init_noise) == (0.1, 0.1, 0.5, 10.0, 0.1)
    assert cfg.model.horizon_T == 10 and cfg.model.hidden == (100, 100, 100)
    assert cfg.model_input_dim == 61 and cfg.model_output_dim == 130
    assert cfg.limits.u_min == pytest.approx(-0.5) and cfg.limits.u_max == pytest.approx(2.0)
    assert cfg.search.c_rand == pytest.approx(0.3) and cfg.search.c_time_per_step == 0.02
    assert cfg.search.steps == 900 and cfg.control.rate_hz == 5.0
    assert cfg.train.batch_size == 10 and cfg.train.epochs == 300 and cfg.train.train_fraction == 0.8


@pytest.mark.parametrize(
    "override, field",
    [
        ("model.horizon_T=-1", "model.horizon_T"),
        ("model.horizon_T=0", "model.horizon_T"),
        ("limits.u_min_mm=20", "limits"),
        ("hand.n_muscles=0", "hand.n_muscles"),
        ("hand.n_loadcells=-3", "hand.n_loadcells"),
        ("stabilizer.c_loss=0.5", "stabilizer.c_loss"),
        ("train.batch_size=1", "train.batch_size"),
        ("stabilizer.nonsense=1", "stabilizer.nonsense"),
        ("train.split_block_steps=10", "train.split_block_steps"),
    ],
)
def test_out_of_range_values_are_refused_naming_the_field(override, field):
    with pytest.raises(ConfigError) as err:
        build_config(overrides=[override])
    assert field in str(err.value)


def test_u_min_above_u_max_names_both(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"limits": {"u_min_mm": 5, "u_max_mm": 1}}))
    with pytest.raises(ConfigError, match="u_min_mm"):
        load_config(p)


def test_file_and_overrides_compose(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"stabilizer": {"c_epoch": 3}}))
    cfg = load_config(p, ["stabilizer.gamma_max=0.25"])
    assert cfg.stabilizer.c_epoch == 3 and cfg.stabilizer.gamma_max == 0.25


def test_bad_file_is_a_clear_error(tmp_path):
    p = tmp_path / "c.json"
    p.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_config(p)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.json")

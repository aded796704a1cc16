"""A controller carries its own settings: a model in its file, validated from its own config section
(``controllers.<name>``), refused with the field named, printed by ``config``; settings that
moved are refused under their old names, with the new name in the message."""

from __future__ import annotations

import subprocess
import sys

import pytest

from grasp_stabilizer.services.optimizer.service.factory import make_controller
from grasp_stabilizer.shared.contracts import controllers
from grasp_stabilizer.shared.contracts.config import ConfigError, build_config


def test_a_controller_reads_its_own_section_with_its_defaults():
    st = controllers.settings_for(build_config(), "mppi")
    assert (st.samples, st.iters) == (40, 4)
    st = controllers.settings_for(build_config(overrides=["controllers.mppi.samples=12"]), "mppi")
    assert st.samples == 12 and st.iters == 4
    firm = make_controller("firm", build_config(overrides={"controllers.firm.squeeze_mm": 2.5}), None)
    assert firm.step(None, None, None).u_next.tolist() == [-0.25] * 4


def test_an_ablation_shares_its_parents_section():
    cfg = build_config(overrides={"controllers.anticipatory.margin": 0.1})
    assert controllers.get("anticipatory-noreflex").settings_section == "anticipatory"
    assert controllers.settings_for(cfg, "anticipatory-noreflex").margin == 0.1


def test_a_bad_value_is_refused_with_its_field_named():
    cfg = build_config(overrides=["controllers.mppi.samples=0"])  # light processes check names only
    with pytest.raises(ConfigError, match=r"controllers\.mppi\.samples: Input should be greater than or equal to 1"):
        controllers.settings_for(cfg, "mppi")
    with pytest.raises(ConfigError, match=r"controllers\.mppi\.sample: Extra inputs"):
        controllers.check_sections(build_config(overrides=["controllers.mppi.sample=3"]), validate=True)


def test_a_section_must_name_a_controller():
    with pytest.raises(ConfigError, match=r"controllers\.mpi: no such controller"):
        build_config(overrides=["controllers.mpi.samples=3"])


@pytest.mark.parametrize(
    ("old", "new"),
    [
        ("baselines.firm_squeeze_mm=3", "controllers.firm.squeeze_mm"),
        ("baselines.mppi_lambda=0.3", "controllers.mppi.temperature"),
        ("anticipation.margin=0.1", "controllers.anticipatory.margin"),
        ("scheduled.lead_s=1", "controllers.scheduled.lead_s"),
        ("adapt.c_min=0.1", "controllers.adaptive.c_min"),
    ],
)
def test_a_moved_setting_is_refused_under_its_old_name_with_the_new_one(old, new):
    with pytest.raises(ConfigError, match=rf"{old.split('=')[0]} is now {new}"):
        build_config(overrides=[old])
    with pytest.raises(ConfigError, match=rf"is now {new}"):  # in a config file's tree as well
        key, _, val = old.partition("=")
        sec, field = key.split(".")
        build_config({sec: {field: float(val)}})


def test_the_light_side_checks_a_section_without_importing_the_controller():
    code = (
        "import sys; from grasp_stabilizer.shared.contracts.config import build_config; "
        "build_config(overrides=['controllers.mppi.samples=0']); "
        "bad = [m for m in sys.modules if m.startswith('grasp_stabilizer.services.optimizer')]; print(bad); sys.exit(1 if bad else 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_config_prints_every_controllers_settings_with_defaults():
    from typer.testing import CliRunner

    from grasp_stabilizer.apps.cli import app

    res = CliRunner().invoke(app, ["config", "--set", "controllers.firm.squeeze_mm=2.5"])
    assert res.exit_code == 0, res.output
    import json

    out = json.loads(res.output)["controllers"]
    assert out["firm"] == {"squeeze_mm": 2.5}
    assert out["mppi"]["samples"] == 40 and "slew_mm_per_s" in out["anticipatory"]

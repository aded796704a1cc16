"""The command line: benchmark output, config errors."""

import json
import subprocess
import sys


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True, timeout=300)


def test_bench_optimizer_writes_its_figures(tmp_path):
    out = tmp_path / "b.json"
    r = _cli("bench", "optimizer", "--steps", "30", "--json", str(out))
    assert r.returncode == 0, r.stderr
    data = json.loads(out.read_text())
    for key in ("median_ms", "p99_ms", "flop_limit_ms", "params"):
        assert key in data
    assert data["params"]["c_epoch"] == 10 and data["threads"] == 1
    assert 0 < data["flop_limit_ms"] < data["median_ms"]


def test_bad_config_value_exits_with_the_field_named():
    r = _cli("config", "--set", "model.horizon_T=-1")
    assert r.returncode == 2
    assert "model.horizon_T" in r.stderr

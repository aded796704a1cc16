"""The robot side stays light: the shared contracts import no torch, mujoco or rerun."""

import subprocess
import sys


def test_shared_contracts_import_no_heavy_dependency():
    code = (
        "import sys; import grasp_stabilizer.shared, grasp_stabilizer.shared.contracts.config, grasp_stabilizer.shared.contracts.units, grasp_stabilizer.shared.model.losses, grasp_stabilizer.shared.contracts.sensing, "
        "grasp_stabilizer.shared.model.dataset, grasp_stabilizer.shared.model.predictive_model, grasp_stabilizer.services.search_collector.core; "
        "heavy = [m for m in ('torch', 'mujoco', 'rerun') if m in sys.modules]; "
        "print(heavy); sys.exit(1 if heavy else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr

"""Controllers are found where they live: each file declares its ``CONTROLLER`` and the registry
reads it from the source without importing the file (so knowing the names loads no engine)."""

from __future__ import annotations

import importlib
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

from grasp_stabilizer.shared.contracts import controllers
from grasp_stabilizer.shared.contracts.controllers import ControllerSpec, DeclarationError, declared_in_source
from tests.conftest import SOURCE_TREE

pytestmark = pytest.mark.xdist_group(SOURCE_TREE)  # reads or writes the source tree while it runs (tests/conftest.py)


def test_a_declaration_is_read_from_the_source_with_known_answers():
    src = """
import numpy as np
CONTROLLER = ControllerSpec(name="x", impl="X", summary="s", needs_model=False, conditions={"x": None}, order=5)
OTHER = ControllerSpec(name="ignored", impl="Y", summary="not a declaration")
"""
    (spec,) = declared_in_source(src)
    assert spec == ControllerSpec(name="x", impl="X", summary="s", needs_model=False, conditions={"x": None}, order=5)
    assert controllers.qualified(spec, "pkg.mod").impl == "pkg.mod:X"
    two = declared_in_source('CONTROLLERS = (ControllerSpec("a", "A", "s"), ControllerSpec("b", "m:B", "s"))')
    assert [s.name for s in two] == ["a", "b"] and controllers.qualified(two[1], "pkg").impl == "m:B"
    with pytest.raises(DeclarationError, match="literals only"):
        declared_in_source('CONTROLLER = ControllerSpec(name=NAME, impl="X", summary="s")')
    with pytest.raises(DeclarationError, match="ControllerSpec"):
        declared_in_source('CONTROLLER = dict(name="x")')


def test_every_shipped_controller_file_declares_what_it_builds():
    """What the registry read from each file is what the file itself says when it is imported,
    and names a class the file (or the module it names) really has."""
    pkg = importlib.import_module(controllers.IN_TREE)
    seen = set()
    for info in pkgutil.iter_modules(pkg.__path__):
        mod = importlib.import_module(f"{controllers.IN_TREE}.{info.name}")
        decl = getattr(mod, "CONTROLLERS", None) or (mod.CONTROLLER,)
        for spec in decl:
            q = controllers.qualified(spec, mod.__name__)
            assert controllers.get(spec.name) == q, spec.name
            m, _, cls = q.impl.partition(":")
            assert callable(getattr(importlib.import_module(m), cls)), q.impl
            seen.add(spec.name)
    assert seen == set(controllers.REGISTRY)  # nothing registered from anywhere else
    assert [s.order for s in controllers.REGISTRY.values()] == sorted(s.order for s in controllers.REGISTRY.values())


def test_knowing_the_controllers_imports_no_engine():
    code = (
        "import sys\n"
        "from grasp_stabilizer.shared.contracts import controllers, msgs\n"
        "assert 'anticipatory' in controllers.REGISTRY and controllers.frontier() == 'firm'\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('numba', 'torch', 'scipy') or '.optimizer.' in m]\n"
        "print(bad)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout


def test_an_unknown_algorithm_is_refused_with_the_known_names():
    from grasp_stabilizer.shared.contracts.msgs import OptimizerControl

    with pytest.raises(ValueError, match=r"unknown algorithm 'nope'; registered: feedforward, stabilizer, adaptive"):
        OptimizerControl(op="start", algorithm="nope")


def test_no_central_list_of_controllers():
    """The registry's own file names no controller: each is declared in its own file."""
    src = Path(controllers.__file__).read_text()
    named = [s.name for s in controllers.REGISTRY.values() if f'"{s.name}"' in src or f"'{s.name}'" in src]
    assert not named, f"named in {controllers.__file__}: {named}"

"""The floors of the house, checked by walking every import (lazy ones too): the product
(shared/, services/, apps/) never imports the lab (lab/) or the test rigs (devtools/); within
shared/, the contracts import nothing of the bus runtime, the model or the hand side, and every
room imports only the rooms below it."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.conftest import SOURCE_TREE

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.xdist_group(SOURCE_TREE)  # reads or writes the source tree while it runs (tests/conftest.py)
PKG = "grasp_stabilizer"
#: top-level folder -> its import name
TREES = {
    "shared": f"{PKG}.shared",
    "services": f"{PKG}.services",
    "apps": f"{PKG}.apps",
    "lab": f"{PKG}.lab",
    "devtools": "devtools",
}
PRODUCT = (f"{PKG}.shared", f"{PKG}.services", f"{PKG}.apps")
#: shared/'s rooms, each with the rooms it may import (besides itself)
ROOMS = {
    "contracts": set(),
    "runtime": {"contracts"},
    "model": {"contracts"},
    "hand": {"contracts", "runtime"},
    "monitor": {"contracts", "model"},
}


def _modules() -> dict[str, Path]:
    out = {}
    for d, name in TREES.items():
        for p in (ROOT / d).rglob("*.py"):
            parts = [x for x in p.relative_to(ROOT / d).with_suffix("").parts if x != "__init__"]
            out[".".join([name, *parts])] = p
    return out


def _imports() -> dict[str, set[str]]:
    mods = _modules()
    graph: dict[str, set[str]] = {}
    for name, path in mods.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                deps.add(node.module)
                deps.update(f"{node.module}.{a.name}" for a in node.names)
        graph[name] = {d for d in deps if d.startswith((PKG + ".", "devtools"))}
    return graph


def test_the_product_never_imports_the_lab_or_the_rigs():
    bad = [
        f"{m} -> {d}"
        for m, deps in _imports().items()
        if m.startswith(PRODUCT)
        for d in deps
        if d.startswith((f"{PKG}.lab", "devtools"))
    ]
    assert not bad, bad


def test_shared_rooms_import_only_the_rooms_below():
    bad = []
    for m, deps in _imports().items():
        if not m.startswith(f"{PKG}.shared."):
            continue
        room = m.split(".")[2]
        assert room in ROOMS, f"{m}: shared/ holds only the rooms {sorted(ROOMS)}"
        for d in deps:
            if d.startswith(f"{PKG}.shared."):
                other = d.split(".")[2]
                if other != room and other not in ROOMS[room]:
                    bad.append(f"{m} -> {d}")
            elif not d.startswith(f"{PKG}.shared"):
                bad.append(f"{m} -> {d} (shared/ imports no service, app or lab)")
    assert not bad, bad


def test_shared_is_in_rooms():
    loose = sorted(p.name for p in (ROOT / "shared").glob("*.py") if p.name not in ("__init__.py", "monitor.py"))
    assert not loose, f"modules outside a room: {loose}"
    assert {p.name for p in (ROOT / "shared").iterdir() if p.is_dir() and p.name != "__pycache__"} == set(ROOMS) - {"monitor"}

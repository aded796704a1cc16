"""The package's shape, checked by walking its imports (every import, lazy ones too): no cycles,
no service importing another or an app, the contracts in shared/ importing no service, and
services/ holding the five services only."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.conftest import SOURCE_TREE

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.xdist_group(SOURCE_TREE)  # reads or writes the source tree while it runs (tests/conftest.py)
PKG = "grasp_stabilizer"
DIRS = {"shared": "shared", "services": "services", "apps": "apps"}
SERVICES = {"hand_io", "optimizer", "search_collector", "sim_hand", "trainer"}


def _modules() -> dict[str, Path]:
    out = {}
    for sub, d in DIRS.items():
        for p in (ROOT / d).rglob("*.py"):
            rel = p.relative_to(ROOT / d).with_suffix("")
            parts = [x for x in rel.parts if x != "__init__"]
            out[".".join([PKG, sub, *parts])] = p
    return out


def _imports(mods: dict[str, Path]) -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for name, path in mods.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            for t in targets:
                assert t.split(".")[0] not in ("shared", "services", "apps"), f"{name} imports {t!r}: use {PKG}.{t}"
                while t and t not in mods:
                    t = t.rpartition(".")[0]
                if t and t != name and t.startswith(PKG + "."):
                    deps.add(t)
        graph[name] = deps
    return graph


def test_no_import_cycles():
    graph = _imports(_modules())
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for d in sorted(graph[n]):
            if d.rsplit(".", 1)[0] == n or n.startswith(d + "."):
                continue  # a package and its own modules
            if state.get(d) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(d) :] + [d]))
            if d not in state:
                visit(d)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)


def test_services_import_no_other_service_and_no_app_and_shared_imports_neither():
    for name, deps in _imports(_modules()).items():
        parts = name.split(".")
        for d in deps:
            dp = d.split(".")
            if parts[1] == "shared":
                assert dp[1] == "shared", f"{name} (a contract) imports {d}"
            if parts[1] == "services" and len(parts) > 2:
                assert dp[1] != "apps", f"{name} imports the app {d}"
                if dp[1] == "services" and len(dp) > 2:
                    assert dp[2] == parts[2], f"service {parts[2]} imports service {dp[2]} ({name} -> {d})"


def test_services_holds_the_five_services_only():
    entries = {p.name for p in (ROOT / "services").iterdir() if p.name != "__pycache__"}
    assert entries == SERVICES | {"__init__.py"}, entries - SERVICES
    for s in SERVICES:  # each: a core or the service's own modules, a node (the optimizer's in its service/ room), and a __main__
        d = ROOT / "services" / s
        assert ((d / "node.py").exists() or (d / "service" / "node.py").exists()) and (d / "__main__.py").exists(), s


def test_the_results_page_and_the_cli_name_no_condition_and_no_tool():
    """Conditions, tools and each task's holding rule come from the registries and the results;
    the study's claims (lab/experiment/claims.py) and choices (study.py) are the places that name
    them, so a plug-in's condition or task gets the same tables, plots and help."""
    import re

    from grasp_stabilizer.services.sim_hand import tasks
    from grasp_stabilizer.shared.contracts import controllers

    names = [*controllers.conditions(), *tasks.names()]
    root = Path(__file__).resolve().parents[2]
    found = []
    cli = [p.relative_to(root).as_posix() for p in sorted((root / "apps" / "cli").glob("*.py"))]
    assert cli, "apps/cli/ has no modules"
    for rel in (
        "lab/experiment/report.py",
        "lab/experiment/figures.py",
        "lab/experiment/run.py",
        "lab/experiment/tables.py",
        "lab/experiment/plots.py",
        "lab/experiment/side_runs.py",
        "lab/experiment/plan.py",
        "lab/experiment/fitting.py",
        "lab/experiment/heldout.py",
        *cli,
        "lab/cli.py",
        "lab/bench_cli.py",
    ):
        src = (root / rel).read_text()
        for name in names:
            for m in re.finditer(rf"""["']{re.escape(name)}[:"']""", src):
                found.append(f"{rel}:{src.count(chr(10), 0, m.start()) + 1}: {name}")
    assert not found, found

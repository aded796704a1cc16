"""The docs hold as written: the README stays a front door, every relative link and image resolves,
and every `grasp-stabilizer` command and `make` target the README and the docs show exists, with
the options they give it (checked on the CLI itself, as far as its --help)."""

from __future__ import annotations

import functools
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import SOURCE_TREE

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.xdist_group(SOURCE_TREE)  # reads or writes the source tree while it runs (tests/conftest.py)
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"```[a-z]*\n(.*?)```", re.S)


def _code_lines(text: str) -> list[str]:
    """Every line of the page's code blocks and inline code, continuation lines joined."""
    lines = []
    for block in FENCE.findall(text):
        lines += block.replace("\\\n", " ").splitlines()
    lines += re.findall(r"`([^`\n]+)`", FENCE.sub("", text))
    return lines


def test_the_readme_is_a_front_door():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    assert "make demo" in text and "make test" in text
    # it links to the pages that hold the detail
    for page in ("docs/results.md", "docs/bridge.md", "docs/deploy.md", "docs/monitoring.md", "docs/anticipation.md"):
        assert f"]({page})" in text, page


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_relative_link_and_image_resolves(page):
    missing = []
    for target in LINK.findall(page.read_text()):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
            continue  # a URL, or an anchor within the page
        path = target.split("#", 1)[0]
        if not (page.parent / path).exists():
            missing.append(target)
    assert not missing, f"{page.name}: {missing}"


def _cli_invocations() -> list[tuple[str, list[str]]]:
    """Every ``grasp-stabilizer ...`` the pages show: (page, its words), one per command of a line
    (split at ``&&``, ``;`` and ``|``; a ``#`` comment dropped; ``...`` standing for the connection
    options skipped). The bare name alone (the application id) is not a command."""
    out = []
    for page in PAGES:
        for line in _code_lines(page.read_text()):
            for part in re.split(r"&&|;|\|", line.split(" #", 1)[0]):
                m = re.search(r"(?:^|[\s(])(?:\.venv/bin/)?grasp-stabilizer\s+(.*)$", part)
                if not m:
                    continue
                try:
                    words = shlex.split(m.group(1))
                except ValueError:  # an unbalanced quote in prose: take the words as they are
                    words = m.group(1).split()
                words = [w for w in words if w != "..."]
                if words:
                    out.append((page.name, words))
    return out


INVOCATIONS = _cli_invocations()


def test_the_docs_show_commands():
    assert len(INVOCATIONS) >= 10


@pytest.mark.parametrize("page,words", INVOCATIONS, ids=lambda v: v if isinstance(v, str) else " ".join(v)[:60])
def test_every_command_the_docs_show_exists_with_its_options(page, words):
    from typer.main import get_command

    from grasp_stabilizer.apps.cli import app

    cmd = get_command(app)
    path = []
    rest = list(words)
    while hasattr(cmd, "commands") and rest and rest[0] in cmd.commands:
        path.append(rest[0])
        cmd = cmd.commands[rest.pop(0)]
    assert not hasattr(cmd, "commands"), f"{page}: `grasp-stabilizer {' '.join(words)}` names no command"
    if cmd.context_settings.get("ignore_unknown_options"):
        return  # a command that hands its options on (deploy-test): its own --help lists them
    known = {o for p in cmd.params for o in (*p.opts, *p.secondary_opts)}
    given = {w.split("=", 1)[0] for w in rest if w.startswith("--")}
    assert given <= known, f"{page}: `grasp-stabilizer {' '.join(path)}` has no option(s) {sorted(given - known)}"
    code, out = _help(tuple(path))
    assert code == 0 and "Usage" in out, out[-500:]


@functools.lru_cache(maxsize=None)
def _help(path: tuple[str, ...]) -> tuple[int, str]:
    """``grasp-stabilizer PATH --help`` as a user runs it (once per command)."""
    r = subprocess.run(
        [sys.executable, "-m", "grasp_stabilizer.apps.cli", *path, "--help"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    return r.returncode, r.stdout + r.stderr


def _make_targets() -> list[tuple[str, str]]:
    out = []
    for page in PAGES:
        for line in _code_lines(page.read_text()):
            for t in re.findall(r"(?:^|[\s;])make ([a-z][a-z-]*)", line):
                out.append((page.name, t))
    return sorted(set(out))


@pytest.mark.parametrize("page,target", _make_targets())
def test_every_make_target_the_docs_show_exists(page, target):
    r = subprocess.run(["make", "-n", target], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0, f"{page}: make {target}: {r.stderr}"


# a file named in a docstring, a comment or a page: a repository path, or a bare page name such as design.md
_NAMED = re.compile(
    r"(?<![\w./-])((?:docs|shared|services|apps|lab|devtools|tests|examples|deploy|\.ci)/[\w./-]*\w\.(?:md|py|json|json5|yml|yaml|sh|toml|png)"
    r"|[A-Za-z][\w-]*\.md)(?![\w/])"
)


def _sources() -> list[Path]:
    files = [*PAGES]
    for top in ("apps", "services", "shared", "lab", "devtools", "tests", "examples", "deploy"):
        files += sorted((ROOT / top).rglob("*.py"))
    return [f for f in files if "__pycache__" not in f.parts]


def test_every_file_a_docstring_or_page_names_exists():
    """A docstring that cites a page outside the repository (one that was never in it) is a dead
    end for a reader: every path or page name in the code and the docs resolves here."""
    pages = {p.name for p in ROOT.rglob("*.md") if ".venv" not in p.parts and "runs" not in p.parts}
    missing = []
    for f in _sources():
        for m in _NAMED.finditer(f.read_text()):
            name = m.group(1).rstrip(".")
            if "/" in name:
                # relative to the repository, or (a page's link) to the page's folder
                ok = (ROOT / name).exists() or (f.parent / name).exists() or "*" in name
            elif f.suffix == ".py" and not name[:-3].isupper():
                continue  # in code a lower-case page name is as often a file it writes (a test's page) as one it cites
            else:
                ok = name in pages
            if not ok:
                missing.append(f"{f.relative_to(ROOT)}: {name}")
    assert not missing, "\n".join(sorted(set(missing)))

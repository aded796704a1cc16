"""Every message type's fields, as a committed snapshot per schema version (``schemas.json``).

A message's fields are its contract with every release that reads it. The snapshot holds each
version a type has had; :func:`check` compares the types in the code with it and says what
changed without a version bump, and whether each minor step only added optional fields (the
rule in :mod:`grasp_stabilizer.shared.contracts.codec`). ``make contracts-snapshot`` records a
new version after a bump, and refuses to rewrite a version that is already recorded.

A field's spec is its JSON schema (pydantic's, references resolved) without the words
(descriptions, titles) and without the default's value: changing those does not change what a
reader accepts. Whether the field may be left out is part of the spec.

The specs are pydantic's rendering, so a pydantic release that renders a schema differently
changes them with no message changed: the `dev` extra (the tests' environment) holds pydantic
to one minor, and after raising it ``--write --rebaseline`` records the current specs under the versions they
have (the diff of schemas.json then shows the rendering alone changed; review it as such).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from grasp_stabilizer.shared.contracts.msgs import ALL_MESSAGES, Message

#: The committed snapshot, beside this module (package data).
SNAPSHOT = Path(__file__).with_name("schemas.json")
_WORDS = {"description", "title", "default", "examples"}


def _resolve(node: Any, defs: dict[str, Any]) -> Any:
    if isinstance(node, dict):
        if "$ref" in node:
            return _resolve(defs[node["$ref"].rsplit("/", 1)[-1]], defs)
        out = {}
        for k, v in sorted(node.items()):
            if k == "properties" and isinstance(v, dict):  # field names, not schema words: all kept
                out[k] = {name: _resolve(f, defs) for name, f in sorted(v.items())}
            elif k not in _WORDS:
                out[k] = _resolve(v, defs)
        return out
    if isinstance(node, list):
        return [_resolve(v, defs) for v in node]
    return node


def spec(cls: type[Message]) -> dict[str, Any]:
    """What a reader of ``cls`` accepts: ``{"fields": {name: json schema}, "required": [names]}``."""
    js = cls.model_json_schema(mode="validation")
    defs = js.get("$defs", {})
    fields = {name: _resolve(f, defs) for name, f in sorted(js.get("properties", {}).items())}
    return {"fields": fields, "required": sorted(js.get("required", []))}


def load(path: Path = SNAPSHOT) -> dict[str, dict[str, Any]]:
    """The snapshot: ``{"<name>/<major>": {"<minor>": spec}}``."""
    return json.loads(path.read_text()) if path.exists() else {}


def _diff(old: dict[str, Any], new: dict[str, Any]) -> str:
    o, n = old["fields"], new["fields"]
    parts = []
    if added := sorted(set(n) - set(o)):
        parts.append(f"added {', '.join(added)}")
    if removed := sorted(set(o) - set(n)):
        parts.append(f"removed {', '.join(removed)}")
    if changed := sorted(k for k in set(o) & set(n) if o[k] != n[k]):
        parts.append(f"changed {', '.join(changed)}")
    if old["required"] != new["required"]:
        parts.append(f"required {old['required']} -> {new['required']}")
    return "; ".join(parts) or "no field changed"


def minor_step_problem(old: dict[str, Any], new: dict[str, Any]) -> str | None:
    """Why ``new`` is not a minor step from ``old`` (only optional fields added), or None."""
    o, n = old["fields"], new["fields"]
    if set(o) - set(n) or any(o[k] != n[k] for k in o) or old["required"] != new["required"]:
        return _diff(old, new)
    if not set(n) - set(o):
        return "nothing was added"
    return None


def check(classes: tuple[type[Message], ...] = ALL_MESSAGES, snapshot: dict | None = None) -> list[str]:
    """Every way ``classes`` and the snapshot disagree, one line each (empty: they agree)."""
    snap = load() if snapshot is None else snapshot
    bump = "bump MINOR (an optional field added) or the major in SCHEMA (anything else), then run make contracts-snapshot"
    problems = []
    for cls in classes:
        versions = snap.get(cls.SCHEMA, {})
        have = spec(cls)
        rec = versions.get(str(cls.MINOR))
        if rec is None:
            problems.append(f"{cls.SCHEMA}.{cls.MINOR} ({cls.__name__}) is not in the snapshot: run make contracts-snapshot")
        elif rec != have:
            problems.append(
                f"{cls.SCHEMA}.{cls.MINOR} ({cls.__name__}) changed without a version bump ({_diff(rec, have)}): {bump}"
            )
        minors = sorted(int(m) for m in versions)
        if minors and minors != list(range(minors[-1] + 1)):
            problems.append(f"{cls.SCHEMA}: the snapshot's minors {minors} do not run 0, 1, 2 ...")
        if minors and minors[-1] > cls.MINOR:
            problems.append(
                f"{cls.SCHEMA}: the snapshot records .{minors[-1]}, the code says .{cls.MINOR} (a version never goes back)"
            )
        for m in minors[1:]:
            if (m - 1) in minors and (why := minor_step_problem(versions[str(m - 1)], versions[str(m)])):
                problems.append(f"{cls.SCHEMA}.{m} is not a minor step from .{m - 1} ({why}): that change needs a new major")
    return problems


def record(
    classes: tuple[type[Message], ...] = ALL_MESSAGES, snapshot: dict | None = None, rebaseline: bool = False
) -> dict[str, dict[str, Any]]:
    """The snapshot with every type's current version added; raises ValueError if a recorded
    version would change, or if the result breaks the rule. ``rebaseline``: the current versions'
    specs are rewritten (a new rendering of unchanged messages, see the module's docstring)."""
    snap = json.loads(json.dumps(load() if snapshot is None else snapshot))
    for cls in classes:
        versions = snap.setdefault(cls.SCHEMA, {})
        have, rec = spec(cls), versions.get(str(cls.MINOR))
        if rec is not None and rec != have and not rebaseline:
            raise ValueError(f"{cls.SCHEMA}.{cls.MINOR} is recorded with other fields ({_diff(rec, have)}): bump its version")
        versions[str(cls.MINOR)] = have
    if problems := check(classes, snap):
        raise ValueError("\n".join(problems))
    return snap


def main() -> None:
    """``python -m grasp_stabilizer.shared.contracts.schemas [--write [--rebaseline]]``: check, or record new versions."""
    import sys

    if "--write" in sys.argv[1:]:
        try:
            snap = record(rebaseline="--rebaseline" in sys.argv[1:])
        except ValueError as err:
            sys.exit(f"not written:\n{err}")
        SNAPSHOT.write_text(json.dumps(snap, indent=1, sort_keys=True) + "\n")
        print(f"{SNAPSHOT}: {sum(len(v) for v in snap.values())} versions of {len(snap)} message types")
        return
    problems = check()
    print("\n".join(problems) or f"every message type matches {SNAPSHOT.name}")
    sys.exit(1 if problems else 0)


if __name__ == "__main__":
    main()

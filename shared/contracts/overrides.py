"""The tree a config is validated from: a mapping plus ``section.field=value`` overrides (strings,
or a mapping of dotted keys), with settings that moved refused under their old names (the new name
in the message). :func:`grasp_stabilizer.shared.contracts.config.build_config` validates it."""

from __future__ import annotations

import json
from typing import Any, Mapping, Sequence

from grasp_stabilizer.shared.contracts.errors import ConfigError


def parse_value(text: str) -> Any:
    """Parse an override value as JSON when it is JSON (numbers, bools, lists), else as a string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


#: Settings that moved: the old dotted name -> the new one (refused under the old name, with the
#: new one in the message). A whole old section maps by its prefix.
MOVED: dict[str, str] = {
    "baselines.firm_squeeze_mm": "controllers.firm.squeeze_mm",
    "baselines.reactive_kp": "controllers.reactive.kp",
    "baselines.reactive_ki": "controllers.reactive.ki",
    "baselines.mppi_samples": "controllers.mppi.samples",
    "baselines.mppi_iters": "controllers.mppi.iters",
    "baselines.mppi_lambda": "controllers.mppi.temperature",
    "baselines.mppi_sigma": "controllers.mppi.sigma",
    "adapt.robust_target": "controllers.adaptive.robust_target",
    "adapt.residual_steps": "controllers.adaptive.residual_steps",
    "adapt.c_min": "controllers.adaptive.c_min",
    "anticipation.": "controllers.anticipatory.",
    "scheduled.": "controllers.scheduled.",
}


def moved_settings(tree: Mapping[str, Any]) -> list[str]:
    """The moved settings that ``tree`` still names, as "old -> new" (leaf keys only)."""
    out = []

    def walk(node: Mapping[str, Any], prefix: str) -> None:
        for k, v in node.items():
            key = f"{prefix}{k}"
            if isinstance(v, Mapping) and v and key not in MOVED:
                walk(v, key + ".")
                continue
            new = MOVED.get(key) or next(
                (n + key[len(o) :] for o, n in MOVED.items() if o.endswith(".") and key.startswith(o)), None
            )
            if new is not None:
                out.append(f"{key} is now {new}")

    walk(tree, "")
    return out


def set_dotted(tree: dict[str, Any], dotted: str, value: Any) -> None:
    """``value`` set at the dotted key of ``tree``, its sections made on the way."""
    keys = dotted.split(".")
    node = tree
    for k in keys[:-1]:
        child = node.setdefault(k, {})
        if not isinstance(child, dict):
            raise ConfigError(f"invalid configuration: {dotted}: {k} is not a section")
        node = child
    node[keys[-1]] = value


def config_tree(data: Mapping[str, Any] | None = None, overrides: Sequence[str] | Mapping[str, Any] = ()) -> dict[str, Any]:
    """``data`` (copied) with ``overrides`` set at their dotted keys (``"stabilizer.c_epoch=5"`` or a
    dict); :class:`ConfigError` for an override that is not ``section.field=value`` or a setting
    that moved."""
    tree: dict[str, Any] = json.loads(json.dumps(dict(data or {})))  # deep copy, plain types
    items = overrides.items() if isinstance(overrides, Mapping) else None
    if items is None:
        pairs = []
        for ov in overrides:
            if "=" not in ov:
                raise ConfigError(f"invalid configuration: override {ov!r} is not section.field=value")
            key, _, val = ov.partition("=")
            pairs.append((key.strip(), parse_value(val.strip())))
        items = pairs
    for key, val in items:
        set_dotted(tree, key, val)
    moved = moved_settings(tree)
    if moved:
        raise ConfigError("invalid configuration: moved settings: " + "; ".join(moved))
    return tree

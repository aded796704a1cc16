"""The controller registry: every controller the optimizer service can run, registered once.

What else knows about controllers is derived from here: the names ``OptimizerControl.algorithm``
accepts, the experiment's conditions (a controller may give several, e.g. the stabilizer over a
model from Variable or from Constant Search), the plots' colours and the CLI's help. The
implementation lives in the optimizer service and is imported only there (``impl``), so the
registry is light: hand-IO and the clients read it without importing numpy-heavy code or torch.

Controllers are found where they live, as tasks and hands are: each file of
``services/optimizer/controllers/`` (:data:`IN_TREE`) declares its own ``CONTROLLER =
ControllerSpec(...)`` (or ``CONTROLLERS = (...)`` for several), and the registry reads it from
the file's source (its keywords are literals) without importing the file, so knowing the names
loads no engine. A plug-in module named in the config's ``plugins`` does the same (it is imported,
in every process at start, and its ``CONTROLLER``/``CONTROLLERS`` registered). ``impl`` and
``settings`` name a class of the file itself (``"Firm"``) or any ``"module:Class"``.

A controller's settings are the config's ``controllers.<name>`` section, validated against its
model where the controller is built (the optimizer, at start) and printed by ``grasp-stabilizer
config``; the light processes (hand-IO, the clients) check only that the section names a
registered controller (docs/extending.md).
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import importlib.util
import pkgutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError

from grasp_stabilizer.shared.contracts.errors import ConfigError
from grasp_stabilizer.shared.contracts.registry import Registry


class ControllerSettings(BaseModel):
    """The base of a controller's settings model: unknown keys are refused, every field has a
    default and a description (``grasp-stabilizer config`` prints them)."""

    model_config = ConfigDict(extra="forbid", frozen=True)


@dataclass(frozen=True)
class ControllerSpec:
    """A registered controller."""

    name: str  # the algorithm's name on the bus (optimizer/control)
    impl: str  # "module:Class", imported by the optimizer service only
    summary: str  # one line, for help texts and docs
    needs_model: bool = True  # model-based: built over the predictive model, with an objective from the one factory
    timed: bool = True  # its step time is reported as the optimiser's time (not for a controller that computes nothing)
    #: experiment conditions it gives: condition name -> the search mode of the model it runs over
    #: (None: no model), and each condition's colour in the plots
    conditions: dict[str, str | None] = field(default_factory=dict)
    colours: dict[str, str] = field(default_factory=dict)
    #: the config key a condition's parameter sets: ``firm:2.5`` is the condition ``firm`` built
    #: with ``controllers.firm.squeeze_mm = 2.5`` (None: the controller takes no parameter)
    param: str | None = None
    #: whether it takes the arm's plan (``arm/plan``) before each step
    uses_plan: bool = False
    #: "module:Class" of its settings model (a ControllerSettings), imported only where it is built
    settings: str | None = None
    #: its section under the config's ``controllers`` (default: its name; an ablation shares its parent's)
    section: str = ""
    #: its levels (``firm:K``, through ``param``) make the firm curve, against which the results
    #: page measures every other condition's effort (T_min, ``tension_ratio``); one controller is
    frontier: bool = False
    #: where it is listed (conditions, tables, help): the shipped ones in the paper's order, a plug-in's after
    order: int = 100

    @property
    def settings_section(self) -> str:
        return self.section or self.name


_CONTROLLERS: Registry[ControllerSpec] = Registry("controller", lambda a, b: a == b, order=lambda s: s.order)
REGISTRY = _CONTROLLERS.items  # name -> spec, in their order, for reading
get, names = _CONTROLLERS.get, _CONTROLLERS.names

#: The package whose files are the shipped controllers (named, never imported here).
IN_TREE = "grasp_stabilizer.services.optimizer.controllers"
#: The names a controller file declares its registration under.
DECLARED = ("CONTROLLER", "CONTROLLERS")


def register(spec: ControllerSpec) -> ControllerSpec:
    """Add a controller (a name registered twice is an error, unless it is the same spec; so is a
    condition another controller gives already)."""
    clash = {c for c in spec.conditions for s in REGISTRY.values() if s.name != spec.name and c in s.conditions}
    if clash:
        raise ValueError(f"condition(s) {', '.join(sorted(clash))} of {spec.name!r} belong to another controller")
    out = _CONTROLLERS.register(spec)
    ordered = sorted(REGISTRY.items(), key=lambda kv: kv[1].order)  # in place: readers hold this dict
    REGISTRY.clear()
    REGISTRY.update(ordered)
    return out


def qualified(spec: ControllerSpec, module: str) -> ControllerSpec:
    """``spec`` with ``impl`` and ``settings`` given as a class of ``module`` made ``"module:Class"``."""
    q = lambda ref: ref if ref is None or ":" in ref else f"{module}:{ref}"  # noqa: E731
    return dataclasses.replace(spec, impl=q(spec.impl), settings=q(spec.settings))


class DeclarationError(ValueError):
    """A controller file whose ``CONTROLLER`` is not a ``ControllerSpec(...)`` of literals."""


def declared_in_source(source: str, where: str = "<source>") -> list[ControllerSpec]:
    """The ``ControllerSpec`` calls a module's source assigns to ``CONTROLLER``/``CONTROLLERS`` at
    its top level, read without running it: every argument must be a literal."""
    out: list[ControllerSpec] = []
    for node in ast.parse(source, filename=where).body:
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AnnAssign) else []
        if not any(isinstance(t, ast.Name) and t.id in DECLARED for t in targets) or node.value is None:
            continue
        calls = node.value.elts if isinstance(node.value, (ast.Tuple, ast.List)) else [node.value]
        for call in calls:
            if not (isinstance(call, ast.Call) and getattr(call.func, "id", None) == "ControllerSpec"):
                raise DeclarationError(f"{where}:{call.lineno}: a controller is declared as ControllerSpec(...)")
            try:
                args = [ast.literal_eval(a) for a in call.args]
                kwargs = {k.arg: ast.literal_eval(k.value) for k in call.keywords if k.arg}
            except ValueError:
                raise DeclarationError(
                    f"{where}:{call.lineno}: ControllerSpec(...) takes literals only (it is read, not run)"
                ) from None
            out.append(ControllerSpec(*args, **kwargs))
    return out


def _package_dirs(package: str) -> list[str]:
    """Where ``package``'s files are, importing none of its own packages: the location of its
    top-level subpackage (``grasp_stabilizer.services``) and the folders below it."""
    parts = package.split(".")
    top = importlib.util.find_spec(".".join(parts[:2]))  # imports grasp_stabilizer's namespace only
    if top is None or not top.submodule_search_locations:
        return []
    dirs = [str(Path(loc, *parts[2:])) for loc in top.submodule_search_locations]
    return [d for d in dirs if Path(d).is_dir()]


def discover(package: str = IN_TREE) -> list[ControllerSpec]:
    """Register every controller declared by a file of ``package`` (read, not imported)."""
    found = []
    for info in pkgutil.iter_modules(_package_dirs(package)):
        path = Path(info.module_finder.path) / f"{info.name}.py"  # type: ignore[union-attr]
        if info.ispkg or not path.exists():
            continue
        for s in declared_in_source(path.read_text(), str(path)):
            found.append(register(qualified(s, f"{package}.{info.name}")))
    return found


def conditions() -> dict[str, tuple[str, str | None]]:
    """Every experiment condition: name -> (controller, search mode of its model or None)."""
    return {c: (s.name, mode) for s in REGISTRY.values() for c, mode in s.conditions.items()}


def condition(name: str) -> tuple[str, str | None, dict[str, float]]:
    """A condition by name: (controller, search mode of its model or None, config overrides). A
    name ``base:value`` is the condition ``base`` of a controller with a ``param``, built with
    that parameter (``firm:3.5``). KeyError for an unknown condition, ValueError for a bad value."""
    base, sep, value = name.partition(":")
    known = conditions()
    if base not in known:
        raise KeyError(name)
    ctrl, mode = known[base]
    if not sep:
        return ctrl, mode, {}
    spec = get(ctrl)
    if spec.param is None:
        raise ValueError(f"condition {base!r} takes no parameter (got {name!r})")
    try:
        v = float(value)
    except ValueError:
        raise ValueError(f"condition {name!r}: {value!r} is not a number") from None
    return ctrl, mode, {spec.param: v}


def frontier() -> str:
    """The condition whose levels make the firm curve (the controller registered with ``frontier``)."""
    found = [c for s in REGISTRY.values() if s.frontier for c in s.conditions]
    if len(found) != 1:
        raise LookupError(f"one controller condition must make the firm curve (frontier=True); found {found or 'none'}")
    return found[0]


def colour(condition: str) -> str:
    condition = condition.partition("@")[0].partition(":")[0]  # (after @: the arm an experiment ran it with)
    for s in REGISTRY.values():
        if condition in s.colours:
            return s.colours[condition]
    return "#000000"


def help_text() -> str:
    return "; ".join(f"{s.name}: {s.summary}" for s in REGISTRY.values())


def sections() -> dict[str, str | None]:
    """Every controller settings section: name -> "module:Class" of its model (None: no settings)."""
    out: dict[str, str | None] = {}
    for spec in REGISTRY.values():
        sec = spec.settings_section
        out[sec] = out.get(sec) or spec.settings
    return out


def settings_model(section: str) -> type[ControllerSettings] | None:
    """The settings model of a controller section (imports the controller's file)."""
    ref = sections().get(section)
    if ref is None:
        return None
    mod, _, cls = ref.partition(":")
    return getattr(importlib.import_module(mod), cls)  # type: ignore[no-any-return]


def settings_for(cfg: Any, name: str) -> Any:
    """Controller ``name``'s settings from ``cfg.controllers`` (its section), validated against its
    model; raises ``ConfigError`` naming the field (``controllers.firm.squeeze_mm: ...``)."""
    sec = get(name).settings_section if name in REGISTRY else name
    model = settings_model(sec)
    raw = dict(cfg.controllers.get(sec, {}))
    if model is None:
        if raw:
            raise ConfigError(f"invalid configuration: controllers.{sec}: {name} has no settings, got {sorted(raw)}")
        return None
    try:
        return model.model_validate(raw)
    except ValidationError as err:
        parts = [f"controllers.{sec}.{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in err.errors()]
        raise ConfigError("invalid configuration: " + "; ".join(parts)) from None


def check_sections(cfg: Any, validate: bool = False) -> None:
    """Every section of ``cfg.controllers`` names a registered controller; with ``validate``, its
    values are checked against the controller's settings model too (that imports the controller)."""
    known = sections()
    bad = sorted(k for k in cfg.controllers if k not in known)
    if bad:
        raise ConfigError(f"invalid configuration: controllers.{bad[0]}: no such controller (known: {', '.join(sorted(known))})")
    if validate:
        for sec in cfg.controllers:
            settings_for(cfg, sec)


def load_plugins(modules: list[str] | tuple[str, ...]) -> None:
    """Import plug-in modules: each registers its tasks or hands when imported, and the
    controllers it declares (``CONTROLLER``/``CONTROLLERS``) are registered here."""
    for m in modules:
        try:
            mod = importlib.import_module(m)
        except ImportError as err:
            raise ImportError(f"plug-in module {m!r} (config plugins) cannot be imported: {err}") from None
        for name in DECLARED:
            decl = getattr(mod, name, None)
            for s in decl if isinstance(decl, (tuple, list)) else [decl] if decl is not None else []:
                register(qualified(s, m))


discover()

"""The controller registry: every controller the optimizer service can run, registered once.

What else knows about controllers is derived from here: the names ``OptimizerControl.algorithm``
accepts, the experiment's conditions (a controller may give several, e.g. the stabilizer over a
model from Variable or from Constant Search), the plots' colours and the CLI's help. The
implementation lives in the optimizer service and is imported only there (``impl``), so the
registry is light: hand-IO and the clients read it without importing numpy-heavy code or torch.

Adding a controller (docs/extending.md): one file in ``services/optimizer/controllers/`` with a
class that has ``step(s_t, i_t, s_keep, u_sent) -> StepResult`` and ``reset()`` and, if it has
settings, a pydantic model of them (a :class:`ControllerSettings`); plus one ``register(...)`` call
that names both - here, or in a plug-in module named in the config's ``plugins`` (imported by every
process at start, so that every process knows the name). Its settings are the config's
``controllers.<name>`` section, validated against its model where the controller is built (the
optimizer, at start) and printed by ``grasp-stabilizer config``; the light processes (hand-IO, the
clients) check only that the section names a registered controller.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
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

    @property
    def settings_section(self) -> str:
        return self.section or self.name


_CONTROLLERS: Registry[ControllerSpec] = Registry("controller", lambda a, b: a == b)
REGISTRY = _CONTROLLERS.items  # name -> spec, for reading
get, names = _CONTROLLERS.get, _CONTROLLERS.names


def register(spec: ControllerSpec) -> ControllerSpec:
    """Add a controller (a name registered twice is an error, unless it is the same spec; so is a
    condition another controller gives already)."""
    clash = {c for c in spec.conditions for s in REGISTRY.values() if s.name != spec.name and c in s.conditions}
    if clash:
        raise ValueError(f"condition(s) {', '.join(sorted(clash))} of {spec.name!r} belong to another controller")
    return _CONTROLLERS.register(spec)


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
    condition = condition.partition(":")[0]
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


# --- the controllers that ship ----------------------------------------------------------------------
register(
    ControllerSpec(
        "feedforward",
        "grasp_stabilizer.services.optimizer.controllers.feedforward:Feedforward",
        "the grasp posture only (u = 0), no model",
        needs_model=False,
        timed=False,
        conditions={"none": None},
        colours={"none": "#7f7f7f"},
    )
)
register(
    ControllerSpec(
        "stabilizer",
        "grasp_stabilizer.services.optimizer.engine.core:GraspStabilizer",
        "the paper's grasping stabilizer (gradient search over L_opt)",
        conditions={"stabilizer": "variable", "stabilizer-constant": "constant"},
        colours={"stabilizer": "#d62728", "stabilizer-constant": "#1f77b4"},
    )
)
register(
    ControllerSpec(
        "adaptive",
        "grasp_stabilizer.services.optimizer.controllers.adaptive:AdaptiveStabilizer",
        "the project's best: the paper's optimiser over a model that saw the task, fine-tuned online, aiming at a risk-aware target",
        conditions={"adaptive": "task"},
        settings="grasp_stabilizer.services.optimizer.controllers.adaptive:Settings",
        colours={"adaptive": "#ff7f0e"},
    )
)
register(
    ControllerSpec(
        "adaptive-frozen",
        "grasp_stabilizer.services.optimizer.controllers.adaptive:FrozenAdaptive",
        "the adaptive stabilizer without its online fine-tunes (the ablation)",
        conditions={"adaptive-frozen": "task"},
        settings="grasp_stabilizer.services.optimizer.controllers.adaptive:Settings",
        section="adaptive",
        colours={"adaptive-frozen": "#e6b800"},
    )
)
register(
    ControllerSpec(
        "firm",
        "grasp_stabilizer.services.optimizer.controllers.firm:Firm",
        "the grasp posture squeezed by controllers.firm.squeeze_mm (4 mm; firm:K for K mm) throughout, no model",
        needs_model=False,
        timed=False,
        conditions={"firm": None},
        colours={"firm": "#8c564b"},
        param="controllers.firm.squeeze_mm",
        settings="grasp_stabilizer.services.optimizer.controllers.firm:Settings",
        frontier=True,
    )
)
register(
    ControllerSpec(
        "scheduled",
        "grasp_stabilizer.services.optimizer.controllers.scheduled:Scheduled",
        "the firm squeeze (controllers.scheduled.level_mm; scheduled:K for K mm) while the arm's plan says it works, from a lead time before each bout; relaxed at rest; no model",
        needs_model=False,
        timed=False,
        conditions={"scheduled": None},
        colours={"scheduled": "#17becf"},
        param="controllers.scheduled.level_mm",
        uses_plan=True,
        settings="grasp_stabilizer.services.optimizer.controllers.scheduled:Settings",
    )
)
register(
    ControllerSpec(
        "firm-shaped",
        "grasp_stabilizer.services.optimizer.controllers.firm_shaped:FirmShaped",
        "a constant squeeze shaped per channel (controllers.firm-shaped.levels_mm), throughout; no model",
        needs_model=False,
        timed=False,
        conditions={"firm-shaped": None},
        colours={"firm-shaped": "#c49c94"},
        settings="grasp_stabilizer.services.optimizer.controllers.firm_shaped:Settings",
    )
)
register(
    ControllerSpec(
        "load-coupled",
        "grasp_stabilizer.services.optimizer.controllers.load_coupled:LoadCoupled",
        "a squeeze that follows the load the arm's plan predicts (its stroke amplitude ahead), at a margin; relaxed at rest; no model",
        needs_model=False,
        timed=False,
        conditions={"load-coupled": None},
        colours={"load-coupled": "#aec7e8"},
        uses_plan=True,
        settings="grasp_stabilizer.services.optimizer.controllers.load_coupled:Settings",
    )
)
register(
    ControllerSpec(
        "anticipatory",
        "grasp_stabilizer.services.optimizer.controllers.anticipatory:AnticipatoryStabilizer",
        "the paper's search over a motion-aware model (the arm's plan as input), an effort term on the predicted tension, a reflex on the load cells",
        conditions={"anticipatory": "plan", "anticipatory-noplan": "plan-blind"},
        colours={"anticipatory": "#e377c2", "anticipatory-noplan": "#c5b0d5"},
        uses_plan=True,
        settings="grasp_stabilizer.services.optimizer.controllers.anticipatory:Settings",
    )
)
register(
    ControllerSpec(
        "anticipatory-noreflex",
        "grasp_stabilizer.services.optimizer.controllers.anticipatory:AnticipatoryNoReflex",
        "the anticipatory stabilizer without its reflex (the ablation)",
        conditions={"anticipatory-noreflex": "plan"},
        colours={"anticipatory-noreflex": "#f7b6d2"},
        uses_plan=True,
        settings="grasp_stabilizer.services.optimizer.controllers.anticipatory:Settings",
        section="anticipatory",
    )
)
register(
    ControllerSpec(
        "anticipatory-noeffort",
        "grasp_stabilizer.services.optimizer.controllers.anticipatory:AnticipatoryNoEffort",
        "the anticipatory stabilizer without its effort term (the ablation)",
        conditions={"anticipatory-noeffort": "plan"},
        colours={"anticipatory-noeffort": "#bcbd22"},
        uses_plan=True,
        settings="grasp_stabilizer.services.optimizer.controllers.anticipatory:Settings",
        section="anticipatory",
    )
)
register(
    ControllerSpec(
        "reactive",
        "grasp_stabilizer.services.optimizer.controllers.reactive:ReactiveGrip",
        "PI on the summed load cells, no model",
        needs_model=False,
        conditions={"reactive": None},
        settings="grasp_stabilizer.services.optimizer.controllers.reactive:Settings",
        colours={"reactive": "#2ca02c"},
    )
)
register(
    ControllerSpec(
        "mppi",
        "grasp_stabilizer.services.optimizer.controllers.mppi:MPPI",
        "sampling (MPPI) over the same model and L_opt",
        conditions={"mppi": "variable"},
        settings="grasp_stabilizer.services.optimizer.controllers.mppi:Settings",
        colours={"mppi": "#9467bd"},
    )
)


def load_plugins(modules: list[str] | tuple[str, ...]) -> None:
    """Import plug-in modules (each registers its controllers or tasks when imported)."""
    import importlib

    for m in modules:
        try:
            importlib.import_module(m)
        except ImportError as err:
            raise ImportError(f"plug-in module {m!r} (config plugins) cannot be imported: {err}") from None

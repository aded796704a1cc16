"""The controller registry: every controller the optimizer service can run, registered once.

What else knows about controllers is derived from here: the names ``OptimizerControl.algorithm``
accepts, the experiment's conditions (a controller may give several, e.g. the stabilizer over a
model from Variable or from Constant Search), the plots' colours and the CLI's help. The
implementation lives in the optimizer service and is imported only there (``impl``), so the
registry is light: hand-IO and the clients read it without importing numpy-heavy code or torch.

Adding a controller (docs/extending.md): one file in ``services/optimizer/`` with a class that
has ``step(s_t, i_t, s_keep, u_sent) -> StepResult`` and ``reset()``, plus one ``register(...)``
call - here, or in a plug-in module named in the config's ``plugins`` (imported by every process
at start, so that every process knows the name).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from grasp_stabilizer.shared.registry import Registry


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
    #: with ``baselines.firm_squeeze_mm = 2.5`` (None: the controller takes no parameter)
    param: str | None = None
    #: whether it takes the arm's plan (``arm/plan``) before each step
    uses_plan: bool = False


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


def colour(condition: str) -> str:
    condition = condition.partition(":")[0]
    for s in REGISTRY.values():
        if condition in s.colours:
            return s.colours[condition]
    return "#000000"


def help_text() -> str:
    return "; ".join(f"{s.name}: {s.summary}" for s in REGISTRY.values())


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
        colours={"adaptive": "#ff7f0e"},
    )
)
register(
    ControllerSpec(
        "adaptive-frozen",
        "grasp_stabilizer.services.optimizer.controllers.adaptive:FrozenAdaptive",
        "the adaptive stabilizer without its online fine-tunes (the ablation)",
        conditions={"adaptive-frozen": "task"},
        colours={"adaptive-frozen": "#e6b800"},
    )
)
register(
    ControllerSpec(
        "firm",
        "grasp_stabilizer.services.optimizer.controllers.firm:Firm",
        "the grasp posture squeezed by baselines.firm_squeeze_mm (4 mm; firm:K for K mm) throughout, no model",
        needs_model=False,
        timed=False,
        conditions={"firm": None},
        colours={"firm": "#8c564b"},
        param="baselines.firm_squeeze_mm",
    )
)
register(
    ControllerSpec(
        "scheduled",
        "grasp_stabilizer.services.optimizer.controllers.scheduled:Scheduled",
        "the firm squeeze (scheduled.level_mm; scheduled:K for K mm) while the arm's plan says it works, from a lead time before each bout; relaxed at rest; no model",
        needs_model=False,
        timed=False,
        conditions={"scheduled": None},
        colours={"scheduled": "#17becf"},
        param="scheduled.level_mm",
        uses_plan=True,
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
    )
)
register(
    ControllerSpec(
        "reactive",
        "grasp_stabilizer.services.optimizer.controllers.baselines:ReactiveGrip",
        "PI on the summed load cells, no model",
        needs_model=False,
        conditions={"reactive": None},
        colours={"reactive": "#2ca02c"},
    )
)
register(
    ControllerSpec(
        "mppi",
        "grasp_stabilizer.services.optimizer.controllers.baselines:MPPI",
        "sampling (MPPI) over the same model and L_opt",
        conditions={"mppi": "variable"},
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

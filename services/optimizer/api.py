"""The whole contract between the optimizer service and a controller, in one place.

A controller is a class registered in :mod:`grasp_stabilizer.shared.contracts.controllers` (its name, the
``module:Class`` to import, whether it needs a model). The optimizer node builds one per trial:
``cls(cfg)`` for a model-free controller, ``cls(net, cfg, rng=seed, objective_factory=...)`` for a
model-based one (``objective_factory(max_batch, cfg)`` gives the objective on the configured
device, under the controller's own config). Every controller has
:class:`Controller`'s two methods; the others are capabilities it declares, each with a default
the node assumes when it is absent:

=====================  =======================================================================
capability             what the node does with it
=====================  =======================================================================
``configure(cfg)``     a static method: the config the controller and its objective run under
                       (e.g. its own ``C_min``), applied once by the stabilizer's constructor;
                       default: the service's config
``uses_plan``          ``True``: the node calls ``set_plan(rows, features)`` before each step
                       with the arm's plan from the state's step on, or ``(None, None)`` when
                       none came in time (:class:`PlanTaker`); default ``False``
``plan``               a plan-taking controller's :class:`~.anticipatory.PlanInput`: the node
                       scores a motion-aware model's predictions with ``plan.window(T)``
``adapts``             ``True``: online fine-tunes (:class:`Adapting`); default ``False``
``batchable``          ``True``: the node may search this hand together with others on the same
                       model in one kernel call, through ``prepare``/``finish`` (the base
                       stabilizer's step split in two); default ``False``. A subclass of the
                       stabilizer that overrides ``step`` is not batchable unless it says so.
=====================  =======================================================================

Any exception from a controller's step fails that hand's step alone: the node counts it
(``step_errors`` in the hand's status), sends no command (hand-IO's watchdog holds), and the other
hands go on.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from grasp_stabilizer.services.optimizer.engine.core import StepJob, StepResult

__all__ = ["Adapting", "Batchable", "Controller", "PlanTaker", "StepJob", "StepResult", "capabilities"]


@runtime_checkable
class Controller(Protocol):
    """What every controller has: one command per hand state, and a fresh start per trial."""

    def step(self, s_t: Any, i_t: Any, s_keep: Any, u_sent: Any = None) -> StepResult:
        """The command for the next step (``StepResult.u_next``, model units) for state ``(s_t, i_t)``;
        ``u_sent`` is the command in effect now (what the hand applied)."""
        ...

    def reset(self) -> None:
        """Forget the previous trial."""
        ...


class PlanTaker(Protocol):
    """A controller that takes the arm's plan (``uses_plan = True``)."""

    uses_plan: bool

    def set_plan(self, rows: Any | None, features: Any | None = None) -> None:
        """The plan for this step (rows from this step on, one per control period), or None."""
        ...


class Adapting(Protocol):
    """A controller whose model is fine-tuned online (``adapts = True``)."""

    adapts: bool
    step_index: int
    cfg: Any

    def due(self) -> bool:
        """Whether a fine-tune is due now."""
        ...

    def window(self) -> tuple[list[list[float]], list[list[float]], list[list[float]]]:
        """The recent (s, i, u_applied) rows to fine-tune on."""
        ...

    def use_model(self, net: Any, objective_factory: Any = None) -> None:
        """Swap the model under the running controller."""
        ...


class Batchable(Protocol):
    """A controller the node may search with other hands in one kernel call (``batchable = True``)."""

    batchable: bool
    fused: Any  # the kernel's copy of its model (None: it runs as numpy calls, alone)

    def prepare(self, s_t: Any, i_t: Any, s_keep: Any, u_sent: Any | None = None) -> StepJob: ...

    def finish(self, job: StepJob) -> StepResult: ...


def capabilities(ctrl: Any) -> dict[str, bool]:
    """Which capabilities ``ctrl`` declares (for the node, the status and the tests)."""
    return {
        "uses_plan": bool(getattr(ctrl, "uses_plan", False)),
        "adapts": bool(getattr(ctrl, "adapts", False)),
        "batchable": bool(getattr(ctrl, "batchable", False)) and getattr(ctrl, "fused", None) is not None,
    }

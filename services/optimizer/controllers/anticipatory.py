"""The anticipatory stabilizer (``anticipatory``): hold like a squeeze, with less effort, by knowing
the motion that is coming (docs/method.md, "What the project adds"; docs/anticipation.md).

People set their grip from the motion they plan, without lag, and correct an unexpected slip by
reflex 60-90 ms later. This controller does the same with what a robot knows:

* **the plan**: the paper's search over a *motion-aware* model
  ``s[t+1..t+T] = f(s_t, i_t, plan[t..t+T-1], u[t..t+T-1])``, where ``plan`` is the arm's planned
  motion (``arm/plan``: the stroke amplitude and the wrist's offset per control period). The plan
  is part of the state the search binds once per step, so it folds into the first layer's constant
  term and the fused search costs nothing more. The model predicts the loss of contact a stroke
  will cause before it comes, and the search squeezes ahead of it - and not at rest;
* **an effort term** on the *predicted tension*: the search aims each muscle's tension
  ``effort_n`` below its value in ``s_keep``, so tension above that costs as
  ``L_grasp`` does and a squeeze is only bought where the predicted loss of contact is worse.
  (It is a shifted target, not a new term in the kernel: the same fused search runs it.)
* **a reflex** on the load cells, for what the model did not predict: when the summed load-cell
  force falls below what the model predicted for this step, an extra common squeeze proportional
  to the shortfall goes out at once, decaying over the next steps.

Without a plan (none published, late, or not for this model) it goes on with the last plan it
had, shifted by the steps since (dead reckoning), and with none ever, a plan of no motion - but it
never relaxes on a plan it does not have: with none, or the last one run out, it keeps its margin
as if the arm worked (``@plan:missing`` slid the hammer with the relax). The commands stay the
search's, inside ``[u_min, u_max]``; hand-IO clamps and rate-limits them as every command.

Ablations are conditions too (docs/results.md): ``anticipatory-noplan`` (the same over a model
without the plan), ``anticipatory-noreflex`` and ``anticipatory-noeffort``; and ``anticipatory-hold:W``,
the same with the holding term of weight W in its objective (services/optimizer/engine/holding.py).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from grasp_stabilizer.services.optimizer.engine.core import GraspStabilizer, StepJob, StepResult
from grasp_stabilizer.shared.contracts.config import Config, with_overrides
from grasp_stabilizer.shared.contracts.controllers import ControllerSettings, ControllerSpec, settings_for
from grasp_stabilizer.shared.contracts.units import length_mm_to_model, loadcell_model_to_n, tension_n_to_model
from grasp_stabilizer.shared.model.predictive_model import FoldedNetwork

#: This file's controllers, as the registry reads it from the source without importing the file
#: (literals only: shared/contracts/controllers.py).
CONTROLLERS = (
    ControllerSpec(
        name="anticipatory",
        impl="AnticipatoryStabilizer",
        summary="the paper's search over a motion-aware model (the arm's plan as input), an effort term on the predicted tension, a reflex on the load cells",
        conditions={"anticipatory": "plan", "anticipatory-noplan": "plan-blind"},
        colours={"anticipatory": "#e377c2", "anticipatory-noplan": "#c5b0d5"},
        uses_plan=True,
        settings="Settings",
        order=70,
    ),
    ControllerSpec(
        name="anticipatory-hold",
        impl="AnticipatoryStabilizer",
        summary="the anticipatory stabilizer with the holding term in its objective (anticipatory-hold:W for weight W)",
        conditions={"anticipatory-hold": "plan"},
        colours={"anticipatory-hold": "#7b4173"},
        uses_plan=True,
        param="controllers.anticipatory.holding_weight",
        settings="Settings",
        section="anticipatory",
        order=73,
    ),
    ControllerSpec(
        name="anticipatory-noreflex",
        impl="AnticipatoryNoReflex",
        summary="the anticipatory stabilizer without its reflex (the ablation)",
        conditions={"anticipatory-noreflex": "plan"},
        colours={"anticipatory-noreflex": "#f7b6d2"},
        uses_plan=True,
        settings="Settings",
        section="anticipatory",
        order=71,
    ),
    ControllerSpec(
        name="anticipatory-fastreflex",
        impl="AnticipatoryFastReflex",
        summary="the anticipatory stabilizer with its reflex at the hand: hand_io's bounded rule at every reading (the sensors' rate), against the model's expected load",
        conditions={"anticipatory-fastreflex": "plan"},
        colours={"anticipatory-fastreflex": "#9e1f63"},
        uses_plan=True,
        settings="Settings",
        section="anticipatory",
        order=74,
    ),
    ControllerSpec(
        name="anticipatory-noeffort",
        impl="AnticipatoryNoEffort",
        summary="the anticipatory stabilizer without its effort term (the ablation)",
        conditions={"anticipatory-noeffort": "plan"},
        colours={"anticipatory-noeffort": "#bcbd22"},
        uses_plan=True,
        settings="Settings",
        section="anticipatory",
        order=72,
    ),
)


class Settings(ControllerSettings):
    """``controllers.anticipatory`` (docs/anticipation.md; the ablations share it)."""

    c_min: float = Field(
        0.0,
        ge=0,
        description="C_min of its L_opt (the paper's 0.1 taxes every squeeze; the effort term below prices tension instead).",
    )
    margin: float = Field(
        0.2,
        ge=0,
        le=2,
        description="Grip margin while the arm works: the search aims the load cells this fraction above their s_keep values "
        "whenever the plan has motion within the horizon (scaled by its amplitude against the largest planned so far), and at s_keep at rest; "
        "a model without the plan cannot tell rest, so it keeps the margin throughout.",
    )
    rest_relax: float = Field(
        0.3,
        ge=0,
        lt=1,
        description="Relax at rest: the search aims the load cells this fraction below their s_keep values when the "
        "plan has no motion within the horizon (scaled by 1 - the work level); a model without the plan never relaxes.",
    )
    effort_n: float = Field(
        20.0,
        ge=0,
        le=200,
        description="Effort term: the search aims every muscle's predicted tension this far below its s_keep value, N; tension above that aim costs as L_grasp does (0: no effort term).",
    )
    reflex_gain: float = Field(
        0.1,
        ge=0,
        le=1,
        description="Reflex: extra squeeze, u (mm/10) per N/10 of summed load-cell force the model over-predicted the step before (0: no reflex).",
    )
    reflex_decay: float = Field(0.9, ge=0, lt=1, description="Reflex: share of the extra squeeze still there a step later.")
    reflex_max_mm: float = Field(3.0, ge=0, le=20, description="Reflex: the most extra squeeze, mm.")
    holding_weight: float = Field(
        0.0,
        ge=0,
        le=1000,
        description="The holding term's weight in its L_opt (stabilizer.holding_weight: the predicted net load-cell force "
        "across the handle and its moment against s_keep's; needs hand.loadcell_pos_mm). 0: none.",
    )
    slew_mm_per_s: float = Field(
        2.5,
        ge=0,
        le=1000,
        description="The fastest the search may change a channel's command, mm/s (0: no limit): a sudden re-grip of a tool "
        "that levers in the fist pumps it out (the broom), and a human grip's force changes smoothly too. "
        "The reflex comes on top, unlimited.",
    )


class PlanInput:
    """The arm's plan as a controller sees it at a step: ``set(rows, features)`` before each step
    (rows from this step on; None when no plan came in time), ``window(T)`` the ``(T, P)`` rows it
    acts on. A plan whose features are not the model's is refused (as absent)."""

    def __init__(self, features: tuple[str, ...]):
        self.features = tuple(features)
        self.rows: NDArray[np.float64] | None = None  # the last good plan ...
        self.age = 0  # ... and how many steps ago it came
        self.used_fallback = 0  # steps that ran without a fresh plan
        self.refused = 0  # plans refused (wrong features or shape, non-finite)

    def reset(self) -> None:
        self.rows, self.age, self.used_fallback, self.refused = None, 0, 0, 0

    def set(self, rows: Any | None, features: tuple[str, ...] | list[str] | None = None) -> None:
        ok = rows is not None
        if ok:
            r = np.asarray(rows, dtype=np.float64)
            ok = (
                r.ndim == 2
                and r.shape[1] == len(self.features)
                and len(r) >= 1
                and bool(np.all(np.isfinite(r)))
                and (features is None or tuple(features) == self.features)
            )
            if not ok:
                self.refused += 1
        if ok:
            self.rows, self.age = r, 0
        else:
            self.age += 1
            self.used_fallback += 1

    @property
    def known(self) -> bool:
        """Whether the controller knows the motion at all now: a plan came, and its rows still
        reach this step (dead reckoning past its end repeats the last row: a guess)."""
        return self.rows is not None and self.age < len(self.rows)

    def window(self, T: int) -> NDArray[np.float64]:
        """The plan over the horizon: the fresh rows, or the last plan shifted by its age, the last
        row repeated past its end; zeros (no motion) before any plan."""
        P = len(self.features)
        if self.rows is None:
            return np.zeros((T, P))
        idx = np.minimum(np.arange(self.age, self.age + T), len(self.rows) - 1)
        return self.rows[idx]


class AnticipatoryStabilizer(GraspStabilizer):
    """The paper's search over a motion-aware model, with an effort term and a reflex (module doc)."""

    uses_plan = True  # the optimizer node hands it the arm's plan before each step
    #: where the reflex runs: here, once per control step (False), or at hand_io, at every reading
    #: of the sensors (True: each command carries the load the model expects; docs/design.md)
    reflex_at_hand = False

    @staticmethod
    def configure(cfg: Config) -> Config:
        """Its objective's ``C_min`` and holding weight are its settings'."""
        ac = settings_for(cfg, "anticipatory")
        return cfg.model_copy(
            update={"stabilizer": cfg.stabilizer.model_copy(update={"c_min": ac.c_min, "holding_weight": ac.holding_weight})}
        )

    def __init__(
        self,
        net: FoldedNetwork,
        cfg: Config,
        rng: np.random.Generator | int | None = 0,
        objective_factory: Callable[[int, Config], Any] | None = None,
    ):
        super().__init__(net, cfg, rng, objective_factory)
        cfg = self.cfg  # as configure() made it
        self.net = net
        self.ac: Settings = settings_for(cfg, "anticipatory")
        self.plan = PlanInput(net.header.plan_features)
        self.n_m = cfg.hand.n_muscles
        self._effort = np.zeros(cfg.hand.contact_dim)
        self._effort[: self.n_m] = float(tension_n_to_model(self.ac.effort_n))
        self._reflex_max = float(length_mm_to_model(self.ac.reflex_max_mm))
        # the most a channel's command may move in one step (model units; inf: no limit)
        self._slew = (
            float(length_mm_to_model(self.ac.slew_mm_per_s / cfg.control.rate_hz)) if self.ac.slew_mm_per_s > 0 else np.inf
        )
        self.reflex = 0.0  # the extra common squeeze now, model units (>= 0 tightens)
        self._reflex_sent = 0.0  # ... and in the last command sent
        self._u_search: NDArray[np.float64] | None = None  # the search's last command, before the reflex
        self._c_pred: float | None = None  # the summed load cells the model predicted for this step
        self._s: NDArray[np.float64] | None = None
        self._amp_ref = 0.0  # the largest stroke amplitude planned so far this trial
        self._ctx: NDArray[np.float64] | None = None

    def use_model(self, net: FoldedNetwork, objective_factory: Callable[[int, Config], Any] | None = None) -> None:
        super().use_model(net, objective_factory)
        self.net = net

    def reset(self, u_prev: NDArray[Any] | None = None) -> None:
        super().reset(u_prev)
        self.plan.reset()
        self.reflex, self._c_pred, self._ctx = 0.0, None, None
        self._reflex_sent, self._u_search = 0.0, None
        self._amp_ref = 0.0

    def set_plan(self, rows: Any | None, features: Any = None) -> None:
        """The arm's plan for this step (rows from this step on), or None: none came in time."""
        self.plan.set(rows, features)

    def prepare(
        self, s_t: Any, i_t: Any, s_keep: Any, u_sent: Any | None = None, noise: NDArray[np.float64] | None = None
    ) -> StepJob:
        s = np.asarray(s_t, dtype=np.float64)
        h = self.net.header
        ctx = np.asarray(i_t, dtype=np.float64)
        if h.plan_dim:
            ctx = np.concatenate([ctx, self.plan.window(self.T).ravel()])
        self._s, self._ctx = s, ctx
        # the reflex: the load cells fell short of what the model predicted for this step
        if self._c_pred is not None and self.ac.reflex_gain > 0 and not self.reflex_at_hand:
            shortfall = max(0.0, self._c_pred - float(np.sum(s[self.n_m :])))
            self.reflex = min(self._reflex_max, self.ac.reflex_decay * self.reflex + self.ac.reflex_gain * shortfall)
        target = np.asarray(s_keep, dtype=np.float64) - self._effort
        if self.ac.margin > 0 or self.ac.rest_relax > 0:
            w = self.work_level()
            target[self.n_m :] *= 1.0 + self.ac.margin * w - self.ac.rest_relax * (1.0 - w)
        return super().prepare(s, ctx, target, u_sent=u_sent, noise=noise)

    def work_level(self) -> float:
        """How much work the plan announces within the horizon, 0..1: its largest planned stroke
        amplitude against the largest planned so far this trial (1 without a plan model: it
        cannot know a pause)."""
        if not self.net.header.plan_dim:
            return 1.0
        if not self.plan.known:
            # no plan (none came, or the last one ran out): the motion is unknown, not at rest -
            # relaxing then is what lets a working tool slide. Keep the margin, as a model
            # without the plan does throughout.
            return 1.0
        amp = float(np.max(self.plan.window(self.T)[:, 0]))
        self._amp_ref = max(self._amp_ref, amp)
        return amp / self._amp_ref if self._amp_ref > 0 else 0.0

    def finish(self, job: StepJob) -> StepResult:
        res = super().finish(job)
        # what the model expects at the next step under the plan just made: the reflex's reference
        if self.ac.reflex_gain > 0 and self._s is not None and self._ctx is not None:
            pred = np.asarray(self.net.predict(self._s, self._ctx, res.u_seq), dtype=np.float64)[0]
            self._c_pred = float(np.sum(pred[self.n_m :]))
        if np.isfinite(self._slew):
            # the search's grip changes smoothly, from its own last command (the reflex's squeeze
            # is on top of that, not part of it); only the sequence's first move is cut short
            ref = job.u_sent + self._reflex_sent if self._u_search is None else self._u_search
            res.u_next = np.clip(res.u_next, ref - self._slew, ref + self._slew)
            self._u_search = np.array(res.u_next, dtype=np.float64)
        self._reflex_sent = self.reflex
        if self.reflex > 0:
            res.u_next = np.clip(res.u_next - self.reflex, self.u_min, self.u_max)
        res.info.update(reflex_mm=float(self.reflex * 10.0), plan_fallback=int(self.plan.age > 0 or self.plan.rows is None))
        if self.reflex_at_hand and self._c_pred is not None:
            # the same reference and gain, for hand_io's rule at every reading (u per C in model units
            # is mm per N: 0.1 u per N/10 = 0.1 mm per N)
            res.info.update(
                reflex_ref_n=max(0.0, float(loadcell_model_to_n(self._c_pred))), reflex_gain_mm_per_n=self.ac.reflex_gain
            )
        return res


class AnticipatoryNoReflex(AnticipatoryStabilizer):
    """The ablation without the reflex (``anticipatory-noreflex``)."""

    @staticmethod
    def configure(cfg: Config) -> Config:
        cfg = AnticipatoryStabilizer.configure(cfg)
        return with_overrides(cfg, {"controllers.anticipatory.reflex_gain": 0.0})


class AnticipatoryFastReflex(AnticipatoryStabilizer):
    """The reflex at the hand (``anticipatory-fastreflex``): the search as ``anticipatory``'s, its
    reflex run by hand_io at every reading against the load the model expects (docs/design.md)."""

    reflex_at_hand = True


class AnticipatoryNoEffort(AnticipatoryStabilizer):
    """The ablation without the effort term (``anticipatory-noeffort``)."""

    @staticmethod
    def configure(cfg: Config) -> Config:
        cfg = AnticipatoryStabilizer.configure(cfg)
        return with_overrides(cfg, {"controllers.anticipatory.effort_n": 0.0})

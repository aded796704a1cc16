"""This study's choices, in one place: which tools it runs beside the paper's, which conditions
on each, the baselines it fits per tool, the tasks of its long run and training curves, and its
held-out draws. With :mod:`.claims` (its claims and goals) the only modules of the lab that name
conditions and tools; everything else takes them from the registries and from here."""

from __future__ import annotations

#: The hand-scripted baseline: it squeezes at the tool's T_min level, measured on that tool just before.
SCRIPTED = "scheduled"
#: Baselines whose settings are fitted per tool on tuning seeds before its reported trials
#: (:mod:`.fitting`; ``scheduled``'s level too).
SHAPED, LOAD_COUPLED = "firm-shaped", "load-coupled"
FITTED_PER_TOOL = (SHAPED, LOAD_COUPLED)
#: The long run (online fine-tunes against the same model frozen) and the training curves: their task.
LONG_RUN_TASK, LONG_RUN_CONDITIONS = "hammer", ("adaptive", "adaptive-frozen")
TRAINING_TASK = "hammer"

#: Tools the stabilizer was not tuned for, run by ``experiment all`` beside the paper's.
VARIANTS: dict[str, tuple[str, dict[str, float]]] = {  # name -> (task, tool overrides)
    "hammer-heavy": ("hammer", {"mass_kg": 0.5}),  # +43 % mass
    "hammer-slick": ("hammer", {"grip_friction": 0.5}),  # a smoother handle (0.7 by default)
    # tool use in bouts, and an irregular rhythm (no controller can win by learning one)
    "hammer-bouts": ("hammer", {"bout_work_s": 10.0, "bout_rest_s": 10.0}),
    "hammer-irregular": ("hammer", {"tempo_jitter": 0.2, "amplitude_jitter": 0.2}),
    "broom-bouts": ("broom", {"bout_work_s": 10.0, "bout_rest_s": 10.0}),
    "broom-irregular": ("broom", {"tempo_jitter": 0.2, "amplitude_jitter": 0.2}),
}
#: What the variants of `all` are there to show, beside the firm curve (the paper's tools run every condition):
#: the stabilizers and the baselines a user would try first; in bouts also the anticipatory stabilizer's ablations.
VARIANT_CONDITIONS = ("none", "reactive", "scheduled", "load-coupled", "firm-shaped", "adaptive", "anticipatory")
BOUT_CONDITIONS = VARIANT_CONDITIONS + ("anticipatory-noplan", "anticipatory-noreflex", "anticipatory-noeffort")
#: A variant's conditions beyond its kind's: a changed tool also runs the paper's stabilizer.
VARIANT_EXTRA: dict[str, tuple[str, ...]] = {"hammer-heavy": ("stabilizer",), "hammer-slick": ("stabilizer",)}

#: The held-out draws' conditions: the stabilizers and the baselines a user would script (those
#: the registry knows; the firm curve is measured on every draw beside them).
HELDOUT_CONDITIONS = ("none", "reactive", "scheduled", "adaptive", "anticipatory", "load-coupled", "firm-shaped")
#: The tasks drawn by default: the hammer family and the broom.
HELDOUT_TASKS = ("hammer", "broom")
#: Draws per task by default.
HELDOUT_DRAWS = 12

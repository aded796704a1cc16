"""Many hands' steps in one call (the optimizer node's batch): stabilizers on the fused kernel are
searched together, one kernel call per shared model; stabilizers on a torch device one pass per
model and device; any other controller steps on its own (engine/core.py holds one hand's step)."""

from __future__ import annotations

from typing import Any, Iterable

import numpy as np

from grasp_stabilizer.services.optimizer.engine.checks import check_step_inputs
from grasp_stabilizer.services.optimizer.engine.core import (
    GraspStabilizer,
    StabilizerInputError,
    StepJob,
    StepResult,
    search_fused,
)


def step_batch(items: list[tuple[Any, tuple[Any, ...]]]) -> list[StepResult | BaseException]:
    """Step many controllers at once: ``items`` are ``(controller, (s_t, i_t, s_keep, u_sent))``.
    Stabilizers on the fused kernel are searched together (one call per shared model), and so are
    stabilizers on a torch device (one pass per model and device); any other controller steps on its own. A controller whose inputs are refused, or that raises, gets its
    exception in its place in the returned list; the others are unaffected."""
    out: list[StepResult | BaseException | None] = [None] * len(items)
    fused_pairs, fused_idx, torch_groups = _prepare_batch(items, out)
    for group in torch_groups:
        _search_torch(group, out)
    if fused_pairs:
        refused = {id(j) for _, j in search_fused(fused_pairs)}
        for k, (ctrl, job) in zip(fused_idx, fused_pairs):
            out[k] = ctrl.finish(job) if id(job) not in refused else _search_refused(ctrl, job)
    return out  # type: ignore[return-value]


def _prepare_batch(
    items: list[tuple[Any, tuple[Any, ...]]], out: list[Any]
) -> tuple[list[tuple[GraspStabilizer, StepJob]], list[int], Iterable[list[tuple[int, GraspStabilizer, StepJob]]]]:
    """:func:`step_batch`'s first pass: every batched controller's step prepared, any other stepped
    here. Returns the fused kernel's ``(controller, job)`` pairs, their places in ``items``, and the
    torch groups' ``(place, controller, job)`` lists; a refusal or an error goes to its place in ``out``."""
    fused_pairs: list[tuple[GraspStabilizer, StepJob]] = []
    fused_idx: list[int] = []
    plain: dict[tuple[int, int], list[int]] = {}  # plain stabilizers by model and settings: inputs checked in one pass
    torch_pairs: dict[tuple[Any, ...], list[tuple[int, GraspStabilizer, StepJob]]] = {}  # by model, device, settings
    for k, (ctrl, args) in enumerate(items):
        # batched: a controller that declares it (the stabilizer and its subclasses that add their work
        # in the prepare/finish hooks) and runs on the fused kernel; anything else steps on its own
        if getattr(ctrl, "batchable", False) and getattr(ctrl, "torch_batch", False):
            try:
                torch_pairs.setdefault((id(ctrl.objective.net), ctrl.objective.device_name, id(ctrl.fused_search)), []).append(
                    (k, ctrl, ctrl.prepare(*args))
                )
            except Exception as err:  # noqa: BLE001 - refused input or a faulty controller: this hand's step alone fails
                out[k] = err
            continue
        if getattr(ctrl, "batchable", False) and getattr(ctrl, "fused", None) is not None:
            if type(ctrl).prepare is GraspStabilizer.prepare and (len(args) < 5 or args[4] is None):
                plain.setdefault((id(ctrl.fused), id(ctrl.fused_search)), []).append(k)
                continue
            try:
                fused_pairs.append((ctrl, ctrl.prepare(*args)))
                fused_idx.append(k)
            except Exception as err:  # noqa: BLE001 - refused input or a faulty controller: this hand's step alone fails
                out[k] = err
            continue
        try:
            out[k] = ctrl.step(*args)
        except Exception as err:  # noqa: BLE001 - this hand's step alone fails; the others go on
            out[k] = err
    for ks in plain.values():
        jobs = GraspStabilizer.prepare_many(
            [items[k][0] for k in ks], [tuple(items[k][1][:4]) + (None,) * (4 - len(items[k][1][:4])) for k in ks]
        )
        for k, job in zip(ks, jobs):
            if isinstance(job, BaseException):
                out[k] = job
            else:
                fused_pairs.append((items[k][0], job))
                fused_idx.append(k)
    return fused_pairs, fused_idx, torch_pairs.values()


def _search_torch(group: list[tuple[int, GraspStabilizer, StepJob]], out: list[Any]) -> None:
    """One torch group searched in one pass on its device, and each of its steps finished."""
    try:
        group[0][1].objective.search_many([(c, j) for _, c, j in group])
    except Exception as err:  # noqa: BLE001 - the device failed this pass (out of memory...): these hands' steps fail
        for k, _, _ in group:
            out[k] = err
        return
    for k, c, j in group:
        try:
            out[k] = c.finish(j)
        except Exception as err:  # noqa: BLE001 - this hand's step alone fails
            out[k] = err


def _search_refused(ctrl: GraspStabilizer, job: StepJob) -> StepResult | StabilizerInputError:
    """The step of a hand in a group the kernel refused, or why it is refused."""
    # the kernel found an input not finite in this hand's group: this hand's job searched alone
    # (its prepare hooks ran once, its noise is drawn); refused again, the exact check says why
    if not search_fused([(ctrl, job)]):
        return ctrl.finish(job)
    try:
        check_step_inputs(ctrl.objective.net.header, job.s_t, job.i_t, job.s_keep, job.u_sent, ctrl.u_min, ctrl.u_max)
    except StabilizerInputError as err:
        return err
    if not np.all(np.isfinite(ctrl.u_prev)):
        return StabilizerInputError("the controller's previous solution is not finite (reset it)")
    return StabilizerInputError("the step's inputs are too large to search (their sum overflows)")

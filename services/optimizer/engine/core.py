"""The grasping stabilizer (paper §III-E) as a fast, pure numpy core: no zenoh, no rerun, no torch.

Per control step, with the predictive model f folded into a few matrices
(:class:`grasp_stabilizer.shared.model.predictive_model.FoldedNetwork`):

1. Initial batch: ``C_const`` constant sequences evenly spaced in [u_min, u_max] and ``C_opt``
   copies of the previous solution shifted one step (last step repeated) plus uniform noise in
   [-init_noise, init_noise]. (choice) The first step of every candidate is the command already
   sent, ``u_opt[t]``, and is never changed: it went out the step before.
2. ``L_opt`` of every candidate in one batched forward pass; the best becomes ``u_opt``.
3. ``C_epoch`` times: ``g = dL_opt/du_opt`` (analytic backward through the folded network, first
   step masked); ``C_batch`` candidates ``u_opt - gamma * g/||g||`` with gamma evenly spaced in
   [0, gamma_max], clipped to [u_min, u_max]; keep the best. gamma = 0 is among them, so L_opt
   never rises.
4. Return ``u_opt[t+1]``, the command to send now.

The objective (:class:`LOptObjective`) and the search over it (:class:`GraspStabilizer`) are
separate, so other optimisers (sampling baselines) can share the same model and loss.
Buffers are preallocated and reused: at the paper's sizes a step is a few dozen small BLAS calls.

Two ways to run the same search (``stabilizer.cpu_kernel``): as numpy calls over the objective
(:meth:`GraspStabilizer.search`; any objective, any device), or compiled whole into one call
(:mod:`grasp_stabilizer.services.optimizer.engine.fused`, the default where numba is installed: ~5x
faster at the paper's sizes). :func:`step_batch` steps many hands' controllers together, one kernel
call per shared model with the hands' products stacked (each hand's result its result alone to
float32 rounding; bit for bit with ``stabilizer.stack_hands=false``).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from grasp_stabilizer.services.optimizer.engine.checks import StabilizerInputError, check_step_inputs, check_vector
from grasp_stabilizer.services.optimizer.engine.fused import Blocking, FusedNetwork, FusedSearch, blocking_for
from grasp_stabilizer.services.optimizer.engine.fused import available as fused_available
from grasp_stabilizer.services.optimizer.engine.fused import search_hands as fused_call
from grasp_stabilizer.services.optimizer.engine.objective import LOptObjective
from grasp_stabilizer.shared.contracts.config import Config
from grasp_stabilizer.shared.model.predictive_model import FoldedNetwork

_add_reduce = np.add.reduce

__all__ = [
    "GraspStabilizer",
    "StepJob",
    "search_fused",
    "LOptObjective",
    "StabilizerInputError",
    "StepResult",
    "check_step_inputs",
    "check_vector",
]


@dataclass
class StepResult:
    """One stabilizer step: the command to send and what the optimiser saw."""

    u_next: NDArray[np.float64]  # u_opt[t+1], model units, the command to send now
    u_seq: NDArray[np.float64] | None  # u_opt[t..t+T-1], (T, n_muscles); None for a controller without a plan
    l_opt: float | None  # L_opt of u_seq; None for a controller without a model (reactive)
    l_opt_initial: float | None  # best L_opt among the initial candidates
    epochs_run: int
    elapsed_ms: float
    flops: int  # floating-point work of this step (matmuls, forward and backward)
    rows_evaluated: int = 0  # candidate rows through the model: forward passes plus backward passes
    info: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def model_free(cls, u_next: NDArray[np.float64], t0: float, **info: Any) -> "StepResult":
        """The result of a controller without a model (no plan, no L_opt), timed from ``t0`` (perf_counter)."""
        return cls(
            u_next=u_next,
            u_seq=None,
            l_opt=None,
            l_opt_initial=None,
            epochs_run=0,
            elapsed_ms=(time.perf_counter() - t0) * 1e3,
            flops=0,
            info=info,
        )


_FUSED_NETS: dict[int, tuple[FoldedNetwork, FusedNetwork]] = {}
_FUSED_SEARCH: dict[tuple[Any, ...], FusedSearch] = {}


def fused_network_for(net: FoldedNetwork, objective: Any, sc: Any) -> FusedNetwork | None:
    """The fused kernel's copy of ``net`` when this stabilizer runs on it (``stabilizer.cpu_kernel``:
    ``auto`` - when numba is installed and the objective is the numpy core's in float32 - or
    ``fused``, which raises where it cannot run), else None (the search runs as numpy calls).
    One copy per model, shared by every hand on it (a few recent models are kept)."""
    if sc.cpu_kernel == "numpy" or type(objective) is not LOptObjective:
        return None
    ok, why = fused_available()
    if ok and sc.dtype != "float32":
        ok, why = False, f"it runs float32, stabilizer.dtype is {sc.dtype}"
    if ok and (not net.hidden_AT or objective.per_step != (sc.weight_per == "step")):
        ok, why = False, "the model has a single hidden layer" if not net.hidden_AT else "objective settings differ"
    if not ok:
        if sc.cpu_kernel == "fused":
            raise ValueError(f"stabilizer.cpu_kernel=fused cannot run: {why}")
        return None
    net = objective.net  # the network the objective searches over (with the holding rows, if any)
    hit = _FUSED_NETS.get(id(net))
    if hit is None or hit[0] is not net:
        while len(_FUSED_NETS) >= 8:
            _FUSED_NETS.pop(next(iter(_FUSED_NETS)))
        hit = _FUSED_NETS[id(net)] = (net, FusedNetwork(net, objective.keep_map))
    return hit[1]


def fused_search_for(cfg: Config) -> FusedSearch:
    """The kernel's search settings of ``cfg`` (one object per distinct setting: hands on the same
    settings and model share a kernel call)."""
    sc = cfg.stabilizer
    k = (
        sc.c_const,
        sc.c_opt,
        sc.c_batch,
        sc.c_epoch,
        sc.gamma_max,
        sc.c_loss,
        sc.c_min,
        sc.c_adj,
        sc.fix_first_step,
        sc.weight_per,
        sc.init_noise,
        cfg.limits.u_min,
        cfg.limits.u_max,
    )
    if k not in _FUSED_SEARCH:
        _FUSED_SEARCH[k] = FusedSearch(sc, cfg.limits.u_min, cfg.limits.u_max)
    return _FUSED_SEARCH[k]


class GraspStabilizer:
    """The paper's optimiser: keeps ``s_keep`` by choosing ``u[t+1]`` every control step.

    State between steps is the previous solution ``u_opt[t-1..t+T-2]`` (zeros at t = 0).
    ``rng`` draws the candidates' noise; the same seed gives the same commands.

    ``batchable``: the optimizer node may search this controller with other hands in one kernel
    call (``prepare``/``finish``); a subclass that overrides ``step`` is not, unless it declares it.
    """

    batchable = True

    def __init_subclass__(cls, **kw: Any) -> None:
        super().__init_subclass__(**kw)
        if "step" in cls.__dict__ and "batchable" not in cls.__dict__:
            cls.batchable = False  # its own step would be skipped by a batched search
        # a subclass's own work in the hooks (a target, a window, a reflex) is part of its step:
        # elapsed_ms runs from the start of its prepare to the end of its finish
        if "prepare" in cls.__dict__:
            inner_prepare = cls.__dict__["prepare"]

            @functools.wraps(inner_prepare)
            def prepare(self: Any, *a: Any, **k: Any) -> StepJob:
                t0 = time.perf_counter()
                job = inner_prepare(self, *a, **k)
                job.t0 = min(job.t0, t0)
                return job

            cls.prepare = prepare  # type: ignore[method-assign]
        if "finish" in cls.__dict__:
            inner_finish = cls.__dict__["finish"]

            @functools.wraps(inner_finish)
            def finish(self: Any, job: StepJob) -> StepResult:
                res = inner_finish(self, job)
                res.elapsed_ms = (time.perf_counter() - job.t0) * 1e3
                return res

            cls.finish = finish  # type: ignore[method-assign]

    def __init__(
        self,
        net: FoldedNetwork,
        cfg: Config,
        rng: np.random.Generator | int | None = 0,
        objective_factory: Callable[[int, Config], Any] | None = None,
    ):
        """``objective_factory(max_batch, cfg)`` gives the objective under the controller's own
        config (the optimizer service passes the one factory's, on the configured device); by
        default the numpy core's. ``cfg`` is taken through :meth:`configure` here, once."""
        cfg = self.configure(cfg)
        h = net.header
        if h.n_muscles != cfg.hand.n_muscles or h.contact_dim != cfg.hand.contact_dim or h.horizon_T != cfg.model.horizon_T:
            raise ValueError("model does not match the configured hand (n_muscles, contact_dim, T)")
        sc = cfg.stabilizer
        if net.A_u.dtype != np.dtype(sc.dtype):
            raise ValueError(f"network folded as {net.A_u.dtype}, config asks for {sc.dtype}")
        self.cfg = cfg
        self.sc = sc
        self.T, self.m = h.horizon_T, h.n_muscles
        self.u_min, self.u_max = cfg.limits.u_min, cfg.limits.u_max
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self.dtype = np.dtype(sc.dtype)
        n_init = sc.c_const + sc.c_opt
        batch = max(n_init, sc.c_batch)
        # on any device the algorithm below is unchanged: only the objective moves
        self.objective: Any = objective_factory(batch, cfg) if objective_factory else LOptObjective.for_config(net, cfg, batch)
        self.device = getattr(self.objective, "device_name", "numpy")
        self._gammas = np.linspace(0.0, sc.gamma_max, sc.c_batch).astype(self.dtype)[:, None]
        self._const_levels = np.linspace(self.u_min, self.u_max, sc.c_const)
        self._U0 = np.empty((n_init, self.T * self.m), self.dtype)
        self._Ug = np.empty((sc.c_batch, self.T * self.m), self.dtype)
        self.u_prev = np.zeros((self.T, self.m))
        self.step_index = 0
        self.fused_search = fused_search_for(cfg)
        self.fused = fused_network_for(net, self.objective, sc)
        # a torch objective searches many hands in one pass on its device (torch_objective.torch_search)
        self.torch_batch = bool(getattr(self.objective, "supports_batch", False))

    @staticmethod
    def configure(cfg: Config) -> Config:
        """The config this controller and its objective run under (a subclass's hook: e.g. its own
        ``C_min``); the service's config as it is here."""
        return cfg

    def use_model(self, net: FoldedNetwork, objective_factory: Callable[[int, Config], Any] | None = None) -> None:
        """Swap the model under a running controller (online adaptation): the previous solution,
        the step count and the random stream go on, so a swap does not restart the plan."""
        h = net.header
        if h.n_muscles != self.m or h.horizon_T != self.T or h.contact_dim != self.cfg.hand.contact_dim:
            raise ValueError("the new model does not match the running one (n_muscles, contact_dim, T)")
        sc = self.sc
        batch = max(sc.c_const + sc.c_opt, sc.c_batch)
        self.objective = (
            objective_factory(batch, self.cfg) if objective_factory else LOptObjective.for_config(net, self.cfg, batch)
        )
        self.fused = fused_network_for(net, self.objective, sc)
        self.torch_batch = bool(getattr(self.objective, "supports_batch", False))

    def reset(self, u_prev: NDArray[Any] | None = None) -> None:
        """Forget the previous solution (start of a new trial)."""
        self.u_prev = np.zeros((self.T, self.m)) if u_prev is None else np.array(u_prev, dtype=np.float64)
        self.step_index = 0

    def initial_candidates(self, u_sent: NDArray[np.float64], noise: NDArray[np.float64]) -> NDArray[Any]:
        """The initial batch ``(C_const + C_opt, T, m)``: constants, then shifted previous + noise."""
        sc = self.sc
        U = self._U0.reshape(-1, self.T, self.m)
        U[: sc.c_const] = self._const_levels[:, None, None]
        shifted = np.concatenate([self.u_prev[1:], self.u_prev[-1:]], axis=0)
        U[sc.c_const :] = shifted[None] + noise
        if sc.fix_first_step:
            U[:, 0, :] = u_sent
        np.clip(U, self.u_min, self.u_max, out=U)
        return U

    def draw_noise(self) -> NDArray[np.float64]:
        """The noise of the shifted candidates for one step, ``(C_opt, T, m)``; first step zero."""
        sc = self.sc
        # uniform(-a, a) is -a + 2a * random(): the same values, without uniform's argument handling
        noise = self.rng.random((sc.c_opt, self.T, self.m))
        noise *= 2.0 * sc.init_noise
        noise -= sc.init_noise
        if sc.fix_first_step:
            noise[:, 0, :] = 0.0
        return noise

    # --- one step: prepare (validate, draw), search (numpy calls or the fused kernel), finish ------------
    def prepare(
        self, s_t: Any, i_t: Any, s_keep: Any, u_sent: Any | None = None, noise: NDArray[np.float64] | None = None
    ) -> StepJob:
        """Validate a step's inputs (malformed or non-finite raises :class:`StabilizerInputError`)
        and draw its noise: everything of a step but the search, so that a batch of hands can be
        searched in one call (:func:`step_batch`)."""
        t0 = time.perf_counter()
        if u_sent is None:
            u_sent = self.u_prev[1] if self.step_index > 0 else np.zeros(self.m)
        if self.fused is None and not self.torch_batch:
            u_sent = self.objective.begin_step(s_t, i_t, s_keep, u_sent, self.u_min, self.u_max)
            s_t = i_t = s_keep = None  # bound into the objective
        else:
            s_t, i_t, s_keep, u_sent = check_step_inputs(
                self.objective.net.header, s_t, i_t, s_keep, u_sent, self.u_min, self.u_max
            )
        if noise is None:
            noise = self.draw_noise()
        return StepJob(t0=t0, s_t=s_t, i_t=i_t, s_keep=s_keep, u_sent=u_sent, noise=noise)

    @staticmethod
    def prepare_many(ctrls: list["GraspStabilizer"], args: list[tuple[Any, ...]]) -> list["StepJob | BaseException"]:
        """:meth:`prepare` for many plain stabilizers on the fused kernel at once: the inputs are
        stacked and checked in one pass (the checks cost a hand more than its share of the search
        otherwise). Any hand whose inputs are misshapen or not finite sends every hand through
        :meth:`prepare` on its own, so each refusal says what it says alone."""
        t0 = time.perf_counter()
        h = ctrls[0].fused.net.header  # type: ignore[union-attr]
        dims = (h.contact_dim, h.context_control_dim, h.contact_dim)

        def one_by_one() -> list[StepJob | BaseException]:
            out: list[StepJob | BaseException] = []
            for c, a in zip(ctrls, args):
                try:
                    out.append(c.prepare(*a))
                except Exception as err:  # noqa: BLE001 - this hand's step alone fails
                    out.append(err)
            return out

        n_s, n_i, m = dims[0], dims[1], h.n_muscles
        o_i, o_k, o_u = n_s, n_s + n_i, 2 * n_s + n_i
        buf = np.empty((len(ctrls), o_u + m))  # every hand's s_t | i_t | s_keep | u_sent, one row each
        for k, (c, a) in enumerate(zip(ctrls, args)):
            u = a[3] if a[3] is not None else c.u_prev[1] if c.step_index > 0 else None
            # shapes first: an assignment would broadcast a scalar or a (1,) array into a row
            if (
                np.shape(a[0]) != (n_s,)
                or np.shape(a[1]) != (n_i,)
                or np.shape(a[2]) != (n_s,)
                or (u is not None and np.shape(u) != (m,))
            ):
                return one_by_one()
            row = buf[k]
            try:
                row[:o_i], row[o_i:o_k], row[o_k:o_u] = a[0], a[1], a[2]
                row[o_u:] = 0.0 if u is None else u
            except (ValueError, TypeError):
                return one_by_one()
        # one reduction before any noise is drawn (a refused hand's random stream must not move): a
        # NaN or inf anywhere makes the sum non-finite, and a sum that merely overflowed sends the
        # hands to the exact per-hand check, which clears it. Clipping u_sent is the kernel's.
        if not math.isfinite(_add_reduce(buf.ravel())):
            return one_by_one()
        c0 = ctrls[0]
        # every hand's noise from its own stream into one array, scaled once with draw_noise's own
        # operations (so its values are draw_noise's to the bit)
        sc = c0.sc
        noise = np.empty((len(ctrls), sc.c_opt, c0.T, c0.m))
        for k, c in enumerate(ctrls):
            c.rng.random(out=noise[k])
        noise *= 2.0 * sc.init_noise
        noise -= sc.init_noise
        if sc.fix_first_step:
            noise[:, :, 0, :] = 0.0
        return [
            StepJob(
                t0=t0,
                s_t=buf[k, :o_i],
                i_t=buf[k, o_i:o_k],
                s_keep=buf[k, o_k:o_u],
                u_sent=buf[k, o_u:],
                noise=noise[k],
                bulk=(buf, noise, k),
            )
            for k in range(len(ctrls))
        ]

    def search(self, job: StepJob) -> None:
        """The search over the numpy objective, one call per array operation (a torch objective
        searches with its own batched pass)."""
        if self.torch_batch:
            self.objective.search_many([(self, job)])
            return
        obj = self.objective
        U0 = self.initial_candidates(job.u_sent, job.noise).reshape(self._U0.shape)
        losses = obj.evaluate(U0)
        b = int(np.argmin(losses))
        best_l = float(losses[b])
        l_initial = best_l
        u_opt = U0[b].copy()
        g = obj.gradient(b) if self.sc.c_epoch > 0 else None
        epochs = 0
        for epoch in range(self.sc.c_epoch):
            assert g is not None
            if self.sc.fix_first_step:
                g[: self.m] = 0.0  # u_opt[t] is already on its way to the hand
            norm = float(np.sqrt(np.dot(g, g)))
            epochs = epoch + 1
            if not np.isfinite(norm) or norm == 0.0:
                break  # no descent direction: every gamma gives u_opt itself
            Ug = self._Ug
            g *= 1.0 / norm
            np.multiply(self._gammas, g, out=Ug)
            np.subtract(u_opt, Ug, out=Ug)
            np.minimum(Ug, self.u_max, out=Ug)  # clip, as two ufuncs: np.clip's wrapper costs more
            np.maximum(Ug, self.u_min, out=Ug)
            losses = obj.evaluate(Ug)
            b = int(np.argmin(losses))
            # argmin keeps the first of equal values, i.e. gamma = 0 on a tie: L_opt never rises.
            best_l = float(losses[b])
            u_opt = Ug[b].copy()
            if epoch + 1 < self.sc.c_epoch:
                g = obj.gradient(b)
        job.u_opt, job.l_opt, job.l_initial, job.epochs = u_opt, best_l, l_initial, epochs
        job.rows = obj.n_forward_rows + obj.n_backward
        job.flops = obj.flops_per_row() * job.rows

    def finish(self, job: StepJob) -> StepResult:
        """The step's result from a searched job; the solution becomes the next step's start."""
        assert job.u_opt is not None, "finish() before the job was searched"
        u_seq = np.asarray(job.u_opt, dtype=np.float64).reshape(self.T, self.m)
        self.u_prev = u_seq
        self.step_index += 1
        info = {"batch_hands": job.batch} if job.batch > 1 else {}
        return StepResult(
            u_next=u_seq[1].copy() if self.T > 1 else u_seq[0].copy(),
            u_seq=u_seq,
            l_opt=job.l_opt,
            l_opt_initial=job.l_initial,
            epochs_run=job.epochs,
            elapsed_ms=(time.perf_counter() - job.t0) * 1e3,
            flops=job.flops,
            rows_evaluated=job.rows,
            info=info,
        )

    def step(
        self,
        s_t: Any,
        i_t: Any,
        s_keep: Any,
        u_sent: Any | None = None,
        noise: NDArray[np.float64] | None = None,
    ) -> StepResult:
        """Optimise ``u[t..t+T-1]`` for state ``(s_t, i_t)`` and return ``u_opt[t+1]``.

        ``u_sent`` is the command already in effect for this step (default: the previous
        solution's ``u[t]``); pass what the hand really applied when it was clamped on the way.
        ``noise`` overrides the random draw (tests use it to compare implementations).
        """
        job = self.prepare(s_t, i_t, s_keep, u_sent, noise)
        if self.torch_batch:
            self.objective.search_many([(self, job)])
        elif self.fused is None:
            self.search(job)
        elif search_fused([(self, job)]):  # checked finite above: only a sum that overflowed gets here
            raise StabilizerInputError("the step's inputs are too large to search (their sum overflows)")
        return self.finish(job)


@dataclass
class StepJob:
    """One hand's step between :meth:`GraspStabilizer.prepare` and :meth:`GraspStabilizer.finish`:
    its validated inputs (model units, float64), then what the search found."""

    t0: float  # perf_counter at prepare: elapsed_ms counts from here
    s_t: NDArray[np.float64] | None
    i_t: NDArray[np.float64] | None
    s_keep: NDArray[np.float64] | None
    u_sent: NDArray[np.float64]
    noise: NDArray[np.float64]  # (C_opt, T, m)
    u_opt: NDArray[Any] | None = None  # (T*m,) the best sequence found
    l_opt: float | None = None
    l_initial: float | None = None
    epochs: int = 0
    flops: int = 0
    rows: int = 0  # forward + backward rows
    batch: int = 1  # how many hands shared the kernel call
    bulk: Any = None  # (inputs, noise, row): the arrays :meth:`GraspStabilizer.prepare_many` stacked this job into


def search_fused(pairs: list[tuple["GraspStabilizer", StepJob]]) -> list[tuple["GraspStabilizer", StepJob]]:
    """Search every job in one kernel call per (model, settings) group (see
    :mod:`grasp_stabilizer.services.optimizer.engine.fused`). Returns the pairs of groups the kernel
    refused (an input not finite: it checks them, and clips u_sent, in one compiled pass); their
    jobs are not searched."""
    refused: list[tuple[GraspStabilizer, StepJob]] = []
    groups: dict[tuple[int, int], list[tuple[GraspStabilizer, StepJob]]] = {}
    for st, job in pairs:
        assert st.fused is not None and st.fused_search is not None
        groups.setdefault((id(st.fused), id(st.fused_search)), []).append((st, job))
    for group in groups.values():
        fn, fs = group[0][0].fused, group[0][0].fused_search
        assert fn is not None and fs is not None
        H = len(group)
        b0 = group[0][1].bulk
        if (
            b0 is not None
            and len(b0[0]) == H
            and all(j.bulk is not None and j.bulk[0] is b0[0] and j.bulk[2] == k for k, (_, j) in enumerate(group))
        ):
            # the group is one prepare_many's batch, in order: the kernel takes its arrays as they are
            inp, noise = b0[0], b0[1].reshape(H, b0[1].shape[1], fn.T * fn.m)
        else:
            inp = np.array([np.concatenate([j.s_t, j.i_t, j.s_keep, j.u_sent]) for _, j in group])  # type: ignore[list-item]
            noise = np.array([j.noise.reshape(j.noise.shape[0], fn.T * fn.m) for _, j in group])
        u_prev = np.array([st.u_prev.reshape(-1) for st, _ in group])
        if H == 1 or all(st.sc.stack_hands for st, _ in group):
            res = fused_call(fn, fs, inp, u_prev, noise, blocking_for(fn, fs, H))
            parts = [(group, res)]
        else:  # each hand's own products: bit-identical to it alone
            parts = [
                ([group[k]], fused_call(fn, fs, inp[k : k + 1], u_prev[k : k + 1], noise[k : k + 1], Blocking()))
                for k in range(H)
            ]
        for members, res in parts:
            if res is None:  # an input that is not finite: step_batch checks these hands one by one
                refused.extend(members)
                continue
            u_out, l_out, l0_out, counts = res
            l_h, l0_h, c_h = l_out.tolist(), l0_out.tolist(), counts.tolist()
            for k, (_, job) in enumerate(members):
                job.u_opt, job.l_opt, job.l_initial = u_out[k], l_h[k], l0_h[k]
                job.epochs, job.rows, job.batch = c_h[k][0], c_h[k][1] + c_h[k][2], H
                job.flops = fn.flops_per_row * job.rows
    return refused

"""The stabilizer's whole control step as one compiled kernel (numba), for one hand or many.

Why: at the paper's sizes a step is ~12.8 MFLOP in ~250 small array operations; as numpy calls the
interpreter's per-call overhead (a few microseconds each) costs several times the arithmetic. Here
the search of :class:`grasp_stabilizer.services.optimizer.engine.core.GraspStabilizer` (initial batch,
``C_epoch`` gradient steps with a line search each) runs in one call: the matrix products go to
BLAS (sgemm/sgemv through scipy's BLAS, which numba uses for ``np.dot``), everything between them
is compiled loops, and ``tanh`` is a rational approximation the compiler vectorises (Eigen's float
``tanh``: max error ~2.4e-7 absolute, below float32 resolution of the values it feeds).

Many hands, one call: ``fused_step`` takes H hands stacked and runs each one's search with exactly
the calls a single hand makes (the same BLAS shapes on the same data), so a hand's commands are
bit-identical whether it is stepped alone or beside others - batching changes throughput, never
results. (Stacking the hands' rows into one large sgemm would be faster still, but BLAS gives a
row different bits depending on how many rows share the call; see the unit test.)

float32 only (the fast path's purpose); float64 configs run the numpy core. Without numba the
numpy core runs and :func:`available` says why.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from numpy.typing import NDArray

try:  # numba (and scipy, whose BLAS numba calls for np.dot) are in the `ml` extra
    import numba as _nb
    import scipy.linalg.cython_blas  # noqa: F401 - numba's np.dot needs it loaded

    _IMPORT_ERROR = ""
except ImportError as _err:  # pragma: no cover - exercised where the extra is absent
    _nb = None
    _IMPORT_ERROR = f"{_err.name or _err} is not installed (pip install 'grasp-stabilizer[ml]')"

#: Fast-math flags of the kernel: reassociation and FMA contraction (vectorised reductions) but not
#: 'nnan'/'ninf', so the kernel still sees a diverged model's NaN and stops the search as the numpy
#: core does.
_FLAGS = {"reassoc", "contract", "arcp", "nsz", "afn"}


def available() -> tuple[bool, str]:
    """Whether the fused kernel can run here, and if not why (shown in the optimizer's log)."""
    if _nb is None:
        return False, _IMPORT_ERROR
    if os.environ.get("GS_NO_NUMBA"):
        return False, "disabled by GS_NO_NUMBA"
    return True, ""


def flops_per_row(A_u: NDArray[Any], hidden_AT: tuple[NDArray[Any], ...], out_AT: NDArray[Any]) -> int:
    """FLOPs of one candidate's forward pass as the kernel does it (a backward row costs the same
    matrix work): the layers' multiply-adds, and the two command penalties as 6 flops per value."""
    mats = [A_u, *hidden_AT, out_AT]
    return int(sum(2 * a.shape[0] * a.shape[1] for a in mats) + 6 * A_u.shape[0])


if _nb is not None:
    _jit = _nb.njit(fastmath=_FLAGS, error_model="numpy", cache=True, nogil=True)

    @_nb.njit(fastmath=_FLAGS, error_model="numpy", cache=True, inline="always")
    def _tanh(x: Any) -> Any:  # pragma: no cover - compiled
        # Eigen's generic_fast_tanh_float: a 13/6 rational minimax fit, saturated beyond |x| = 7.9
        hi = np.float32(7.90531110763549805)
        x = hi if x > hi else x
        x = -hi if x < -hi else x
        x2 = x * x
        p = np.float32(-2.76076847742355e-16)
        p = p * x2 + np.float32(2.00018790482477e-13)
        p = p * x2 + np.float32(-8.60467152213735e-11)
        p = p * x2 + np.float32(5.12229709037114e-08)
        p = p * x2 + np.float32(1.48572235717979e-05)
        p = p * x2 + np.float32(6.37261928875436e-04)
        p = p * x2 + np.float32(4.89352455891786e-03)
        q = np.float32(1.19825839466702e-06)
        q = q * x2 + np.float32(1.18534705686654e-04)
        q = q * x2 + np.float32(2.26843463243900e-03)
        q = q * x2 + np.float32(4.89352518554385e-03)
        return (p * x) / q

    @_jit
    def _forward(
        U, A_u, c1, hidden_AT, hidden_c, out_AT, out_c, acts, d, neg, loss, c_loss, c_min, c_adj, m, n_s, per_step
    ):  # pragma: no cover - compiled
        """L_opt of every row of U; keeps each layer's tanh output in acts[k] (for the gradient), d and neg."""
        B = U.shape[0]
        t = np.dot(U, A_u)
        for i in range(B):
            for j in range(t.shape[1]):
                t[i, j] = _tanh(t[i, j] + c1[j])
        acts[0] = t  # np.dot made a fresh array: keep it, no copy
        for k in range(len(hidden_AT)):
            c = hidden_c[k]
            t = np.dot(t, hidden_AT[k])
            for i in range(B):
                for j in range(t.shape[1]):
                    t[i, j] = _tanh(t[i, j] + c[j])
            acts[k + 1] = t
        y = np.dot(t, out_AT)
        n_out = y.shape[1]
        n_u = U.shape[1]
        w = np.float32(c_loss - 1.0)
        for i in range(B):
            s_sq = np.float32(0.0)
            for j in range(n_out):
                v = y[i, j] + out_c[j]
                d[i, j] = v
                s_sq += v * v
            s_neg = np.float32(0.0)
            if per_step:  # C_loss on a whole predicted step when its summed deviation is below
                for st in range(n_out // n_s):
                    tot = np.float32(0.0)
                    for e in range(n_s):
                        tot += d[i, st * n_s + e]
                    below = tot < 0.0
                    for e in range(n_s):
                        v = d[i, st * n_s + e] if below else np.float32(0.0)
                        neg[i, st * n_s + e] = v
                        s_neg += v * v
            else:
                for j in range(n_out):
                    v = d[i, j] if d[i, j] < 0.0 else np.float32(0.0)
                    neg[i, j] = v
                    s_neg += v * v
            # C_min ||u||^2 + C_adj ||u[k] - u[k+1]||^2 (the quadratic form u^T Q u, without Q)
            s_u = np.float32(0.0)
            for j in range(n_u):
                s_u += U[i, j] * U[i, j]
            s_adj = np.float32(0.0)
            for j in range(n_u - m):
                e = U[i, j] - U[i, j + m]
                s_adj += e * e
            loss[i] = s_sq + w * s_neg + np.float32(c_min) * s_u + np.float32(c_adj) * s_adj

    @_jit
    def _gradient(b, u, A_u, hidden_AT, out_AT, acts, d, neg, c_loss, c_min, c_adj, m, g):  # pragma: no cover
        """dL_opt/du at row b of the last _forward (u: that row), into g."""
        n_out = d.shape[1]
        delta = np.empty(n_out, d.dtype)
        w = np.float32(c_loss - 1.0)
        for j in range(n_out):
            delta[j] = d[b, j] + w * neg[b, j]
        g_t = np.dot(out_AT, delta)
        for k in range(len(hidden_AT), -1, -1):
            tk = acts[k]
            for j in range(g_t.shape[0]):
                x = tk[b, j]
                g_t[j] = g_t[j] * (np.float32(1.0) - x * x)  # tanh' = 1 - t^2
            if k > 0:
                g_t = np.dot(hidden_AT[k - 1], g_t)
            else:
                g_t = np.dot(A_u, g_t)
        n_u = u.shape[0]
        for j in range(n_u):  # + Q u: C_min u + C_adj D^T D u
            q = np.float32(c_min) * u[j]
            if j + m < n_u:
                q += np.float32(c_adj) * (u[j] - u[j + m])
            if j - m >= 0:
                q += np.float32(c_adj) * (u[j] - u[j - m])
            g[j] = np.float32(2.0) * (g_t[j] + q)

    @_jit
    def _search(
        A_si,
        A_u,
        c_first,
        hidden_AT,
        hidden_c,
        out_AT,
        out_c0,
        si,
        keep,
        u_prev,
        u_sent,
        noise,
        const_levels,
        gammas,
        u_min,
        u_max,
        c_loss,
        c_min,
        c_adj,
        c_epoch,
        m,
        n_s,
        fix_first,
        per_step,
        u_out,
        l_out,
        l0_out,
        counts,
    ):  # pragma: no cover - compiled
        """One hand's step (see core.GraspStabilizer.step); counts: epochs, forward rows, backward rows."""
        n_u = u_prev.shape[0]
        T = n_u // m
        c_const = const_levels.shape[0]
        c_opt = noise.shape[0]
        n0 = c_const + c_opt
        c_batch = gammas.shape[0]
        rows = max(n0, c_batch)
        dt = A_u.dtype
        # the (s_t, i_t) part of the first layer is the same for every candidate: once per step;
        # the output layer emits d = (s_pred - s_keep) / sqrt(T) directly
        c1 = np.dot(si, A_si) + c_first
        out_c = np.empty(out_c0.shape[0], dt)
        for j in range(out_c.shape[0]):
            out_c[j] = out_c0[j] - keep[j % n_s] * np.float32(1.0 / np.sqrt(T))
        acts = [np.empty((0, A_u.shape[1]), dt)]  # per layer, replaced by each _forward
        for k in range(len(hidden_AT)):
            acts.append(np.empty((0, hidden_AT[k].shape[1]), dt))
        d = np.empty((rows, out_AT.shape[1]), dt)
        neg = np.empty_like(d)
        loss = np.empty(rows, dt)
        U = np.empty((n0, n_u), dt)
        for r in range(c_const):
            U[r, :] = const_levels[r]
        for r in range(c_opt):  # the previous solution shifted one step (last repeated) + noise
            for j in range(n_u):
                src = j + m if j + m < n_u else j
                U[c_const + r, j] = u_prev[src] + noise[r, j]
        for r in range(n0):
            if fix_first:  # u_opt[t] already went out: every candidate starts with it
                for j in range(m):
                    U[r, j] = u_sent[j]
            for j in range(n_u):
                v = U[r, j]
                U[r, j] = u_min if v < u_min else (u_max if v > u_max else v)
        _forward(U, A_u, c1, hidden_AT, hidden_c, out_AT, out_c, acts, d, neg, loss[:n0], c_loss, c_min, c_adj, m, n_s, per_step)
        n_fwd, n_bwd = n0, 0
        b = 0
        for r in range(1, n0):  # argmin: the first of equal values
            if loss[r] < loss[b]:
                b = r
        best = loss[b]
        l0_out[0] = best
        u_opt = U[b].copy()
        g = np.empty(n_u, dt)
        Ug = np.empty((c_batch, n_u), dt)
        epochs = 0
        if c_epoch > 0:
            _gradient(b, u_opt, A_u, hidden_AT, out_AT, acts, d, neg, c_loss, c_min, c_adj, m, g)
            n_bwd += 1
        for epoch in range(c_epoch):
            if fix_first:
                g[:m] = 0.0
            norm = np.float32(0.0)
            for j in range(n_u):
                norm += g[j] * g[j]
            norm = np.sqrt(norm)
            epochs = epoch + 1
            if not np.isfinite(norm) or norm == 0.0:
                break  # no descent direction: every gamma gives u_opt itself
            inv = np.float32(1.0) / norm
            for r in range(c_batch):
                for j in range(n_u):
                    v = u_opt[j] - gammas[r] * (g[j] * inv)
                    Ug[r, j] = u_min if v < u_min else (u_max if v > u_max else v)
            _forward(
                Ug,
                A_u,
                c1,
                hidden_AT,
                hidden_c,
                out_AT,
                out_c,
                acts,
                d,
                neg,
                loss[:c_batch],
                c_loss,
                c_min,
                c_adj,
                m,
                n_s,
                per_step,
            )
            n_fwd += c_batch
            b = 0
            for r in range(1, c_batch):  # gamma = 0 wins ties: L_opt never rises
                if loss[r] < loss[b]:
                    b = r
            best = loss[b]
            u_opt[:] = Ug[b]
            if epoch + 1 < c_epoch:
                _gradient(b, u_opt, A_u, hidden_AT, out_AT, acts, d, neg, c_loss, c_min, c_adj, m, g)
                n_bwd += 1
        u_out[:] = u_opt
        l_out[0] = best
        counts[0], counts[1], counts[2] = epochs, n_fwd, n_bwd

    @_jit
    def _search_many(
        A_si,
        A_u,
        c_first,
        hidden_AT,
        hidden_c,
        out_AT,
        out_c0,
        si,
        keep,
        u_prev,
        u_sent,
        noise,
        const_levels,
        gammas,
        u_min,
        u_max,
        c_loss,
        c_min,
        c_adj,
        c_epoch,
        m,
        n_s,
        fix_first,
        per_step,
        u_out,
        l_out,
        l0_out,
        counts,
    ):  # pragma: no cover - compiled
        for h in range(si.shape[0]):
            _search(
                A_si,
                A_u,
                c_first,
                hidden_AT,
                hidden_c,
                out_AT,
                out_c0,
                si[h],
                keep[h],
                u_prev[h],
                u_sent[h],
                noise[h],
                const_levels,
                gammas,
                u_min,
                u_max,
                c_loss,
                c_min,
                c_adj,
                c_epoch,
                m,
                n_s,
                fix_first,
                per_step,
                u_out[h],
                l_out[h : h + 1],
                l0_out[h : h + 1],
                counts[h],
            )


class FusedNetwork:
    """A folded network's weights in the kernel's layout (float32, contiguous, output pre-scaled by
    1/sqrt(T)); built once per model and shared by every hand that runs it."""

    def __init__(self, net: Any):
        h = net.header
        f = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
        self.net = net
        self.T, self.m, self.n_s = h.horizon_T, h.n_muscles, h.contact_dim
        scale = np.float32(1.0 / np.sqrt(self.T))
        self.A_si, self.A_u, self.c_first = f(net.A_si), f(net.A_u), f(net.c_first)
        self.hidden_AT = tuple(f(a) for a in net.hidden_AT)
        self.hidden_c = tuple(f(c) for c in net.hidden_c)
        self.out_AT = f(net.out_AT * scale)
        self.out_c = f(net.out_c * scale)
        self.flops_per_row = flops_per_row(self.A_u, self.hidden_AT, self.out_AT)


class FusedSearch:
    """The search's fixed settings (from ``stabilizer.*``) as the kernel takes them."""

    def __init__(self, sc: Any, u_min: float, u_max: float):
        self.const_levels = np.linspace(u_min, u_max, sc.c_const).astype(np.float32)
        self.gammas = np.linspace(0.0, sc.gamma_max, sc.c_batch).astype(np.float32)
        self.u_min, self.u_max = np.float32(u_min), np.float32(u_max)
        self.c_loss, self.c_min, self.c_adj = float(sc.c_loss), float(sc.c_min), float(sc.c_adj)
        self.c_epoch, self.c_opt = int(sc.c_epoch), int(sc.c_opt)
        self.fix_first, self.per_step = bool(sc.fix_first_step), sc.weight_per == "step"


def fused_step(
    fn: FusedNetwork,
    fs: FusedSearch,
    si: NDArray[Any],
    keep: NDArray[Any],
    u_prev: NDArray[Any],
    u_sent: NDArray[Any],
    noise: NDArray[Any],
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32], NDArray[np.int64]]:
    """H hands' steps in one call, all on the model ``fn``: ``si (H, n_s + n_i)`` the states,
    ``keep (H, n_s)`` their ``s_keep``, ``u_prev (H, T*m)`` the previous solutions, ``u_sent (H, m)``,
    ``noise (H, C_opt, T*m)``. Returns ``u_opt (H, T*m)``, ``L_opt (H,)``, the best initial
    ``L_opt (H,)`` and counts ``(H, 3)``: epochs run, forward rows, backward rows."""
    H = si.shape[0]
    f = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
    u_out = np.empty((H, fn.T * fn.m), np.float32)
    l_out = np.empty(H, np.float32)
    l0_out = np.empty(H, np.float32)
    counts = np.zeros((H, 3), np.int64)
    _search_many(
        fn.A_si,
        fn.A_u,
        fn.c_first,
        fn.hidden_AT,
        fn.hidden_c,
        fn.out_AT,
        fn.out_c,
        f(si),
        f(keep),
        f(u_prev),
        f(u_sent),
        f(noise),
        fs.const_levels,
        fs.gammas,
        fs.u_min,
        fs.u_max,
        fs.c_loss,
        fs.c_min,
        fs.c_adj,
        fs.c_epoch,
        fn.m,
        fn.n_s,
        fs.fix_first,
        fs.per_step,
        u_out,
        l_out,
        l0_out,
        counts,
    )
    return u_out, l_out, l0_out, counts


def warm_up(n_hidden_layers: int = 3) -> float:
    """Compile the kernel (or load it from numba's cache) for a network with ``n_hidden_layers``
    hidden layers; returns the seconds it took. The optimizer calls this at start, before it says
    it is up, so no control step ever waits on the compiler (a first compile takes ~10 s, a cached
    load well under one)."""
    import time

    t0 = time.perf_counter()
    if not available()[0]:
        return 0.0
    rng = np.random.default_rng(0)
    T, m, n_s, n_i, w = 2, 1, 1, 1, 3
    A = lambda *s: rng.normal(0, 0.1, s).astype(np.float32)  # noqa: E731
    hidden = tuple(A(w, w) for _ in range(n_hidden_layers - 1))
    _search_many(
        A(n_s + n_i, w),
        A(T * m, w),
        A(w),
        hidden,
        tuple(A(w) for _ in hidden),
        A(w, T * n_s),
        A(T * n_s),
        A(1, n_s + n_i),
        A(1, n_s),
        A(1, T * m),
        A(1, m),
        A(1, 1, T * m),
        np.zeros(1, np.float32),
        np.zeros(1, np.float32),
        np.float32(-1),
        np.float32(1),
        10.0,
        0.1,
        0.1,
        1,
        m,
        n_s,
        True,
        False,
        np.empty((1, T * m), np.float32),
        np.empty(1, np.float32),
        np.empty(1, np.float32),
        np.zeros((1, 3), np.int64),
    )
    return time.perf_counter() - t0


if __name__ == "__main__":  # python -m grasp_stabilizer.services.optimizer.engine.fused: fill numba's cache
    ok, why = available()
    print(f"fused kernel compiled in {warm_up():.1f} s" if ok else f"fused kernel unavailable: {why}")

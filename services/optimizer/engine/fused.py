"""The stabilizer's whole control step as one compiled kernel (numba), for one hand or many.

Why: at the paper's sizes a step is ~12.8 MFLOP in ~250 small array operations; as numpy calls the
interpreter's per-call overhead (a few microseconds each) costs several times the arithmetic. Here
the search of :class:`grasp_stabilizer.services.optimizer.engine.core.GraspStabilizer` (initial batch,
``C_epoch`` gradient steps with a line search each) runs in one call: the matrix products go to
BLAS (sgemm/sgemv through scipy's BLAS, which numba uses for ``np.dot``), everything between them
is compiled loops, and ``tanh`` is a rational approximation the compiler vectorises (Eigen's float
``tanh``: max error ~2.4e-7 absolute, below float32 resolution of the values it feeds).

Many hands, one call: :func:`search_hands` takes H hands stacked and runs their searches in lockstep, so
every stage's products go through once for all of them (the initial batch, each line search, each
gradient), cut into products of whole hands by a blocking measured on the CPU it runs on
(:func:`tune`). BLAS rounds a row differently with other rows beside it, so a hand's results
then equal its results alone to float32 rounding, not bit for bit (tested per step on identical
inputs); with ``stabilizer.stack_hands=false`` the caller (core.search_fused) runs each hand's own products,
bit-identical to the hand alone. A hand alone is always one product a layer: its runs repeat
bit for bit per seed whatever the blocking.

float32 only (the fast path's purpose); float64 configs run the numpy core. Without numba the
numpy core runs and :func:`available` says why.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray


def _prefer_wide_vectors() -> None:
    """On a CPU with AVX-512, LLVM's tuning for most Intel cores still prefers 256-bit vectors (a
    guard against the clock drop of early AVX-512 parts); the kernel's elementwise loops (tanh, the
    loss) ran 1.8x faster at 512 bits on an AVX-512 Xeon (docs/scaling.md), and the BLAS beside them
    uses 512-bit vectors anyway. So numba compiles with ``-prefer-256-bit`` there, unless the user
    set ``NUMBA_CPU_FEATURES`` or numba was imported before this module."""
    import sys

    if "NUMBA_CPU_FEATURES" in os.environ or "numba" in sys.modules or os.environ.get("GS_NUMBA_256"):
        return
    try:
        import llvmlite.binding as ll

        features = ll.get_host_cpu_features()
    except Exception:  # noqa: BLE001 - no llvmlite or no host info: numba's defaults
        return
    if features.get("avx512f"):
        os.environ["NUMBA_CPU_FEATURES"] = features.flatten() + ",-prefer-256-bit"


_prefer_wide_vectors()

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
    def _matvec(W, v, out, t, scale):  # pragma: no cover - compiled
        """out = W @ v, four rows at a time (one pass over v per four rows), each output times
        (1 - t^2) when ``scale`` (tanh's derivative at the layer's output t, fused in). At these sizes
        a matrix-vector product is bound by reading W; BLAS's gemv reads it no faster and its call
        costs as much as the arithmetic."""
        K, N = W.shape
        K4 = K - K % 4
        one = np.float32(1.0)
        for i in range(0, K4, 4):
            s0 = np.float32(0.0)
            s1 = np.float32(0.0)
            s2 = np.float32(0.0)
            s3 = np.float32(0.0)
            for j in range(N):
                x = v[j]
                s0 += W[i, j] * x
                s1 += W[i + 1, j] * x
                s2 += W[i + 2, j] * x
                s3 += W[i + 3, j] * x
            if scale:
                s0 *= one - t[i] * t[i]
                s1 *= one - t[i + 1] * t[i + 1]
                s2 *= one - t[i + 2] * t[i + 2]
                s3 *= one - t[i + 3] * t[i + 3]
            out[i], out[i + 1], out[i + 2], out[i + 3] = s0, s1, s2, s3
        for i in range(K4, K):
            s = np.float32(0.0)
            for j in range(N):
                s += W[i, j] * v[j]
            out[i] = s * (one - t[i] * t[i]) if scale else s

    @_jit
    def _rows(
        X, r0, r1, rh, A_u, c1, hidden_AT, hidden_c, out_AT, out_c, acts, d, neg, loss, c_loss, c_min, c_adj, m, n_s, per_step
    ):  # pragma: no cover - compiled
        """Rows r0..r1 of X through the network in one product per layer: each layer's tanh output
        into acts[k][r0:r1] (for the gradient), the deviation d, its penalised part neg and L_opt
        into loss[r0:r1]. rh[r] is row r's hand (its first-layer offset c1 and s_keep in out_c)."""
        a = acts[0][r0:r1]
        np.dot(X[r0:r1], A_u, a)
        for i in range(r1 - r0):
            c = c1[rh[r0 + i]]
            row = a[i]
            for j in range(row.shape[0]):
                row[j] = _tanh(row[j] + c[j])
        for k in range(len(hidden_AT)):
            b = acts[k + 1][r0:r1]
            np.dot(a, hidden_AT[k], b)
            c = hidden_c[k]
            for i in range(r1 - r0):
                row = b[i]
                for j in range(row.shape[0]):
                    row[j] = _tanh(row[j] + c[j])
            a = b
        y = d[r0:r1]
        np.dot(a, out_AT, y)
        n_out = y.shape[1]
        n_u = X.shape[1]
        w = np.float32(c_loss - 1.0)
        for i in range(r0, r1):
            oc = out_c[rh[i]]
            s_sq = np.float32(0.0)
            for j in range(n_out):
                v = d[i, j] + oc[j]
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
                s_u += X[i, j] * X[i, j]
            s_adj = np.float32(0.0)
            for j in range(n_u - m):
                e = X[i, j] - X[i, j + m]
                s_adj += e * e
            loss[i] = s_sq + w * s_neg + np.float32(c_min) * s_u + np.float32(c_adj) * s_adj

    @_jit
    def _forward(
        X,
        n_hands,
        per_hand,
        per_call,
        rh,
        A_u,
        c1,
        hidden_AT,
        hidden_c,
        out_AT,
        out_c,
        acts,
        d,
        neg,
        loss,
        c_loss,
        c_min,
        c_adj,
        m,
        n_s,
        per_step,
    ):  # pragma: no cover - compiled
        """The first n_hands * per_hand rows of X (per_hand rows a hand, hand after hand), per_call
        hands in each product: a call never splits a hand, so a hand alone is one call a layer."""
        for h0 in range(0, n_hands, per_call):
            h1 = min(n_hands, h0 + per_call)
            _rows(
                X,
                h0 * per_hand,
                h1 * per_hand,
                rh,
                A_u,
                c1,
                hidden_AT,
                hidden_c,
                out_AT,
                out_c,
                acts,
                d,
                neg,
                loss,
                c_loss,
                c_min,
                c_adj,
                m,
                n_s,
                per_step,
            )

    @_jit
    def _gradients(
        n,
        rows,
        U,
        hands,
        A_u,
        A_uT,
        hidden_AT,
        hidden_A,
        out_AT,
        out_A,
        acts,
        d,
        neg,
        gbuf,
        c_loss,
        c_min,
        c_adj,
        m,
        stack_min,
        g,
    ):  # pragma: no cover - compiled
        """dL_opt/du at rows[:n] of the last forward (U[hands[k]]: row k's sequence) into g[hands[k]].
        n >= stack_min: the n rows in one product a layer (against the transposed weights A_uT,
        hidden_A, out_A); fewer: one matrix-vector product a row and layer."""
        n_out = d.shape[1]
        n_u = U.shape[1]
        w = np.float32(c_loss - 1.0)
        L = len(hidden_AT)
        if n >= stack_min:
            delta = gbuf[L + 1][:n]
            for k in range(n):
                for j in range(n_out):
                    delta[k, j] = d[rows[k], j] + w * neg[rows[k], j]
            cur = gbuf[L][:n]
            np.dot(delta, out_A, cur)
            for layer in range(L, -1, -1):
                tk = acts[layer]
                for k in range(n):
                    rk = cur[k]
                    for j in range(rk.shape[0]):
                        x = tk[rows[k], j]
                        rk[j] = rk[j] * (np.float32(1.0) - x * x)  # tanh' = 1 - t^2
                nxt = gbuf[layer - 1][:n] if layer > 0 else gbuf[L + 2][:n]
                np.dot(cur, hidden_A[layer - 1] if layer > 0 else A_uT, nxt)
                cur = nxt
        else:
            for k in range(n):
                b = rows[k]
                dl = gbuf[L + 1][k]
                for j in range(n_out):
                    dl[j] = d[b, j] + w * neg[b, j]
                cv = gbuf[L][k]
                _matvec(out_AT, dl, cv, acts[L][b], True)  # through the output layer, then tanh'
                for layer in range(L, 0, -1):
                    nv = gbuf[layer - 1][k]
                    _matvec(hidden_AT[layer - 1], cv, nv, acts[layer - 1][b], True)
                    cv = nv
                _matvec(A_u, cv, gbuf[L + 2][k], dl, False)
            cur = gbuf[L + 2][:n]
        for k in range(n):  # + Q u: C_min u + C_adj D^T D u
            u = U[hands[k]]
            gk = g[hands[k]]
            for j in range(n_u):
                q = np.float32(c_min) * u[j]
                if j + m < n_u:
                    q += np.float32(c_adj) * (u[j] - u[j + m])
                if j - m >= 0:
                    q += np.float32(c_adj) * (u[j] - u[j - m])
                gk[j] = np.float32(2.0) * (cur[k, j] + q)

    @_jit
    def _search_hands(
        A_si,
        A_u,
        A_uT,
        c_first,
        hidden_AT,
        hidden_A,
        hidden_c,
        out_AT,
        out_A,
        out_c0,
        keep_map,
        inp,
        u_prev,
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
        per_call_init,
        per_call_line,
        stack_min,
        u_out,
        l_out,
        l0_out,
        counts,
    ):  # pragma: no cover - compiled
        """H hands' steps in lockstep (see core.GraspStabilizer.step): every stage's products go
        through once for all the hands still searching. counts[h]: epochs, forward rows, backward rows.

        inp (H, n_s + n_i + n_s + m), float64: each hand's s_t | i_t | s_keep | u_sent, as they came;
        u_sent is clipped to [u_min, u_max] here, in place. noise (H, C_opt, T*m), float64: each
        hand's draw_noise values. Returns False, searching nothing, when any input of any hand is
        not finite (the caller finds which, one by one)."""
        H = inp.shape[0]
        n_u = u_prev.shape[1]
        n_si = A_si.shape[0]
        tot = 0.0
        for h in range(H):
            for j in range(inp.shape[1]):
                tot += inp[h, j]
            for j in range(n_u):
                tot += u_prev[h, j]
        if not np.isfinite(tot):  # a NaN or inf anywhere (or a sum that overflowed: the caller checks exactly)
            return False
        si = np.empty((H, n_si), A_u.dtype)
        keep = np.empty((H, n_s), A_u.dtype)
        u_sent = np.empty((H, m), A_u.dtype)
        for h in range(H):
            for j in range(n_si):
                si[h, j] = inp[h, j]
            for j in range(n_s):
                keep[h, j] = inp[h, n_si + j]
            for j in range(m):
                v = inp[h, n_si + n_s + j]
                v = u_min if v < u_min else (u_max if v > u_max else v)
                inp[h, n_si + n_s + j] = v
                u_sent[h, j] = v
        T = n_u // m
        c_const = const_levels.shape[0]
        c_opt = noise.shape[1]
        n0 = c_const + c_opt
        c_batch = gammas.shape[0]
        rows_max = H * max(n0, c_batch)
        dt = A_u.dtype
        n_out = out_AT.shape[1]
        L = len(hidden_AT)
        # the (s_t, i_t) part of the first layer is the same for every candidate of a hand: once per
        # step; the output layer emits d = (s_pred - s_keep) / sqrt(T) directly
        c1 = np.empty((H, A_u.shape[1]), dt)
        np.dot(si, A_si, c1)
        out_c = np.empty((H, n_out), dt)
        inv_sqrt_t = np.float32(1.0 / np.sqrt(T))
        # a step's s_keep as the output extends it (the holding rows: engine/holding.py; else I)
        n_o = keep_map.shape[0]
        keep_o = np.zeros((H, n_o), dt)
        for h in range(H):
            for r in range(n_o):
                acc = np.float32(0.0)
                for e in range(n_s):
                    acc += keep_map[r, e] * keep[h, e]
                keep_o[h, r] = acc
        for h in range(H):
            for j in range(c1.shape[1]):
                c1[h, j] += c_first[j]
            for j in range(n_out):
                out_c[h, j] = out_c0[j] - keep_o[h, j % n_o] * inv_sqrt_t
        acts = [np.empty((rows_max, A_u.shape[1]), dt)]
        for k in range(L):
            acts.append(np.empty((rows_max, hidden_AT[k].shape[1]), dt))
        gbuf = [np.empty((H, hidden_AT[k].shape[0]), dt) for k in range(L)]  # gradient w.r.t. layer k's output
        gbuf.append(np.empty((H, out_AT.shape[0]), dt))
        gbuf.append(np.empty((H, n_out), dt))
        gbuf.append(np.empty((H, n_u), dt))
        d = np.empty((rows_max, n_out), dt)
        neg = np.empty_like(d)
        loss = np.empty(rows_max, dt)
        rh = np.empty(rows_max, np.int64)
        U = np.empty((H * n0, n_u), dt)
        for h in range(H):
            for r in range(n0):
                rh[h * n0 + r] = h
                row = U[h * n0 + r]
                if r < c_const:
                    row[:] = const_levels[r]
                else:  # the previous solution shifted one step (last repeated) + noise
                    for j in range(n_u):
                        src = j + m if j + m < n_u else j
                        row[j] = u_prev[h, src] + noise[h, r - c_const, j]  # in float64, rounded once
                if fix_first:  # u_opt[t] already went out: every candidate starts with it
                    for j in range(m):
                        row[j] = u_sent[h, j]
                for j in range(n_u):
                    v = row[j]
                    row[j] = u_min if v < u_min else (u_max if v > u_max else v)
        _forward(
            U,
            H,
            n0,
            per_call_init,
            rh,
            A_u,
            c1,
            hidden_AT,
            hidden_c,
            out_AT,
            out_c,
            acts,
            d,
            neg,
            loss,
            c_loss,
            c_min,
            c_adj,
            m,
            n_o,
            per_step,
        )
        u_opt = np.empty((H, n_u), dt)
        best = np.empty(H, dt)
        rows = np.empty(H, np.int64)
        hands = np.arange(H)
        for h in range(H):
            b = 0
            for r in range(1, n0):  # argmin: the first of equal values
                if loss[h * n0 + r] < loss[h * n0 + b]:
                    b = r
            rows[h] = h * n0 + b
            best[h] = loss[h * n0 + b]
            l0_out[h] = best[h]
            u_opt[h] = U[h * n0 + b]
            counts[h, 0], counts[h, 1], counts[h, 2] = 0, n0, 0
        g = np.empty((H, n_u), dt)
        Ug = np.empty((H * c_batch, n_u), dt)
        running = np.ones(H, np.bool_)
        if c_epoch > 0:
            _gradients(
                H,
                rows,
                u_opt,
                hands,
                A_u,
                A_uT,
                hidden_AT,
                hidden_A,
                out_AT,
                out_A,
                acts,
                d,
                neg,
                gbuf,
                c_loss,
                c_min,
                c_adj,
                m,
                stack_min,
                g,
            )
            for h in range(H):
                counts[h, 2] += 1
        for epoch in range(c_epoch):
            na = 0
            for h in range(H):
                if not running[h]:
                    continue
                gh = g[h]
                if fix_first:
                    gh[:m] = 0.0
                norm = np.float32(0.0)
                for j in range(n_u):
                    norm += gh[j] * gh[j]
                norm = np.sqrt(norm)
                counts[h, 0] = epoch + 1
                if not np.isfinite(norm) or norm == 0.0:
                    running[h] = False  # no descent direction: every gamma gives u_opt itself
                    continue
                inv = np.float32(1.0) / norm
                for r in range(c_batch):
                    row = Ug[na * c_batch + r]
                    rh[na * c_batch + r] = h
                    for j in range(n_u):
                        v = u_opt[h, j] - gammas[r] * (gh[j] * inv)
                        row[j] = u_min if v < u_min else (u_max if v > u_max else v)
                hands[na] = h
                na += 1
            if na == 0:
                break
            _forward(
                Ug,
                na,
                c_batch,
                per_call_line,
                rh,
                A_u,
                c1,
                hidden_AT,
                hidden_c,
                out_AT,
                out_c,
                acts,
                d,
                neg,
                loss,
                c_loss,
                c_min,
                c_adj,
                m,
                n_o,
                per_step,
            )
            for a in range(na):
                h = hands[a]
                b = 0
                for r in range(1, c_batch):  # gamma = 0 wins ties: L_opt never rises
                    if loss[a * c_batch + r] < loss[a * c_batch + b]:
                        b = r
                rows[a] = a * c_batch + b
                best[h] = loss[a * c_batch + b]
                u_opt[h] = Ug[a * c_batch + b]
                counts[h, 1] += c_batch
            if epoch + 1 < c_epoch:
                _gradients(
                    na,
                    rows,
                    u_opt,
                    hands,
                    A_u,
                    A_uT,
                    hidden_AT,
                    hidden_A,
                    out_AT,
                    out_A,
                    acts,
                    d,
                    neg,
                    gbuf,
                    c_loss,
                    c_min,
                    c_adj,
                    m,
                    stack_min,
                    g,
                )
                for a in range(na):
                    counts[hands[a], 2] += 1
        for h in range(H):
            for j in range(n_u):
                u_out[h, j] = u_opt[h, j]
            l_out[h] = best[h]
        return True


class FusedNetwork:
    """A folded network's weights in the kernel's layout (float32, contiguous, output pre-scaled by
    1/sqrt(T)), with transposed copies for the stacked gradient (so that its products run in the
    same fast layout as the forward ones); built once per model and shared by every hand on it."""

    def __init__(self, net: Any, keep_map: Any = None):
        """``keep_map (n_o, n_s)``: how a step's ``s_keep`` maps to the output (the holding term's:
        engine/holding.py); None: the output is ``s`` (the identity)."""
        h = net.header
        f = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
        self.net = net
        self.T, self.m, self.n_s = h.horizon_T, h.n_muscles, h.contact_dim
        self.keep_map = f(np.eye(self.n_s) if keep_map is None else keep_map)
        scale = np.float32(1.0 / np.sqrt(self.T))
        self.A_si, self.A_u, self.c_first = f(net.A_si), f(net.A_u), f(net.c_first)
        self.hidden_AT = tuple(f(a) for a in net.hidden_AT)
        self.hidden_c = tuple(f(c) for c in net.hidden_c)
        self.out_AT = f(net.out_AT * scale)
        self.out_c = f(net.out_c * scale)
        self.A_uT = f(self.A_u.T)
        self.hidden_A = tuple(f(a.T) for a in self.hidden_AT)
        self.out_A = f(self.out_AT.T)
        self.flops_per_row = flops_per_row(self.A_u, self.hidden_AT, self.out_AT)

    @property
    def shape_key(self) -> tuple[int, ...]:
        """What the kernel's blocking depends on: the layer sizes."""
        return (
            self.A_si.shape[0],
            self.A_u.shape[0],
            *[a.shape[0] for a in self.hidden_AT],
            self.out_AT.shape[0],
            self.out_AT.shape[1],
        )


class FusedSearch:
    """The search's fixed settings (from ``stabilizer.*``) as the kernel takes them."""

    def __init__(self, sc: Any, u_min: float, u_max: float):
        self.const_levels = np.linspace(u_min, u_max, sc.c_const).astype(np.float32)
        self.gammas = np.linspace(0.0, sc.gamma_max, sc.c_batch).astype(np.float32)
        self.u_min, self.u_max = np.float32(u_min), np.float32(u_max)
        self.c_loss, self.c_min, self.c_adj = float(sc.c_loss), float(sc.c_min), float(sc.c_adj)
        self.c_epoch, self.c_opt = int(sc.c_epoch), int(sc.c_opt)
        self.init_noise = float(getattr(sc, "init_noise", 0.1))
        self.fix_first, self.per_step = bool(sc.fix_first_step), sc.weight_per == "step"


@dataclass(frozen=True)
class Blocking:
    """How the stacked kernel cuts its products, picked by measurement on the CPU it runs on
    (:func:`tune`): hands per product in the initial batch and in the line search (a product never
    splits a hand), and the fewest gradient rows stacked into one product a layer (below it, one
    matrix-vector product a row). A hand alone is blocked the same way whatever these are."""

    per_call_init: int = 1 << 30
    per_call_line: int = 1 << 30
    stack_min: int = 2
    measured: str = "not measured (defaults)"


_BLOCKING: dict[tuple[Any, ...], Blocking] = {}


def search_hands(fn: FusedNetwork, fs: FusedSearch, inp, u_prev, noise, bl: Blocking):  # type: ignore[no-untyped-def]
    """The kernel on H hands: ``inp (H, n_s + n_i + n_s + m)`` (s_t | i_t | s_keep | u_sent),
    ``u_prev (H, T*m)``, ``noise (H, C_opt, T*m)``, all float64 and contiguous (see _search_hands:
    u_sent is clipped in place). Returns u_opt (float64), L_opt, the initial L_opt,
    counts; None when an input is not finite."""
    H = inp.shape[0]
    u_out = np.empty((H, fn.T * fn.m), np.float64)
    l_out = np.empty(H, np.float32)
    l0_out = np.empty(H, np.float32)
    counts = np.zeros((H, 3), np.int64)
    ok = _search_hands(
        fn.A_si,
        fn.A_u,
        fn.A_uT,
        fn.c_first,
        fn.hidden_AT,
        fn.hidden_A,
        fn.hidden_c,
        fn.out_AT,
        fn.out_A,
        fn.out_c,
        fn.keep_map,
        inp,
        u_prev,
        noise,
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
        bl.per_call_init,
        bl.per_call_line,
        max(2, bl.stack_min),
        u_out,
        l_out,
        l0_out,
        counts,
    )
    return (u_out, l_out, l0_out, counts) if ok else None


def _synthetic(fn: FusedNetwork, fs: FusedSearch, H: int, seed: int = 0):  # type: ignore[no-untyped-def]
    """Inputs of H hands for timing: states around 1, previous solutions and noise in the u range."""
    rng = np.random.default_rng(seed)
    n_u = fn.T * fn.m
    lo, hi = float(fs.u_min), float(fs.u_max)
    inp = np.concatenate(
        [rng.normal(1.0, 0.3, (H, fn.A_si.shape[0])), rng.uniform(0.2, 1.5, (H, fn.n_s)), rng.uniform(lo, hi, (H, fn.m)) * 0.5],
        axis=1,
    )
    return inp, rng.uniform(lo, hi, (H, n_u)) * 0.5, rng.uniform(-0.05, 0.05, (H, fs.c_opt, n_u)) * (hi - lo)


def tune(fn: FusedNetwork, fs: FusedSearch, hands: int = 16, rounds: int = 7) -> Blocking:
    """Measure the stacked step of ``hands`` hands under each candidate blocking, one setting at a
    time (line search, initial batch, then the gradient), and keep the fastest. BLAS libraries and
    CPUs differ in which product shapes run fastest (on an AVX-512 Xeon with OpenBLAS, the
    products alone of 16 hands took 1.24x the FLOP limit as one product a stage and 1.02x as
    products of 2 hands (initial batch) and 4 (line search)), so the choice is measured where it
    runs, once per layer sizes. The candidates are timed in interleaved rounds and compared by
    median, since a VM's speed drifts within seconds. Call under the BLAS thread limit the steps
    will run under; ~0.5 s for 16 hands."""
    import time

    key = (fn.shape_key, len(fs.const_levels) + fs.c_opt, len(fs.gammas), hands)
    if key in _BLOCKING:
        return _BLOCKING[key]
    args = _synthetic(fn, fs, hands)
    sizes = sorted({1, 2, 4, 8, 16, hands} & set(range(1, hands + 1)))

    def compare(options: list[Blocking]) -> list[float]:
        for bl in options:
            search_hands(fn, fs, *args, bl)
        ts: list[list[float]] = [[] for _ in options]
        for _ in range(rounds):
            for k, bl in enumerate(options):
                t0 = time.perf_counter()
                search_hands(fn, fs, *args, bl)
                ts[k].append(time.perf_counter() - t0)
        return [float(np.median(t)) for t in ts]

    best = Blocking(per_call_init=hands, per_call_line=hands, stack_min=2)
    notes = []
    for field_name, options in (
        ("per_call_line", sizes),
        ("per_call_init", sizes),
        ("stack_min", [2, 4, 8, hands + 1]),
    ):
        opts = list(dict.fromkeys(options))
        times = compare([dataclasses.replace(best, **{field_name: o}) for o in opts])
        k = int(np.argmin(times))
        best = dataclasses.replace(best, **{field_name: opts[k]})
        notes.append(f"{field_name}={opts[k]} ({times[k] * 1e3 / hands:.3f} ms a hand)")
    best = dataclasses.replace(best, measured=f"{hands} hands: " + ", ".join(notes))
    _BLOCKING[key] = best
    return best


def tune_for(header: Any, hidden: tuple[int, ...], sc: Any, u_min: float, u_max: float, hands: int) -> Blocking:
    """:func:`tune` for a model of these sizes (``header``: a ModelHeader; ``hidden``: the hidden
    widths) before any model is there: the optimizer calls it at start for the hands it serves, so
    that the first tick of many hands never waits on the measurement."""
    net = _random_network(header.horizon_T, header.n_muscles, header.contact_dim, header.context_control_dim, list(hidden))
    return tune(FusedNetwork(net), FusedSearch(sc, u_min, u_max), hands)


def blocking_for(fn: FusedNetwork, fs: FusedSearch, hands: int = 1) -> Blocking:
    """The measured blocking for ``hands`` hands on this network's layer sizes: the one tuned for
    the most hands up to ``hands`` (else the fewest above), or the defaults (every hand of a stage
    in one product) where :func:`tune` never ran for these sizes."""
    key = (len(_BLOCKING), id(fs), hands)
    cached = fn.__dict__.get("_blocking")
    if cached is not None and cached[0] == key:  # nothing tuned since: still the answer
        return cached[1]  # type: ignore[no-any-return]
    n0 = len(fs.const_levels) + fs.c_opt
    tuned = sorted(
        (k[3], b) for k, b in list(_BLOCKING.items()) if k[0] == fn.shape_key and k[1] == n0 and k[2] == len(fs.gammas)
    )
    below = [b for n, b in tuned if n <= hands]
    bl = below[-1] if below else (tuned[0][1] if tuned else Blocking())
    fn._blocking = (key, bl)
    return bl


def warm_up(n_hidden_layers: int = 3) -> float:
    """Compile the kernel (or load it from numba's cache) for a network with ``n_hidden_layers``
    hidden layers; returns the seconds it took. The optimizer calls this at start, before it says
    it is up, so no control step ever waits on the compiler (a first compile takes ~10 s, a cached
    load well under one)."""
    import time

    t0 = time.perf_counter()
    if not available()[0]:
        return 0.0
    fn, fs = _toy(n_hidden_layers)
    for H in (1, 2):
        for stack_min in (2, 3):
            search_hands(fn, fs, *_synthetic(fn, fs, H), Blocking(stack_min=stack_min))
    return time.perf_counter() - t0


def _random_network(T: int, m: int, n_s: int, n_i: int, widths: list[int]) -> Any:
    """A folded network's arrays of these sizes with random weights (all the kernel and its
    tuning need: the types and the shapes)."""
    from types import SimpleNamespace

    rng = np.random.default_rng(0)
    A = lambda *s: rng.normal(0, 0.1, s).astype(np.float32)  # noqa: E731
    return SimpleNamespace(
        header=SimpleNamespace(horizon_T=T, n_muscles=m, contact_dim=n_s),
        A_si=A(n_s + n_i, widths[0]),
        A_u=A(T * m, widths[0]),
        c_first=A(widths[0]),
        hidden_AT=[A(a, b) for a, b in zip(widths[:-1], widths[1:])],
        hidden_c=[A(b) for b in widths[1:]],
        out_AT=A(widths[-1], T * n_s),
        out_c=A(T * n_s),
    )


def _toy(n_hidden_layers: int) -> tuple[FusedNetwork, FusedSearch]:
    """A tiny network and search of the given depth (compiling the kernel needs only the types)."""
    from types import SimpleNamespace

    net = _random_network(2, 1, 1, 1, [3] * n_hidden_layers)
    sc = SimpleNamespace(
        c_const=1,
        c_opt=1,
        c_batch=2,
        gamma_max=0.5,
        c_loss=10.0,
        c_min=0.1,
        c_adj=0.1,
        c_epoch=2,
        fix_first_step=True,
        weight_per="element",
    )
    return FusedNetwork(net), FusedSearch(sc, -1.0, 1.0)


if __name__ == "__main__":  # python -m grasp_stabilizer.services.optimizer.engine.fused: fill numba's cache
    ok, why = available()
    print(f"fused kernel compiled in {warm_up():.1f} s" if ok else f"fused kernel unavailable: {why}")

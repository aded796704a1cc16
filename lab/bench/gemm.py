"""The step's small products, measured on the CPU the bench runs on: BLAS (scipy's sgemm, through
numba's ``np.dot``, as the kernel calls it) against a compiled small-GEMM, and BLAS in the other
orientation (the weights on the left, the candidates as columns).

One hand's products are 13- and 26-row GEMMs, which BLAS runs at a fraction of its large-matrix
rate (its packing and blocking are built for large operands). Whether a compiled loop beats it
there depends on the CPU and the BLAS, so ``bench optimizer`` measures it where it runs and names
the faster beside the CPU model. The kernel (``services/optimizer/engine/fused.py``) calls BLAS.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

_FNS: dict[str, Any] = {}


def _compiled() -> dict[str, Any]:
    """The products, compiled once (numba; the same fast-math flags as the kernel)."""
    if _FNS:
        return _FNS
    import numba as nb
    import scipy.linalg.cython_blas  # noqa: F401 - numba's np.dot needs it loaded

    # compiled in the process (a few seconds): numba's cache would key `repeat` on the function it takes
    jit = nb.njit(fastmath={"nsz", "arcp", "contract", "afn", "reassoc"}, nogil=True)

    @jit
    def blas(A, B, C):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
        np.dot(A, B, C)

    @jit
    def small(A, B, C):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
        # a row of C as a sum of rows of B: the inner loop over C's row vectorises, and one row
        # (at most a few hundred floats) stays in L1 while the K rows of B stream past it
        M, K = A.shape
        N = B.shape[1]
        for i in range(M):
            c = C[i]
            for j in range(N):
                c[j] = 0.0
            for k in range(K):
                a = A[i, k]
                b = B[k]
                for j in range(N):
                    c[j] += a * b[j]

    @jit
    def repeat(f, A, B, C, n):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
        for _ in range(n):
            f(A, B, C)

    _FNS.update(blas=blas, small=small, repeat=repeat)
    return _FNS


def _gflops(f: Any, A: Any, B: Any, C: Any, rounds: int = 5) -> float:
    fns = _compiled()
    flop = 2.0 * A.shape[0] * A.shape[1] * B.shape[1]
    n = max(20, int(5e7 / flop))
    fns["repeat"](f, A, B, C, 2)
    ts = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        fns["repeat"](f, A, B, C, n)
        ts.append((time.perf_counter() - t0) / n)
    return flop / float(np.median(ts)) / 1e9


def small_products(rows: tuple[int, ...], widths: list[tuple[int, int]], seed: int = 0) -> dict[str, Any]:
    """Each product of ``rows`` candidate rows through each layer ``(K, N)`` of ``widths``, one
    thread: GFLOP/s as the kernel calls it (BLAS), as a compiled small-GEMM, and as BLAS with the
    operands transposed (``W^T X^T``: the layout a kernel with the candidates as columns would
    have). The choice: the faster of the first two on most of the shapes (a count, not weighted by
    time; the kernel is built for BLAS)."""
    fns = _compiled()
    rng = np.random.default_rng(seed)
    out = []
    wins = 0
    for M in rows:
        for K, N in widths:
            X = rng.standard_normal((M, K)).astype(np.float32)
            W = rng.standard_normal((K, N)).astype(np.float32)
            C = np.empty((M, N), np.float32)
            fns["blas"](X, W, C)
            ref = C.copy()
            fns["small"](X, W, C)
            assert np.allclose(C, ref, rtol=1e-4, atol=1e-4), "the compiled product disagrees with BLAS"
            b = _gflops(fns["blas"], X, W, C)
            s = _gflops(fns["small"], X, W, C)
            t = _gflops(fns["blas"], np.ascontiguousarray(W.T), np.ascontiguousarray(X.T), np.empty((N, M), np.float32))
            wins += s > b
            out.append(
                {
                    "shape": f"{M}x{K}x{N}",
                    "blas_gflops": round(b, 1),
                    "compiled_gflops": round(s, 1),
                    "blas_transposed_gflops": round(t, 1),
                }
            )
    return {
        "products": out,
        "choice": "compiled small-GEMM" if wins > len(out) / 2 else "BLAS",
        "compiled_faster_on": f"{wins} of {len(out)} shapes",
        "in_the_kernel": "BLAS (np.dot)",
    }

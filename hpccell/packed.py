"""Batched Cholesky factors of small dense SPD blocks, stored packed in single precision.

A block of size m is factorised as L Lᵀ (left-looking, in double precision in a scratch
row) and its lower triangle stored row by row, packed: L[i, j] (j ≤ i) at
i (i + 1) / 2 + j, as float32, m (m + 1) / 2 numbers instead of m² (a 129-DOF cell:
33.5 kB instead of 133 kB in double precision). The solve reads the factor in single
and computes in double: the exact inverse of L₃₂L₃₂ᵀ, an SPD matrix within about 1e-7
of the block. Pure numba (no PETSc).
"""
from __future__ import annotations

import numpy as np
from numba import njit


def packed_size(m: int) -> int:
    return m * (m + 1) // 2


@njit(cache=True, fastmath={"reassoc", "contract"})
def cholesky_packed(B, out, ok):
    """Lower Cholesky factor of every block B[c] (m × m, its upper triangle read by
    rows; B kept) into out[c] (packed, single precision); ok[c] False where B[c] is not
    positive definite (out[c] then undefined)."""
    k, m, _ = B.shape
    L = np.empty((m, m))
    for c in range(k):
        Bc = B[c]
        ok[c] = True
        for j in range(m):
            s = Bc[j, j]
            for q in range(j):
                s -= L[j, q] * L[j, q]
            if not s > 0.0:
                ok[c] = False
                break
            d = np.sqrt(s)
            L[j, j] = d
            inv = 1.0 / d
            for i in range(j + 1, m):
                s2 = Bc[j, i]
                for q in range(j):
                    s2 -= L[i, q] * L[j, q]
                L[i, j] = s2 * inv
        if ok[c]:
            o = out[c]
            for i in range(m):
                base = i * (i + 1) // 2
                for j in range(i + 1):
                    o[base + j] = L[i, j]


def pack_lower(L: np.ndarray, out: np.ndarray) -> None:
    """A dense lower factor (m × m) into its packed row (the clamped blocks' path)."""
    m = L.shape[0]
    i, j = np.tril_indices(m)
    out[i * (i + 1) // 2 + j] = L[i, j]


@njit(cache=True, fastmath={"reassoc", "contract"})
def cholesky_solve_packed(L, m, rows_start, x, y):
    """y = (L Lᵀ)⁻¹ x block by block: block c's rows start at rows_start[c] (size m);
    forward, then backward substitution, both reading L by rows, in double precision.
    Reassociated (SIMD) dot products: deterministic for a build."""
    k = L.shape[0]
    t = np.empty(m)
    for c in range(k):
        Lc = L[c]
        s0 = rows_start[c]
        for i in range(m):
            base = i * (i + 1) // 2
            s = x[s0 + i]
            for j in range(i):
                s -= Lc[base + j] * t[j]
            t[i] = s / Lc[base + i]
        for i in range(m - 1, -1, -1):
            base = i * (i + 1) // 2
            yi = t[i] / Lc[base + i]
            y[s0 + i] = yi
            for j in range(i):
                t[j] -= Lc[base + j] * yi

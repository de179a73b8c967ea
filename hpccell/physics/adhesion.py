"""Surface adhesion between cells (docs/model.md §3, chapter eq. 1.14), as a potential.

Over candidate pairs (T_i on one cell, T_j on another) of surface triangles with current
areas A and centres C, r = |C_j − C_i|:

    U = Σ_pairs κ_a A_i A_j φ(r),

    φ(r) = r − δ₀ + w/2              c ≤ r ≤ δ₀ − w      (w = 0: the chapter's
                                                           constant-magnitude force)
         = −(δ₀ − r)² / (2w)         δ₀ − w < r < δ₀      (smoothed cut-off, C¹)
         = 0                         r ≥ δ₀
         = r²/(2c) + c/2 − δ₀ + w/2  r < c = 0.1 δ₀        (C¹ core: the force falls to 0
                                                           as two centres meet)

The core matters when cells press together: facing triangle centres then nearly
coincide, and the constant-magnitude force of |C_j − C_i| would flip direction as they
pass (a cone in the energy that Newton cannot converge at).

so the pair force −∂U/∂C_j = −κ_a A_i A_j φ'(r) u pulls the centres together with
magnitude κ_a A_i A_j inside δ₀ − w, ramping to 0 at δ₀; it is spread to the triangle's
three nodes (a third each) and the area derivatives add the work done by stretching the
surfaces. Each pair's gradient sums to zero over its six nodes (translation invariance),
so action and reaction cancel exactly in the discrete sum.

Units: κ_a in nN/µm⁴ (force per unit area squared), lengths in µm, energy nN·µm.

Tangent: the exact Hessian of each pair's energy, analytic (the areas' gradients and
Hessians, the centre distance's), computed only for pairs inside δ₀; the complex-step
Hessian of the analytic gradient (exact to round-off) checks it in the tests.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from hpccell.assembly import add_element
from hpccell.physics.base import Maps, Term
from hpccell.physics.contact import _cross_matrix

_H = 1e-30  # complex step


#: the bond force ramps up from 0 over the first CORE·δ₀ of separation (C¹ at r = 0)
CORE = 0.1


@njit(cache=True, inline="always")
def _phi(r, d0, w):
    """φ(r) and φ'(r)/r (real part drives the branch; complex-safe; finite at r = 0)."""
    c = CORE * d0
    if r.real >= d0:
        return 0.0 * r, 0.0 * r
    if w > 0.0 and r.real > d0 - w:
        s = d0 - r
        return -s * s / (2.0 * w), s / (w * r)
    if r.real < c:
        return r * r / (2.0 * c) + 0.5 * c - d0 + 0.5 * w, 1.0 / c + 0.0 * r
    return r - d0 + 0.5 * w, 1.0 / r


@njit(cache=True)
def _pair_grad(p, kappa, d0, w, g):
    """Gradient (6, 3) of κ A_i A_j φ(r) for the nodes p (6, 3) = (tri i, tri j); returns E."""
    a0, a1, a2 = p[0], p[1], p[2]
    b0, b1, b2 = p[3], p[4], p[5]
    n1 = np.cross(a1 - a0, a2 - a0)
    n2 = np.cross(b1 - b0, b2 - b0)
    A1 = 0.5 * np.sqrt(n1[0] * n1[0] + n1[1] * n1[1] + n1[2] * n1[2])
    A2 = 0.5 * np.sqrt(n2[0] * n2[0] + n2[1] * n2[1] + n2[2] * n2[2])
    d = (b0 + b1 + b2 - a0 - a1 - a2) / 3.0
    r = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    ph, dph_r = _phi(r, d0, w)
    # dA/dx_k = (n/(4A)) × (x_{k+2} − x_{k+1})... written out: ∇_{x0} A = (n × (x2 − x1)) / (4A)... see tests
    m1 = n1 / (4.0 * A1)
    m2 = n2 / (4.0 * A2)
    gA1 = np.empty((3, 3), dtype=p.dtype)
    gA2 = np.empty((3, 3), dtype=p.dtype)
    gA1[0] = np.cross(a1 - a2, m1)
    gA1[1] = np.cross(a2 - a0, m1)
    gA1[2] = np.cross(a0 - a1, m1)
    gA2[0] = np.cross(b1 - b2, m2)
    gA2[1] = np.cross(b2 - b0, m2)
    gA2[2] = np.cross(b0 - b1, m2)
    for k in range(3):
        g[k] = kappa * (ph * A2 * gA1[k] - A1 * A2 * dph_r * d / 3.0)
        g[3 + k] = kappa * (ph * A1 * gA2[k] + A1 * A2 * dph_r * d / 3.0)
    return kappa * A1 * A2 * ph


@njit(cache=True, inline="always")
def _beyond_cutoff(x, ti, tj, d0):
    """Centres at least δ₀ apart: the pair contributes nothing (skip its gradient)."""
    dd = 0.0
    for c in range(3):
        t = (x[tj[0], c] + x[tj[1], c] + x[tj[2], c] - x[ti[0], c] - x[ti[1], c] - x[ti[2], c]) / 3.0
        dd += t * t
    return dd >= d0 * d0


@njit(cache=True, inline="always")
def _gather(x, ti, tj, p):
    """p (6, 3) = the positions of triangle i's then triangle j's nodes."""
    for a in range(3):
        p[a] = x[ti[a]]
        p[3 + a] = x[tj[a]]


@njit(cache=True)
def adhesion_energy(x, tri_i, tri_j, kappa, d0, w):
    p = np.empty((6, 3))
    g = np.empty((6, 3))
    e = 0.0
    for k in range(len(tri_i)):
        if not _beyond_cutoff(x, tri_i[k], tri_j[k], d0):
            _gather(x, tri_i[k], tri_j[k], p)
            e += _pair_grad(p, kappa, d0, w, g)
    return e


@njit(cache=True)
def adhesion_residual(x, tri_i, tri_j, kappa, d0, w, r):
    p = np.empty((6, 3))
    g = np.empty((6, 3))
    for k in range(len(tri_i)):
        if _beyond_cutoff(x, tri_i[k], tri_j[k], d0):
            continue
        _gather(x, tri_i[k], tri_j[k], p)
        _pair_grad(p, kappa, d0, w, g)
        for a in range(3):
            for c in range(3):
                r[tri_i[k, a], c] += g[a, c]
                r[tri_j[k, a], c] += g[3 + a, c]


@njit(cache=True, inline="always")
def _phi_derivs(r, d0, w):
    """φ(r), φ'(r)/r and φ''(r) for a real r (the branches of :func:`_phi`)."""
    c = CORE * d0
    if r >= d0:
        return 0.0, 0.0, 0.0
    if w > 0.0 and r > d0 - w:
        s = d0 - r
        return -s * s / (2.0 * w), s / (w * r), -1.0 / w
    if r < c:
        return r * r / (2.0 * c) + 0.5 * c - d0 + 0.5 * w, 1.0 / c, 1.0 / c
    return r - d0 + 0.5 * w, 1.0 / r, 0.0


@njit(cache=True, inline="always")
def _area_parts(p, o, gA, HA, X, T):
    """Area A of the triangle p[o], p[o+1], p[o+2], its gradient gA (3, 3) and Hessian HA
    (9, 9). With n = (x1 − x0) × (x2 − x0), n̂ = n/|n|, P = I − n̂n̂ᵀ and c_k =
    x_{k+1} − x_{k+2}: ∇_k A = ½ c_k × n̂ and
    ∇²_{kl} A = ½ (−(δ_{l,k+1} − δ_{l,k+2}) [n̂]× − [c_k]× P [c_l]× / |n|).
    Scratch: X (4, 3, 3) ([c_k]× for k = 0, 1, 2 and [n̂]×), T (4, 3, 3)."""
    e1 = p[o + 1] - p[o]
    e2 = p[o + 2] - p[o]
    n = np.cross(e1, e2)
    L = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    nh = n / L
    for k in range(3):
        ck = p[o + (k + 1) % 3] - p[o + (k + 2) % 3]
        gA[k] = 0.5 * np.cross(ck, nh)
        _cross_matrix(ck, X[k])
    _cross_matrix(nh, X[3])
    for k in range(3):  # T_k = [c_k]× P = [c_k]× − ([c_k]× n̂) n̂ᵀ
        for i in range(3):
            cn = X[k, i, 0] * nh[0] + X[k, i, 1] * nh[1] + X[k, i, 2] * nh[2]
            for j in range(3):
                T[k, i, j] = X[k, i, j] - cn * nh[j]
    for k in range(3):
        for l in range(3):
            sgn = -1.0 if l == (k + 1) % 3 else (1.0 if l == (k + 2) % 3 else 0.0)
            for i in range(3):
                for j in range(3):
                    v = T[k, i, 0] * X[l, 0, j] + T[k, i, 1] * X[l, 1, j] + T[k, i, 2] * X[l, 2, j]
                    HA[3 * k + i, 3 * l + j] = 0.5 * (sgn * X[3, i, j] - v / L)
    return 0.5 * L


@njit(cache=True)
def adhesion_tangent(x, tri_i, tri_j, kappa, d0, w, vals, bmap, remap):
    """The exact Hessian (18 × 18) of each pair's energy U = κ A_i A_j φ(r), analytic:
    κ [φ (A_j ∇²A_i + A_i ∇²A_j + ∇A_i ∇A_jᵀ + ∇A_j ∇A_iᵀ) + (A_j ∇A_i + A_i ∇A_j) vᵀ
    + v (A_j ∇A_i + A_i ∇A_j)ᵀ + A_i A_j ((φ'' − φ'/r) u uᵀ + (φ'/r) I) ⊗ s sᵀ/9],
    v = φ' ∇r (∇r = s_k u/3 on node k, s = −1 on triangle i's nodes, +1 on j's), only
    for pairs inside δ₀. :func:`adhesion_tangent_cs` is the complex-step one."""
    p = np.empty((6, 3))
    gA1 = np.empty((3, 3))
    gA2 = np.empty((3, 3))
    HA1 = np.empty((9, 9))
    HA2 = np.empty((9, 9))
    X = np.empty((4, 3, 3))
    T = np.empty((4, 3, 3))
    gA = np.empty((6, 3))  # A_j ∇A_i + A_i ∇A_j, by node
    v = np.empty((6, 3))
    G1 = np.zeros((6, 3))
    G2 = np.zeros((6, 3))
    C = np.empty((3, 3))
    H = np.empty((18, 18))
    d = np.empty(3)
    for k in range(len(tri_i)):
        if _beyond_cutoff(x, tri_i[k], tri_j[k], d0):
            continue
        _gather(x, tri_i[k], tri_j[k], p)
        for q in range(3):
            d[q] = (p[3, q] + p[4, q] + p[5, q] - p[0, q] - p[1, q] - p[2, q]) / 3.0
        r = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        ph, dr_r, d2 = _phi_derivs(r, d0, w)
        A1 = _area_parts(p, 0, gA1, HA1, X, T)
        A2 = _area_parts(p, 3, gA2, HA2, X, T)
        for a in range(3):
            for q in range(3):
                G1[a, q] = gA1[a, q]
                G1[3 + a, q] = 0.0
                G2[a, q] = 0.0
                G2[3 + a, q] = gA2[a, q]
                gA[a, q] = A2 * gA1[a, q]
                gA[3 + a, q] = A1 * gA2[a, q]
                v[a, q] = -dr_r * d[q] / 3.0
                v[3 + a, q] = dr_r * d[q] / 3.0
        # the centre term's 3 × 3 kernel: A_i A_j ((φ'' − φ'/r) u uᵀ + (φ'/r) I) / 9
        cu = (d2 - dr_r) / (r * r) if r > 0.0 else 0.0
        for i in range(3):
            for j in range(3):
                C[i, j] = A1 * A2 * (cu * d[i] * d[j] + (dr_r if i == j else 0.0)) / 9.0
        for a in range(6):
            sa = -1.0 if a < 3 else 1.0
            for i in range(3):
                row = 3 * a + i
                for b in range(6):
                    sb = -1.0 if b < 3 else 1.0
                    for j in range(3):
                        col = 3 * b + j
                        h = ph * (G1[a, i] * G2[b, j] + G2[a, i] * G1[b, j]) + gA[a, i] * v[b, j] \
                            + v[a, i] * gA[b, j] + sa * sb * C[i, j]
                        if a < 3 and b < 3:
                            h += ph * A2 * HA1[row, col]
                        elif a >= 3 and b >= 3:
                            h += ph * A1 * HA2[row - 9, col - 9]
                        H[row, col] = kappa * h
        add_element(vals, bmap, k, remap, H, 6)


@njit(cache=True)
def adhesion_tangent_cs(x, tri_i, tri_j, kappa, d0, w, vals, bmap, remap):
    """The Hessian by complex-step differentiation of the analytic gradient (18 complex
    gradients per pair, exact to round-off): the check of :func:`adhesion_tangent`."""
    pc = np.empty((6, 3), dtype=np.complex128)
    gc = np.empty((6, 3), dtype=np.complex128)
    H = np.empty((18, 18))
    for k in range(len(tri_i)):
        for a in range(3):
            for c in range(3):
                pc[a, c] = x[tri_i[k, a], c]
                pc[3 + a, c] = x[tri_j[k, a], c]
        # centres beyond δ0 contribute nothing
        dr = 0.0
        for c in range(3):
            t = (pc[3, c] + pc[4, c] + pc[5, c] - pc[0, c] - pc[1, c] - pc[2, c]).real / 3.0
            dr += t * t
        if dr >= d0 * d0:
            continue
        for col in range(18):
            q, c = col // 3, col % 3
            pc[q, c] += 1j * _H
            _pair_grad(pc, kappa, d0, w, gc)
            pc[q, c] -= 1j * _H
            for row in range(18):
                H[row, col] = gc[row // 3, row % 3].imag / _H
        add_element(vals, bmap, k, remap, H, 6)


@njit(cache=True)
def adhesion_tangent_psd(x, tri_i, tri_j, kappa, d0, w, vals, bmap, remap):
    """A positive semi-definite part of each pair's Hessian (for the preconditioner):
    the central force between the two triangle centres at fixed areas,
    κ A_i A_j [⟨φ''⟩ u uᵀ + ⟨φ'/r⟩ (I − u uᵀ)] (⟨·⟩ = max(·, 0): the smoothed cut-off's
    φ'' < 0 is clamped), spread onto the six nodes with the centres' weights ∓1/3. Left
    out: the terms of the areas' derivatives (a few per cent of it on the cluster's
    coarse cells)."""
    c = CORE * d0
    H = np.empty((3, 3))
    for k in range(len(tri_i)):
        ti, tj = tri_i[k], tri_j[k]
        d = np.empty(3)
        for q in range(3):
            d[q] = (x[tj[0], q] + x[tj[1], q] + x[tj[2], q] - x[ti[0], q] - x[ti[1], q] - x[ti[2], q]) / 3.0
        r = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        if r >= d0:
            continue
        if w > 0.0 and r > d0 - w:
            d1, d2 = (d0 - r) / w, -1.0 / w
        elif r < c:
            d1, d2 = r / c, 1.0 / c
        else:
            d1, d2 = 1.0, 0.0
        a0, a1, a2 = x[ti[0]], x[ti[1]], x[ti[2]]
        b0, b1, b2 = x[tj[0]], x[tj[1]], x[tj[2]]
        n1 = np.cross(a1 - a0, a2 - a0)
        n2 = np.cross(b1 - b0, b2 - b0)
        AA = 0.25 * np.sqrt(n1 @ n1) * np.sqrt(n2 @ n2)
        u = d / max(r, 1e-300)
        trans = max(d1 / max(r, 1e-300), 0.0) if r >= c else 1.0 / c
        along = max(d2, 0.0)
        for p in range(3):
            for q in range(3):
                H[p, q] = kappa * AA * ((along - trans) * u[p] * u[q] + (trans if p == q else 0.0))
        for a in range(6):
            sa = -1.0 / 3.0 if a < 3 else 1.0 / 3.0
            for b in range(6):
                sb = -1.0 / 3.0 if b < 3 else 1.0 / 3.0
                at = bmap[k, 6 * a + b]
                if len(remap):
                    at = remap[at]
                B = vals[at]
                for p in range(3):
                    for q in range(3):
                        B[p, q] += sa * sb * H[p, q]


@njit(cache=True)
def within_cutoff(x, tri_i, tri_j, d0):
    """The pairs whose centres are closer than δ₀ (those with a tangent)."""
    out = np.empty(len(tri_i), dtype=np.int64)
    m = 0
    for k in range(len(tri_i)):
        if not _beyond_cutoff(x, tri_i[k], tri_j[k], d0):
            out[m] = k
            m += 1
    return out[:m]


class Adhesion(Term):
    """Adhesion over fixed candidate triangle pairs (store-local node ids). Dynamic: at a
    Jacobian its elements are the pairs within δ₀ (:meth:`active_elements`, which the
    tangent methods then take)."""

    name = "adhesion"
    dynamic = True

    def __init__(self, tri_i: np.ndarray, tri_j: np.ndarray, kappa: float, delta0: float, smoothing: float = 0.0):
        if kappa < 0 or delta0 <= 0 or not 0 <= smoothing <= (1.0 - CORE) * delta0:
            raise ValueError("adhesion needs κ_a >= 0, δ₀ > 0 and 0 <= w <= 0.9 δ₀")
        self.tri_i = np.ascontiguousarray(tri_i, dtype=np.int64).reshape(-1, 3)
        self.tri_j = np.ascontiguousarray(tri_j, dtype=np.int64).reshape(-1, 3)
        self.kappa, self.d0, self.w = float(kappa), float(delta0), float(smoothing)
        self._act = np.arange(len(self.tri_i))

    def elements(self):
        return np.hstack([self.tri_i, self.tri_j])

    def active_elements(self, x):
        """The pairs within δ₀ at x (kept: the tangent methods take these)."""
        self._act = within_cutoff(x, self.tri_i, self.tri_j, self.d0)
        return np.hstack([self.tri_i[self._act], self.tri_j[self._act]])

    def energy(self, x):
        return adhesion_energy(x, self.tri_i, self.tri_j, self.kappa, self.d0, self.w)

    def add_residual(self, x, r):
        adhesion_residual(x, self.tri_i, self.tri_j, self.kappa, self.d0, self.w, r)
        return True

    def add_tangent(self, x, vals, maps: Maps):
        a = self._act
        adhesion_tangent(x, self.tri_i[a], self.tri_j[a], self.kappa, self.d0, self.w, vals, maps.bmap, maps.remap)

    def add_tangent_psd(self, x, vals, maps: Maps):
        a = self._act
        adhesion_tangent_psd(x, self.tri_i[a], self.tri_j[a], self.kappa, self.d0, self.w, vals, maps.bmap,
                             maps.remap)

    def pair_forces(self, x) -> np.ndarray:
        """(k, 6, 3) force on each node of each pair (−gradient), for checks and output."""
        out = np.zeros((len(self.tri_i), 6, 3))
        for k in range(len(self.tri_i)):
            r = np.zeros_like(x)
            adhesion_residual(x, self.tri_i[k:k + 1], self.tri_j[k:k + 1], self.kappa, self.d0, self.w, r)
            out[k, :3] = -r[self.tri_i[k]]
            out[k, 3:] = -r[self.tri_j[k]]
        return out

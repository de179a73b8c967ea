"""Compressible neo-Hookean elasticity with multiplicative isotropic growth.

F = F_d F_g with F_g = g I (g per cell). The stored energy (docs/model.md §1) is
    Π_el = Σ_e V0_e g³ W(F_d),  W = λ/2 (ln J)² + μ/2 (I₁ − 3) − μ ln J,  F_d = F/g,
on linear tets. With G_a = ∇₀N_a (reference shape-function gradients) and Gd_a = G_a/g,
F_d = Σ_a x_a ⊗ Gd_a, so growth is a rescaled reference configuration:
    r_a  = V_g P(F_d) Gd_a,                       V_g = V0 g³,
    K_ab = V_g [ μ (Gd_a·Gd_b) I + (μ − λ ln J) B_b ⊗ B_a + λ B_a ⊗ B_b ],  B_a = F_d⁻ᵀ Gd_a,
where P = μ (F_d − F_d⁻ᵀ) + λ ln J F_d⁻ᵀ. J ≤ 0 in any tet is outside the domain: the
energy is +inf and the residual reports failure (never a NaN).

Units: λ, μ in kPa (nN/µm²), lengths µm, energy nN·µm.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from hpccell.assembly import add_element
from hpccell.physics.base import Maps, Term


def reference_gradients(X: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shape-function gradients (m, 4, 3) and volumes (m,) of linear tets."""
    p = X[tets]
    D = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]], axis=2)  # columns
    vol = np.linalg.det(D) / 6.0
    if (vol <= 0).any():
        raise ValueError("reference mesh has a tet with non-positive volume")
    Dinv = np.linalg.inv(D)  # rows: gradients of N1, N2, N3
    G = np.empty((len(tets), 4, 3))
    G[:, 1:, :] = Dinv
    G[:, 0, :] = -Dinv.sum(axis=1)
    return G, vol


@njit(cache=True, inline="always")
def _deformation(x, tet, G, e, ginv, F):
    for i in range(3):
        for K in range(3):
            s = 0.0
            for a in range(4):
                s += x[tet[e, a], i] * G[e, a, K]
            F[i, K] = s * ginv


@njit(cache=True, inline="always")
def _det_inv(F, Finv):
    c00 = F[1, 1] * F[2, 2] - F[1, 2] * F[2, 1]
    c01 = F[1, 2] * F[2, 0] - F[1, 0] * F[2, 2]
    c02 = F[1, 0] * F[2, 1] - F[1, 1] * F[2, 0]
    J = F[0, 0] * c00 + F[0, 1] * c01 + F[0, 2] * c02
    if J <= 0.0:
        return J
    inv = 1.0 / J
    Finv[0, 0] = c00 * inv
    Finv[1, 0] = c01 * inv
    Finv[2, 0] = c02 * inv
    Finv[0, 1] = (F[0, 2] * F[2, 1] - F[0, 1] * F[2, 2]) * inv
    Finv[1, 1] = (F[0, 0] * F[2, 2] - F[0, 2] * F[2, 0]) * inv
    Finv[2, 1] = (F[0, 1] * F[2, 0] - F[0, 0] * F[2, 1]) * inv
    Finv[0, 2] = (F[0, 1] * F[1, 2] - F[0, 2] * F[1, 1]) * inv
    Finv[1, 2] = (F[0, 2] * F[1, 0] - F[0, 0] * F[1, 2]) * inv
    Finv[2, 2] = (F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]) * inv
    return J


@njit(cache=True)
def energy_kernel(x, tet, G, vol, g, lam, mu):
    """Total elastic energy; +inf if any J <= 0. g, lam, mu are per tet."""
    F = np.empty((3, 3))
    Finv = np.empty((3, 3))
    total = 0.0
    for e in range(tet.shape[0]):
        ge = g[e]
        _deformation(x, tet, G, e, 1.0 / ge, F)
        J = _det_inv(F, Finv)
        if J <= 0.0:
            return np.inf
        lnJ = math.log(J)
        I1 = 0.0
        for i in range(3):
            for K in range(3):
                I1 += F[i, K] * F[i, K]
        W = 0.5 * lam[e] * lnJ * lnJ + 0.5 * mu[e] * (I1 - 3.0) - mu[e] * lnJ
        total += vol[e] * ge * ge * ge * W
    return total


@njit(cache=True)
def residual_tangent_kernel(x, tet, G, vol, g, lam, mu, r, vals, bmap, remap, want_tangent, want_residual=True):
    """Add residual into r (n, 3) (if want_residual) and, if want_tangent, the tangent
    into the blocks ``vals`` through the block map ``bmap`` and ``remap``
    (:func:`hpccell.assembly.add_element`).

    Returns the number of tets with J <= 0 (0 = inside the domain); on a domain error
    r and vals are left partly filled and must not be used.
    """
    F = np.empty((3, 3))
    Finv = np.empty((3, 3))
    Gd = np.empty((4, 3))
    B = np.empty((4, 3))
    P = np.empty((3, 3))
    Ke = np.empty((12, 12))
    bad = 0
    for e in range(tet.shape[0]):
        ge = g[e]
        ginv = 1.0 / ge
        _deformation(x, tet, G, e, ginv, F)
        J = _det_inv(F, Finv)
        if J <= 0.0:
            bad += 1
            continue
        lnJ = math.log(J)
        m = mu[e]
        l = lam[e]
        Vg = vol[e] * ge * ge * ge
        c = l * lnJ - m
        for i in range(3):
            for K in range(3):
                P[i, K] = m * F[i, K] + c * Finv[K, i]
        for a in range(4):
            for K in range(3):
                Gd[a, K] = G[e, a, K] * ginv
            for i in range(3):
                s = 0.0
                b = 0.0
                for K in range(3):
                    s += P[i, K] * Gd[a, K]
                    b += Finv[K, i] * Gd[a, K]
                if want_residual:
                    r[tet[e, a], i] += Vg * s
                B[a, i] = b
        if want_tangent:
            _element_stiffness(Gd, B, Vg * m, Vg * (m - l * lnJ), Vg * l, Ke)
            add_element(vals, bmap, e, remap, Ke, 4)
    return bad


@njit(cache=True, inline="always")
def _element_stiffness(Gd, B, c1, c2, c3, K):
    """The exact element tangent K (12 × 12) of one tet: c1 = V μ, c2 = V (μ − λ ln J),
    c3 = V λ, Gd the shape-function gradients over the grown reference, B = F⁻ᵀ Gd."""
    for a in range(4):
        for b in range(4):
            gg = Gd[a, 0] * Gd[b, 0] + Gd[a, 1] * Gd[b, 1] + Gd[a, 2] * Gd[b, 2]
            for i in range(3):
                for j in range(3):
                    v = c2 * B[a, j] * B[b, i] + c3 * B[a, i] * B[b, j]
                    if i == j:
                        v += c1 * gg
                    K[3 * a + i, 3 * b + j] = v


@njit(cache=True, inline="always")
def _sym_eig3(A, w, V):
    """Eigen-decomposition of a symmetric 3 × 3 matrix by cyclic Jacobi rotations (A is
    overwritten): eigenvalues w, eigenvectors as the columns of V (not sorted)."""
    for i in range(3):
        for j in range(3):
            V[i, j] = 1.0 if i == j else 0.0
    for sweep in range(12):
        off = A[0, 1] * A[0, 1] + A[0, 2] * A[0, 2] + A[1, 2] * A[1, 2]
        scale = A[0, 0] * A[0, 0] + A[1, 1] * A[1, 1] + A[2, 2] * A[2, 2]
        if off <= 1e-30 * scale or off == 0.0:
            break
        for p in range(2):
            for q in range(p + 1, 3):
                if A[p, q] == 0.0:
                    continue
                theta = (A[q, q] - A[p, p]) / (2.0 * A[p, q])
                t = (1.0 if theta >= 0.0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(3):  # A <- Jᵀ A J
                    akp, akq = A[k, p], A[k, q]
                    A[k, p] = c * akp - s * akq
                    A[k, q] = s * akp + c * akq
                for k in range(3):
                    apk, aqk = A[p, k], A[q, k]
                    A[p, k] = c * apk - s * aqk
                    A[q, k] = s * apk + c * aqk
                for k in range(3):
                    vkp, vkq = V[k, p], V[k, q]
                    V[k, p] = c * vkp - s * vkq
                    V[k, q] = s * vkp + c * vkq
    for i in range(3):
        w[i] = A[i, i]


@njit(cache=True)
def tangent_psd_kernel(x, tet, G, vol, g, lam, mu, vals, bmap, remap, vals_exact):
    """The tangent with each element's stress derivative 𝔸 = ∂P/∂F_d projected onto
    positive semi-definite (negative eigenvalues clamped to zero): K⁺ = V_g Dᵀ 𝔸⁺ D, the
    projected Hessian of projected-Newton methods (Teran et al. 2005). The eigensystem of
    𝔸 = μ I + (μ − λ ln J) T + λ f fᵀ is analytic in the singular values σ of F_d
    (F_d = U Σ Vᵀ): the twist/flip pairs μ ∓ (μ − λ ln J)/(σ_i σ_k) with eigenmatrices
    U (e_i e_kᵀ ∓ e_k e_iᵀ) Vᵀ/√2, and the 3 × 3 block μ I + (μ − λ ln J) Σ⁻² + λ s sᵀ
    (s = 1/σ) on U diag(·) Vᵀ (Smith, de Goes, Kim 2019). Only the negative modes are
    subtracted from the exact element matrix, which also goes into ``vals_exact`` when
    that is not empty (both tangents in one pass). Returns the elements changed, or −1
    on a domain error."""
    F = np.empty((3, 3))
    Finv = np.empty((3, 3))
    Gd = np.empty((4, 3))
    B = np.empty((4, 3))
    K = np.empty((12, 12))
    C = np.empty((3, 3))
    V = np.empty((3, 3))
    U = np.empty((3, 3))
    sig2 = np.empty(3)
    sig = np.empty(3)
    M = np.empty((3, 3))
    wM = np.empty(3)
    VM = np.empty((3, 3))
    Q = np.empty((3, 3))
    gv = np.empty(12)
    clamped = 0
    exact = len(vals_exact) > 0
    r2 = 1.0 / math.sqrt(2.0)
    for e in range(tet.shape[0]):
        ge = g[e]
        ginv = 1.0 / ge
        _deformation(x, tet, G, e, ginv, F)
        J = _det_inv(F, Finv)
        if J <= 0.0:
            return -1
        lnJ = math.log(J)
        m = mu[e]
        l = lam[e]
        Vg = vol[e] * ge * ge * ge
        for a in range(4):
            for k in range(3):
                Gd[a, k] = G[e, a, k] * ginv
            for i in range(3):
                b = 0.0
                for k in range(3):
                    b += Finv[k, i] * Gd[a, k]
                B[a, i] = b
        _element_stiffness(Gd, B, Vg * m, Vg * (m - l * lnJ), Vg * l, K)
        if exact:
            add_element(vals_exact, bmap, e, remap, K, 4)
        # singular values and vectors of F_d from C = FᵀF
        for i in range(3):
            for j in range(3):
                s_ = 0.0
                for k in range(3):
                    s_ += F[k, i] * F[k, j]
                C[i, j] = s_
        _sym_eig3(C, sig2, V)
        for i in range(3):
            sig[i] = math.sqrt(max(sig2[i], 1e-300))
            for k in range(3):
                U[k, i] = (F[k, 0] * V[0, i] + F[k, 1] * V[1, i] + F[k, 2] * V[2, i]) / sig[i]
        cm = m - l * lnJ
        changed = False
        # twist (−) and flip (+) pairs
        for i in range(2):
            for k in range(i + 1, 3):
                for sgn in (-1.0, 1.0):
                    nu = m + sgn * cm / (sig[i] * sig[k])
                    if nu >= 0.0:
                        continue
                    for p in range(3):
                        for q in range(3):
                            Q[p, q] = r2 * (U[p, i] * V[q, k] + sgn * U[p, k] * V[q, i])
                    _add_mode(K, Q, Gd, -Vg * nu, gv)
                    changed = True
        # the 3 × 3 block on the diagonal modes
        for i in range(3):
            for k in range(3):
                M[i, k] = l / (sig[i] * sig[k])
            M[i, i] += m + cm / (sig[i] * sig[i])
        _sym_eig3(M, wM, VM)
        for n in range(3):
            nu = wM[n]
            if nu >= 0.0:
                continue
            for p in range(3):
                for q in range(3):
                    Q[p, q] = U[p, 0] * VM[0, n] * V[q, 0] + U[p, 1] * VM[1, n] * V[q, 1] + U[p, 2] * VM[2, n] * V[q, 2]
            _add_mode(K, Q, Gd, -Vg * nu, gv)
            changed = True
        if changed:
            clamped += 1
        add_element(vals, bmap, e, remap, K, 4)
    return clamped


@njit(cache=True, inline="always")
def _add_mode(K, Q, Gd, coef, gv):
    """K += coef g gᵀ with g_(a, i) = (Q Gd_a)_i: an eigenmode Q of ∂P/∂F mapped onto the
    element's nodes."""
    for a in range(4):
        for i in range(3):
            gv[3 * a + i] = Q[i, 0] * Gd[a, 0] + Q[i, 1] * Gd[a, 1] + Q[i, 2] * Gd[a, 2]
    for r in range(12):
        cr = coef * gv[r]
        for c in range(12):
            K[r, c] += cr * gv[c]


@njit(cache=True)
def min_jacobian(x, tet, G, g):
    """Smallest det F_d over the tets (how close a state is to inversion)."""
    F = np.empty((3, 3))
    Finv = np.empty((3, 3))
    out = np.inf
    for e in range(tet.shape[0]):
        _deformation(x, tet, G, e, 1.0 / g[e], F)
        J = _det_inv(F, Finv)
        if J < out:
            out = J
    return out


class NeoHookeanGrowth(Term):
    """Neo-Hookean elasticity with isotropic growth F_g = g I, on the local tets.

    ``tets`` (m, 4) local node indices, ``X`` reference positions of the local nodes,
    ``lam``/``mu`` (kPa) per tet, ``g`` per tet (set with :meth:`set_growth`).
    """

    name = "elastic"

    def __init__(self, X: np.ndarray, tets: np.ndarray, lam, mu):
        self.tets = np.ascontiguousarray(tets, dtype=np.int64)
        self.G, self.vol = reference_gradients(X, self.tets)
        m = len(self.tets)
        self.lam = np.broadcast_to(np.asarray(lam, dtype=float), (m,)).copy()
        self.mu = np.broadcast_to(np.asarray(mu, dtype=float), (m,)).copy()
        if (self.lam <= 0).any() or (self.mu <= 0).any():
            raise ValueError("neo-Hookean constants must be positive")
        self.g = np.ones(m)
        self._no_map = np.empty((0, 16), dtype=np.int32)
        self._no_remap = np.empty(0, dtype=np.int64)
        self._no_vals = np.empty((0, 3, 3))

    def set_growth(self, g_per_tet: np.ndarray) -> None:
        self.g[:] = g_per_tet

    def elements(self):
        return self.tets

    def energy(self, x):
        return energy_kernel(x, self.tets, self.G, self.vol, self.g, self.lam, self.mu)

    def add_residual(self, x, r):
        return residual_tangent_kernel(x, self.tets, self.G, self.vol, self.g, self.lam, self.mu,
                                       r, self._no_vals, self._no_map, self._no_remap, False) == 0

    def add_tangent(self, x, vals, maps: Maps):
        bad = residual_tangent_kernel(x, self.tets, self.G, self.vol, self.g, self.lam, self.mu,
                                      np.empty((0, 3)), vals, maps.bmap, maps.remap, True, False)
        if bad:
            raise FloatingPointError("tangent requested outside the domain (J <= 0)")

    def add_tangent_psd(self, x, vals, maps: Maps):
        """The tangent projected onto positive semi-definite element by element (for the
        preconditioner, or projected Newton); ``self.clamped`` counts the elements."""
        n = tangent_psd_kernel(x, self.tets, self.G, self.vol, self.g, self.lam, self.mu, vals, maps.bmap,
                               maps.remap, self._no_vals)
        if n < 0:
            raise FloatingPointError("tangent requested outside the domain (J <= 0)")
        self.clamped = n

    def add_tangents(self, x, vals, pvals, maps: Maps):
        """The exact tangent into ``vals`` and the projected one into ``pvals`` in one
        pass over the tets (the projection starts from the exact element matrix)."""
        n = tangent_psd_kernel(x, self.tets, self.G, self.vol, self.g, self.lam, self.mu, pvals, maps.bmap,
                               maps.remap, vals)
        if n < 0:
            raise FloatingPointError("tangent requested outside the domain (J <= 0)")
        self.clamped = n

    def add_residual_tangent(self, x, r, vals, maps: Maps) -> bool:
        """Both at once (one pass over the tets); False on a domain error."""
        return residual_tangent_kernel(x, self.tets, self.G, self.vol, self.g, self.lam, self.mu,
                                       r, vals, maps.bmap, maps.remap, True) == 0

    def cauchy_stress(self, x) -> np.ndarray:
        """(m, 3, 3) Cauchy stress σ = J⁻¹ P Fᵀ of the elastic part F_d (kPa), per tet."""
        p = x[self.tets]
        F = np.einsum("eai,eaK->eiK", p, self.G) / self.g[:, None, None]
        J = np.linalg.det(F)
        Finv = np.linalg.inv(F)
        lnJ = np.log(J)
        P = self.mu[:, None, None] * F + (self.lam * lnJ - self.mu)[:, None, None] * np.transpose(Finv, (0, 2, 1))
        return np.einsum("eiK,ejK->eij", P, F) / J[:, None, None]

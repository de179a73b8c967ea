"""Cell-cell penalty contact, node to surface (MODEL.md §2, chapter eqs. 1.7-1.8).

For a surface node a of one cell and the other cell's deformed triangulated surface, Δ_a
is the signed distance (positive outside) and π_a = ⟨−Δ_a⟩ the penetration; the energy is
the nodal quadrature of κ_p/2 ∫ π² dS over both surfaces of every pair:

    E = κ_p/2 Σ_a A_a π_a²     (A_a the node's reference tributary area)

Δ_a is measured to the closest point of the candidate triangles. Its sign comes from the
angle-weighted pseudo-normal of the closest feature (face, edge or vertex; Bærentzen &
Aanæs 2005), which is exact for closed triangulations even where a pressed cell is no
longer convex. With the closest feature fixed, Δ is a smooth function of the node and the
triangle's three nodes: face Δ = n̂·(x − x₁), edge or vertex Δ = s |x − p*|. Gradient and
tangent are taken of that function (tangent by complex-step differentiation of the
analytic gradient: exact to round-off); the active set (which nodes penetrate, which
feature is closest) is refreshed at every residual evaluation and kept for the tangent at
the same state, so the tangent is the exact derivative away from feature switches.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from hpccell.physics.base import Term

_H = 1e-30
FACE, EDGE01, EDGE12, EDGE20, VERT0, VERT1, VERT2 = range(7)


@njit(cache=True)
def closest_feature(x, a, b, c):
    """Closest point of triangle (a, b, c) to x: (feature id, point). Ericson's regions."""
    ab = b - a
    ac = c - a
    ap = x - a
    d1 = ab @ ap
    d2 = ac @ ap
    if d1 <= 0.0 and d2 <= 0.0:
        return VERT0, a.copy()
    bp = x - b
    d3 = ab @ bp
    d4 = ac @ bp
    if d3 >= 0.0 and d4 <= d3:
        return VERT1, b.copy()
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        return EDGE01, a + v * ab
    cp = x - c
    d5 = ab @ cp
    d6 = ac @ cp
    if d6 >= 0.0 and d5 <= d6:
        return VERT2, c.copy()
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return EDGE20, a + w * ac
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return EDGE12, b + w * (c - b)
    denom = 1.0 / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    return FACE, a + ab * v + ac * w


@njit(cache=True)
def _signed_distance_grad(p, feature, sign, g):
    """Δ and its gradient (4, 3) wrt (x, t0, t1, t2) for a fixed closest feature.

    Complex-safe (used with complex p for the complex-step tangent)."""
    x, a, b, c = p[0], p[1], p[2], p[3]
    for k in range(4):
        for j in range(3):
            g[k, j] = 0.0 * p[0, 0]
    if feature == FACE:
        n = np.cross(b - a, c - a)
        nn = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
        nh = n / nn
        d = x - a
        dist = nh[0] * d[0] + nh[1] * d[1] + nh[2] * d[2]
        # ∂Δ/∂x = n̂; ∂Δ/∂n = (I − n̂n̂ᵀ) d / |n|; n = (b − a) × (c − a)
        q = (d - dist * nh) / nn
        g[0] = nh
        g[2] = np.cross(c - a, q)   # ∂n/∂b · q: δb × (c − a) · q = δb · ((c − a) × q)
        g[3] = np.cross(q, b - a)   # (b − a) × δc · q = δc · (q × (b − a))
        g[1] = -nh - g[2] - g[3]
        return dist
    if feature >= VERT0:
        k = 1 + feature - VERT0
        d = x - p[k]
        r = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        u = sign * d / r
        g[0] = u
        g[k] = -u
        return sign * r
    # edge (i, j): closest point on the segment's line
    if feature == EDGE01:
        i, j = 1, 2
    elif feature == EDGE12:
        i, j = 2, 3
    else:
        i, j = 3, 1
    e = p[j] - p[i]
    ee = e[0] * e[0] + e[1] * e[1] + e[2] * e[2]
    d = x - p[i]
    t = (d[0] * e[0] + d[1] * e[1] + d[2] * e[2]) / ee
    v = d - t * e
    r = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    u = sign * v / r
    # r = |x − p_i − t e| with t the minimiser: ∂r/∂x = û, ∂r/∂p_i = −(1 − t) û, ∂r/∂p_j = −t û
    g[0] = u
    g[i] = -(1.0 - t) * u
    g[j] = -t * u
    return sign * r


@njit(cache=True)
def find_active(x, nodes, areas, cand_ptr, cand_tri, tris, pseudo_face, pseudo_edge, pseudo_vert, edge_of):
    """For each node: closest candidate triangle, feature and sign; returns the active
    (penetrating) ones as (node index, triangle, feature, sign)."""
    n = len(nodes)
    act_node = np.empty(n, dtype=np.int64)
    act_tri = np.empty(n, dtype=np.int64)
    act_feat = np.empty(n, dtype=np.int64)
    act_sign = np.empty(n)
    m = 0
    for k in range(n):
        xa = x[nodes[k]]
        best = 1e300
        bt = -1
        bf = -1
        bp = np.zeros(3)
        for q in range(cand_ptr[k], cand_ptr[k + 1]):
            t = cand_tri[q]
            f, pt = closest_feature(xa, x[tris[t, 0]], x[tris[t, 1]], x[tris[t, 2]])
            d = xa - pt
            dd = d @ d
            if dd < best:
                best, bt, bf, bp = dd, t, f, pt
        if bt < 0:
            continue
        if bf == FACE:
            nrm = pseudo_face[bt]
        elif bf >= VERT0:
            nrm = pseudo_vert[tris[bt, bf - VERT0]]
        else:
            nrm = pseudo_edge[edge_of[bt, bf - EDGE01]]
        s = 1.0 if (xa - bp) @ nrm >= 0.0 else -1.0
        if s < 0.0:
            act_node[m], act_tri[m], act_feat[m], act_sign[m] = k, bt, bf, s
            m += 1
    return act_node[:m], act_tri[:m], act_feat[:m], act_sign[:m]


def pseudo_normals(x: np.ndarray, tris: np.ndarray):
    """Angle-weighted pseudo-normals of a closed outward triangulation: per face, per
    edge (sum of the two face normals) and per vertex (faces weighted by their angle at
    the vertex). Returns (face (k,3), edge (n_edges,3), vertex (n,3), edge id of each
    triangle's edges (k,3) ordered 01, 12, 20)."""
    p = x[tris]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    fn = n / np.linalg.norm(n, axis=1, keepdims=True)
    e = np.stack([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]], axis=1)  # (k, 3, 2)
    key = np.sort(e, axis=2).reshape(-1, 2)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    en = np.zeros((len(uniq), 3))
    np.add.at(en, inv, np.repeat(fn, 3, axis=0))
    vn = np.zeros((len(x), 3))
    for k in range(3):
        u = p[:, (k + 1) % 3] - p[:, k]
        v = p[:, (k + 2) % 3] - p[:, k]
        ang = np.arccos(np.clip(np.einsum("ij,ij->i", u, v) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1)),
                                -1.0, 1.0))
        np.add.at(vn, tris[:, k], ang[:, None] * fn)
    return fn, en, vn, inv.reshape(-1, 3)


@njit(cache=True)
def contact_energy_grad(x, nodes, areas, tris, act_node, act_tri, act_feat, act_sign, kappa, r, want_grad):
    p = np.empty((4, 3))
    g = np.empty((4, 3))
    e = 0.0
    for m in range(len(act_node)):
        a = nodes[act_node[m]]
        t = act_tri[m]
        p[0] = x[a]
        for k in range(3):
            p[1 + k] = x[tris[t, k]]
        dist = _signed_distance_grad(p, act_feat[m], act_sign[m], g)
        if dist >= 0.0:
            continue
        A = areas[act_node[m]]
        e += 0.5 * kappa * A * dist * dist
        if want_grad:
            c = kappa * A * dist
            r[a] += c * g[0]
            for k in range(3):
                r[tris[t, k]] += c * g[1 + k]
    return e


@njit(cache=True)
def contact_tangent(x, nodes, areas, tris, act_node, act_tri, act_feat, act_sign, kappa, vals, kmap):
    pc = np.empty((4, 3), dtype=np.complex128)
    gc = np.empty((4, 3), dtype=np.complex128)
    for m in range(len(act_node)):
        a = nodes[act_node[m]]
        t = act_tri[m]
        for c in range(3):
            pc[0, c] = x[a, c]
            for k in range(3):
                pc[1 + k, c] = x[tris[t, k], c]
        A = areas[act_node[m]]
        for col in range(12):
            q, c = col // 3, col % 3
            pc[q, c] += 1j * _H
            dist = _signed_distance_grad(pc, act_feat[m], act_sign[m], gc)
            pc[q, c] -= 1j * _H
            # gradient of κ A Δ²/2 is κ A Δ ∇Δ
            for row in range(12):
                vals[kmap[m, row * 12 + col]] += (kappa * A * dist * gc[row // 3, row % 3]).imag / _H


class NodeSurfaceContact(Term):
    """Penalty contact of ``nodes`` (with tributary ``areas``) against surface ``tris``.

    ``candidates``: for each node, the triangles it may touch (CSR: ``cand_ptr``,
    ``cand_tri``), from the neighbour search. Both directions of a cell pair are two
    instances (or one with both node lists). The pattern covers every candidate
    (node, triangle) coupling, so the active set may change freely within it.
    """

    name = "contact"

    def __init__(self, nodes, areas, tris, cand_ptr, cand_tri, penalty: float):
        if penalty <= 0:
            raise ValueError("contact penalty must be > 0")
        self.nodes = np.asarray(nodes, dtype=np.int64)
        self.areas = np.asarray(areas, dtype=float)
        self.tris = np.ascontiguousarray(tris, dtype=np.int64)
        self.cand_ptr = np.asarray(cand_ptr, dtype=np.int64)
        self.cand_tri = np.asarray(cand_tri, dtype=np.int64)
        self.kappa = float(penalty)
        self._active = None
        self._active_x = None

    def node_pairs(self):
        k = np.repeat(np.arange(len(self.nodes)), np.diff(self.cand_ptr))
        elems = np.column_stack([self.nodes[k], self.tris[self.cand_tri]])  # (q, 4)
        i, j = np.triu_indices(4, 1)
        return np.column_stack([elems[:, i].ravel(), elems[:, j].ravel()])

    def bind(self, pattern):
        self.pattern = pattern

    def active(self, x):
        if self._active_x is None or self._active_x.shape != x.shape or not np.array_equal(self._active_x, x):
            fn, en, vn, edge_of = pseudo_normals(x, self.tris)
            self._active = find_active(x, self.nodes, self.areas, self.cand_ptr, self.cand_tri, self.tris,
                                       fn, en, vn, edge_of)
            self._active_x = x.copy()
        return self._active

    def energy(self, x):
        an, at, af, sg = self.active(x)
        return contact_energy_grad(x, self.nodes, self.areas, self.tris, an, at, af, sg, self.kappa,
                                   np.empty((0, 3)), False)

    def add_residual(self, x, r):
        an, at, af, sg = self.active(x)
        contact_energy_grad(x, self.nodes, self.areas, self.tris, an, at, af, sg, self.kappa, r, True)
        return True

    def add_tangent(self, x, vals):
        an, at, af, sg = self.active(x)
        if len(an) == 0:
            return
        elems = np.column_stack([self.nodes[an], self.tris[at]])
        kmap = self.pattern.element_map(elems)
        contact_tangent(x, self.nodes, self.areas, self.tris, an, at, af, sg, self.kappa, vals, kmap)

    def penetration(self, x) -> np.ndarray:
        """Penetration π of every node (µm; 0 where not in contact)."""
        an, at, af, sg = self.active(x)
        out = np.zeros(len(self.nodes))
        g = np.empty((4, 3))
        for m in range(len(an)):
            p = np.vstack([x[self.nodes[an[m]]], x[self.tris[at[m]]]])
            out[an[m]] = -_signed_distance_grad(p, af[m], sg[m], g)
        return np.maximum(out, 0.0)

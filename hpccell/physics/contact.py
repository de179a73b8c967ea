"""Cell-cell penalty contact, node to surface (docs/model.md §2, chapter eqs. 1.7-1.8).

For a slave point a of one cell (a surface node, or an edge midpoint) and the other
cell's deformed triangulated surface, d_a is the Euclidean distance to the closest point
of the candidate triangles (the plane distance on a face), and the penetrating points
(inside the other surface) carry the penalty

    E = κ_p/2 Σ_a A_a d_a²     (A_a the point's reference tributary area),

the nodal quadrature of κ_p/2 ∫ π² dS over both surfaces of every pair. The inside
test is the sign against the angle-weighted pseudo-normal of the closest feature (face,
edge or vertex; Bærentzen & Aanæs 2005), which is exact for closed triangulations even
where a pressed cell is no longer convex. Every evaluation measures each point afresh
(:func:`find_active`), so the energy is continuously differentiable where the closest
feature changes: the squared distance to a triangle is C¹ across its face, edge and
vertex regions, and it is zero with a zero gradient where a point enters or leaves
contact. Its Hessian is exact (:func:`smooth_tangents`): a face's κ A (∇Δ∇Δᵀ + Δ∇²Δ)
(:func:`face_distance_hessian`), an edge's that of ½ min_τ |x − p_i − τ (p_j − p_i)|²
with τ eliminated, a vertex's [I −I; −I I]. (The gradient still turns where the closest
triangle changes inside the other cell, on the bisector of a convex edge: by the
dihedral angle, times κ_p d, which is small at the penetrations a penalty allows.)
"""
from __future__ import annotations

import numpy as np
from numba import njit

from hpccell.physics.base import Maps, Term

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
def _face_distance_grad(p, g):
    """Δ = n̂·(x − t0) of the point x = p[0] to the plane of the triangle p[1:4] (its own
    normal n̂, moving with it) and its gradient (4, 3) wrt (x, t0, t1, t2). Complex-safe."""
    x, a, b, c = p[0], p[1], p[2], p[3]
    n = np.cross(b - a, c - a)
    nn = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    nh = n / nn
    d = x - a
    dist = nh[0] * d[0] + nh[1] * d[1] + nh[2] * d[2]
    # ∂Δ/∂x = n̂; ∂Δ/∂n = (I − n̂n̂ᵀ) d / |n|; n = (b − a) × (c − a)
    q = (d - dist * nh) / nn
    g[0] = nh
    g[2] = np.cross(c - a, q)   # δb × (c − a) · q = δb · ((c − a) × q)
    g[3] = np.cross(q, b - a)   # (b − a) × δc · q = δc · (q × (b − a))
    g[1] = -nh - g[2] - g[3]
    return dist


#: ties that round-off must not decide (relative to the triangle's longest edge): a
#: closest point within TIE of an edge or vertex of its triangle is that edge or vertex
#: (:func:`snap_feature`), and among candidate triangles whose distances are within TIE of
#: the smallest the first in the cell's triangle order is taken (:func:`find_active`).
#: Aligned or mirrored surfaces put slave points exactly on such boundaries, where the
#: 1e-12 differences between rank counts would otherwise pick other features (and
#: pseudo-normals) on other rank counts
TIE = 1e-8


@njit(cache=True)
def _edge_point(x, p, q, tol):
    """Closest point of segment p→q to x, snapped to an end within tol: (τ, point)."""
    e = q - p
    tau = ((x - p) @ e) / (e @ e)
    if tau <= tol:
        return 0.0, p.copy()
    if tau >= 1.0 - tol:
        return 1.0, q.copy()
    return tau, p + tau * e


@njit(cache=True)
def snap_feature(x, a, b, c, f, pt, tol):
    """The closest feature (f, point) of :func:`closest_feature`, moved to the edge or
    vertex it lies on within ``tol`` (barycentric weight, or edge parameter): a face point
    whose weight of one vertex is at most tol is on the opposite edge, one with two such
    weights is on the remaining vertex, an edge point within tol of an end is that vertex.
    Exact ties between regions (a point right above an edge) get one answer whatever the
    round-off."""
    if f == FACE:
        v0 = b - a
        v1 = c - a
        v2 = pt - a
        d00 = v0 @ v0
        d01 = v0 @ v1
        d11 = v1 @ v1
        d20 = v2 @ v0
        d21 = v2 @ v1
        den = d00 * d11 - d01 * d01
        wb = (d11 * d20 - d01 * d21) / den
        wc = (d00 * d21 - d01 * d20) / den
        wa = 1.0 - wb - wc
        sa, sb, sc = wa <= tol, wb <= tol, wc <= tol
        n = int(sa) + int(sb) + int(sc)
        if n >= 2:
            if not sa:
                return VERT0, a.copy()
            if not sb:
                return VERT1, b.copy()
            return VERT2, c.copy()
        if n == 0:
            return FACE, pt
        if sc:
            f, p, q = EDGE01, a, b
        elif sa:
            f, p, q = EDGE12, b, c
        else:
            f, p, q = EDGE20, c, a
        tau, pt = _edge_point(x, p, q, tol)
    elif f <= EDGE20:
        if f == EDGE01:
            p, q = a, b
        elif f == EDGE12:
            p, q = b, c
        else:
            p, q = c, a
        tau, pt = _edge_point(x, p, q, tol)
    else:
        return f, pt
    if tau == 0.0:  # the segment's start
        return VERT0 + (f - EDGE01), pt
    if tau == 1.0:  # its end
        return VERT0 + (f - EDGE01 + 1) % 3, pt
    return f, pt


@njit(cache=True)
def _dist2(x, t0, t1, t2, px, py, pz):
    """Squared distance from (px, py, pz) to the triangle of the rows t0, t1, t2 of x:
    :func:`closest_feature`'s regions in scalars (no temporaries; the search screens
    every candidate with it)."""
    ax, ay, az = x[t0, 0], x[t0, 1], x[t0, 2]
    abx, aby, abz = x[t1, 0] - ax, x[t1, 1] - ay, x[t1, 2] - az
    acx, acy, acz = x[t2, 0] - ax, x[t2, 1] - ay, x[t2, 2] - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return apx * apx + apy * apy + apz * apz
    bpx, bpy, bpz = px - x[t1, 0], py - x[t1, 1], pz - x[t1, 2]
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return bpx * bpx + bpy * bpy + bpz * bpz
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        qx, qy, qz = apx - v * abx, apy - v * aby, apz - v * abz
        return qx * qx + qy * qy + qz * qz
    cpx, cpy, cpz = px - x[t2, 0], py - x[t2, 1], pz - x[t2, 2]
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return cpx * cpx + cpy * cpy + cpz * cpz
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        qx, qy, qz = apx - w * acx, apy - w * acy, apz - w * acz
        return qx * qx + qy * qy + qz * qz
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        qx = bpx - w * (x[t2, 0] - x[t1, 0])
        qy = bpy - w * (x[t2, 1] - x[t1, 1])
        qz = bpz - w * (x[t2, 2] - x[t1, 2])
        return qx * qx + qy * qy + qz * qz
    denom = 1.0 / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    qx = apx - abx * v - acx * w
    qy = apy - aby * v - acy * w
    qz = apz - abz * v - acz * w
    return qx * qx + qy * qy + qz * qz


#: a point is left out of a bounded search (:func:`find_active_bounded`) only when its
#: distance bound exceeds this (µm): a guard against round-off in the
#: bound's arithmetic, far below any penetration the penalty resolves
BOUND_SLACK = 1e-9


@njit(cache=True)
def find_active(x, pts, wts, cand_ptr, cand_tri, tris, tris_local, pseudo_face, pseudo_edge, pseudo_vert, edge_of):
    """For each slave point: closest candidate triangle, feature and sign; returns the
    active (penetrating) ones as (point index, triangle, feature, unit pseudo-normal,
    edge parameter). Ties within
    :data:`TIE` are decided by the triangle order and by :func:`snap_feature`, not by
    round-off."""
    return find_active_bounded(x, pts, wts, cand_ptr, cand_tri, tris, tris_local, pseudo_face, pseudo_edge,
                               pseudo_vert, edge_of, np.empty(0), np.empty(0))


@njit(cache=True)
def find_active_bounded(x, pts, wts, cand_ptr, cand_tri, tris, tris_local, pseudo_face, pseudo_edge, pseudo_vert,
                        edge_of, lower, moved):
    """:func:`find_active`, skipping the points that cannot be active. ``lower`` (one per
    point, or empty: no skipping): a lower bound on each point's distance to its nearest
    candidate at the positions of the last search, where it was outside (−inf: unknown);
    ``moved`` (one per node): how far each node moved since. Point-triangle distance is
    1-Lipschitz in the point and in each corner (the triangle's points are convex
    combinations of its corners), so a point whose nodes and candidates' corners moved
    at most δ is still farther than ``lower`` − 2δ from every candidate; above
    BOUND_SLACK it is not searched and not active. The answer is the full
    search's wherever the candidates hold each point's nearest point of the master
    surface, which the neighbour lists guarantee within their skin: the sign is then
    the surface's inside or outside, and a point outside gets inside only through the
    surface, at distance 0. (A point farther from its candidates than the lists cover
    can get an inside sign from a patch's rim in the full search; the bounded one may
    skip it.)
    ``lower`` is updated in place to the bounds at x (a searched point's distance when
    outside, 0 when inside)."""
    bounded = len(lower) > 0
    n = len(pts)
    act_node = np.empty(n, dtype=np.int64)
    act_tri = np.empty(n, dtype=np.int64)
    act_feat = np.empty(n, dtype=np.int64)
    act_nrm = np.empty((n, 3))
    act_t = np.zeros(n)
    width = 0
    for k in range(n):
        width = max(width, cand_ptr[k + 1] - cand_ptr[k])
    dists = np.empty(width)
    scales = np.empty(width)
    # every triangle's bounding sphere (centroid, farthest corner) and scale (longest
    # edge) at x, for the triangles some point may touch: a triangle whose sphere is
    # farther than the best distance so far plus its tie width cannot be the closest nor
    # tie with it, and is skipped without changing the result
    # (made on first use, for the triangles of the points searched)
    nt = len(tris)
    ready = np.zeros(nt, dtype=np.bool_)
    tc = np.empty((nt, 3))
    tr = np.empty(nt)
    ts = np.empty(nt)
    m = 0
    xa = np.empty(3)
    for k in range(n):
        q0 = cand_ptr[k]
        nq = cand_ptr[k + 1] - q0
        if nq == 0:
            continue
        i0, i1, w0, w1 = pts[k, 0], pts[k, 1], wts[k, 0], wts[k, 1]
        if bounded:
            d = moved[i0] if w0 != 0.0 else 0.0
            if w1 != 0.0:
                d = max(d, moved[i1])
            for q in range(q0, q0 + nq):
                t = cand_tri[q]
                d = max(d, moved[tris[t, 0]], moved[tris[t, 1]], moved[tris[t, 2]])
            lb = lower[k] - 2.0 * d * (1.0 + 1e-12)
            if lb > BOUND_SLACK:
                lower[k] = lb
                continue
        for q in range(q0, q0 + nq):
            t = cand_tri[q]
            if ready[t]:
                continue
            ready[t] = True
            a, b, c = x[tris[t, 0]], x[tris[t, 1]], x[tris[t, 2]]
            for i in range(3):
                tc[t, i] = (a[i] + b[i] + c[i]) / 3.0
            r2 = 0.0
            for v in (a, b, c):
                r2 = max(r2, (v[0] - tc[t, 0]) ** 2 + (v[1] - tc[t, 1]) ** 2 + (v[2] - tc[t, 2]) ** 2)
            tr[t] = np.sqrt(r2)
            ts[t] = np.sqrt(max((b - a) @ (b - a), (c - b) @ (c - b), (a - c) @ (a - c)))
        px = w0 * x[i0, 0] + w1 * x[i1, 0]
        py = w0 * x[i0, 1] + w1 * x[i1, 1]
        pz = w0 * x[i0, 2] + w1 * x[i1, 2]
        xa[0], xa[1], xa[2] = px, py, pz
        # screening, in scalars: the candidate with the nearest bounding sphere first (a
        # tight bound early prunes the rest), then the others; the distances decide the
        # closest triangle and its ties as before; its feature is then found exactly
        # (closest_feature and snap_feature, once per point)
        best = 1e300
        if nq > 1:
            first = 0
            lb_first = 1e300
            for j in range(nq):
                t = cand_tri[q0 + j]
                scales[j] = ts[t]
                lb = np.sqrt((px - tc[t, 0]) ** 2 + (py - tc[t, 1]) ** 2 + (pz - tc[t, 2]) ** 2) - tr[t]
                dists[j] = lb
                if lb < lb_first:
                    lb_first, first = lb, j
            for jj in range(nq):
                j = first if jj == 0 else (jj - 1 if jj <= first else jj)
                t = cand_tri[q0 + j]
                if dists[j] > best + 2.0 * TIE * ts[t]:  # farther than the closest so far: not it, nor a tie
                    dists[j] = 1e300
                    continue
                dists[j] = np.sqrt(_dist2(x, tris[t, 0], tris[t, 1], tris[t, 2], px, py, pz))
                best = min(best, dists[j])
            # the first triangle (in the cell's order) within TIE of the closest
            j = 0
            while dists[j] > best + TIE * scales[j]:
                j += 1
        else:
            j = 0
        bt = cand_tri[q0 + j]
        a, b, c = x[tris[bt, 0]], x[tris[bt, 1]], x[tris[bt, 2]]
        bf, bp = closest_feature(xa, a, b, c)
        bf, bp = snap_feature(xa, a, b, c, bf, bp, TIE)
        dd = xa - bp
        dists[j] = np.sqrt(dd @ dd)
        if bf == FACE:
            nrm = pseudo_face[bt]
        elif bf >= VERT0:
            nrm = pseudo_vert[tris_local[bt, bf - VERT0]]
        else:
            nrm = pseudo_edge[edge_of[bt, bf - EDGE01]]
        s = 1.0 if (xa - bp) @ nrm >= 0.0 else -1.0
        if bounded:  # its distance to the nearest candidate, when outside (0 inside)
            lower[k] = min(best, dists[j]) * (1.0 - 1e-12) if s > 0.0 else 0.0
        if s < 0.0:
            act_node[m], act_tri[m], act_feat[m] = k, bt, bf
            act_nrm[m] = nrm / np.sqrt(nrm @ nrm)
            if bf >= EDGE01 and bf <= EDGE20:
                i0 = tris[bt, bf - EDGE01]
                i1 = tris[bt, (bf - EDGE01 + 1) % 3]
                e = x[i1] - x[i0]
                act_t[m] = ((bp - x[i0]) @ e) / (e @ e)
            m += 1
    return act_node[:m], act_tri[:m], act_feat[:m], act_nrm[:m], act_t[:m]


def edge_topology(tris: np.ndarray) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """Connectivity of a surface: (number of edges, edge id of each triangle's edges
    (k, 3) ordered 01, 12, 20, the surface's vertices (v,), the triangles in vertex-local
    ids (k, 3))."""
    e = np.stack([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]], axis=1)  # (k, 3, 2)
    key = np.sort(e, axis=2).reshape(-1, 2)
    uniq, inv = unique_pairs(key, return_inverse=True)
    verts, local = np.unique(tris, return_inverse=True)
    return len(uniq), inv.reshape(-1, 3), verts, local.reshape(-1, 3)


def unique_pairs(pairs: np.ndarray, return_inverse: bool = False):
    """np.unique(pairs, axis=0) of non-negative integer pairs (k, 2), with the same rows
    in the same order (and inverse), by one integer key per row: several times faster."""
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    width = int(pairs[:, 1].max()) + 1 if len(pairs) else 1
    key, inv = np.unique(pairs[:, 0] * width + pairs[:, 1], return_inverse=True)
    rows = np.column_stack([key // width, key % width])
    return (rows, inv) if return_inverse else rows


@njit(cache=True)
def _pseudo_normals(x, tris, edge_of, local, n_edges, n_verts):
    """Angle-weighted pseudo-normals of closed outward triangulations ``tris`` (``edge_of``,
    ``local``: each triangle's edge ids and vertex-local ids, :func:`edge_topology`): unit
    face normals (k, 3); edge normals (n_edges, 3) as the sum of their faces' (triangle
    order); vertex normals (n_verts, 3) as the angle-weighted sum (corner 0 of every
    triangle, then corner 1, then 2)."""
    k = len(tris)
    fn = np.empty((k, 3))
    for t in range(k):
        a, b, c = x[tris[t, 0]], x[tris[t, 1]], x[tris[t, 2]]
        u0, u1, u2 = b[0] - a[0], b[1] - a[1], b[2] - a[2]
        v0, v1, v2 = c[0] - a[0], c[1] - a[1], c[2] - a[2]
        n0 = u1 * v2 - u2 * v1
        n1 = u2 * v0 - u0 * v2
        n2 = u0 * v1 - u1 * v0
        L = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        fn[t, 0], fn[t, 1], fn[t, 2] = n0 / L, n1 / L, n2 / L
    en = np.zeros((n_edges, 3))
    for t in range(k):
        for q in range(3):
            e = edge_of[t, q]
            for c in range(3):
                en[e, c] += fn[t, c]
    vn = np.zeros((n_verts, 3))
    for q in range(3):
        for t in range(k):
            p = x[tris[t, q]]
            u = x[tris[t, (q + 1) % 3]] - p
            v = x[tris[t, (q + 2) % 3]] - p
            cosang = (u[0] * v[0] + u[1] * v[1] + u[2] * v[2]) / (
                np.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2]) * np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]))
            ang = np.arccos(min(max(cosang, -1.0), 1.0))
            i = local[t, q]
            for c in range(3):
                vn[i, c] += ang * fn[t, c]
    return fn, en, vn


@njit(cache=True, inline="always")
def _entry_points(x, pts, wts, tris, s, t, p):
    """p (4, 3) = (slave point s as its weighted nodes, triangle t's three corners)."""
    w0, w1 = wts[s, 0], wts[s, 1]
    a0, a1 = pts[s, 0], pts[s, 1]
    for c in range(3):
        p[0, c] = w0 * x[a0, c] + w1 * x[a1, c]
        for k in range(3):
            p[1 + k, c] = x[tris[t, k], c]


@njit(cache=True, inline="always")
def _scatter_weighted(vals, bmap, remap, m, we, blk, h):
    """Add entry m's (12 × 12) block h over (slave point, t0, t1, t2) into the blocks
    ``vals``, expanded onto the element (a0, a1, t0, t1, t2) with the slave point's
    weights ``we`` (bmap: (m, 25) block positions, through ``remap`` where it is not
    empty; blk maps the element's five nodes to h's four)."""
    for p in range(5):
        if we[p] == 0.0:
            continue
        for q in range(5):
            if we[q] == 0.0:
                continue
            wpq = we[p] * we[q]
            at = bmap[m, 5 * p + q]
            if len(remap):
                at = remap[at]
            B = vals[at]
            for i in range(3):
                for j in range(3):
                    B[i, j] += wpq * h[3 * blk[p] + i, 3 * blk[q] + j]


@njit(cache=True, inline="always")
def _cross_matrix(v, M):
    """M = [v]×, the matrix of u ↦ v × u."""
    M[0, 0] = 0.0
    M[0, 1] = -v[2]
    M[0, 2] = v[1]
    M[1, 0] = v[2]
    M[1, 1] = 0.0
    M[1, 2] = -v[0]
    M[2, 0] = -v[1]
    M[2, 1] = v[0]
    M[2, 2] = 0.0


@njit(cache=True, inline="always")
def _mm(A, B, out, sign=1.0, acc=False):
    """out (+)= sign · A @ B for 3 × 3 matrices, no allocation."""
    for i in range(3):
        for j in range(3):
            v = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
            out[i, j] = out[i, j] + sign * v if acc else sign * v


@njit(cache=True)
def face_distance_hessian(p, H, work):
    """∇²Δ (12 × 12, over (x, a, b, c)) of a face's signed distance Δ = n̂·(x − a),
    n = (b − a) × (c − a); returns Δ. With q = (I − n̂n̂ᵀ)(x − a)/|n| (∂Δ/∂n) and
    Q = −(Δ P + n̂ wᵀ + w n̂ᵀ)/|n|² (∂q/∂n; P = I − n̂n̂ᵀ, w = P(x − a)), the rows of x,
    b, c are n̂ = n/|n|, [e₂]× q and −[e₁]× q differentiated; a's row closes each column
    (translation invariance: the four gradients sum to zero). ``work``: (14, 3, 3)
    scratch (no allocation in the loop of smooth_tangents)."""
    x, a, b, c = p[0], p[1], p[2], p[3]
    P, Q, E1, E2, CB, Xq, T = work[0], work[1], work[2], work[3], work[4], work[5], work[6]
    PL, QA, QB, QC = work[7], work[8], work[9], work[10]
    e1, e2, nh = work[11, 0], work[11, 1], work[11, 2]
    w, cb, qv = work[12, 0], work[12, 1], work[12, 2]
    for k in range(3):
        e1[k] = b[k] - a[k]
        e2[k] = c[k] - a[k]
        cb[k] = c[k] - b[k]
    n0 = e1[1] * e2[2] - e1[2] * e2[1]
    n1 = e1[2] * e2[0] - e1[0] * e2[2]
    n2 = e1[0] * e2[1] - e1[1] * e2[0]
    L = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    nh[0], nh[1], nh[2] = n0 / L, n1 / L, n2 / L
    d0, d1, d2 = x[0] - a[0], x[1] - a[1], x[2] - a[2]
    dist = nh[0] * d0 + nh[1] * d1 + nh[2] * d2
    for i in range(3):
        for j in range(3):
            P[i, j] = (1.0 if i == j else 0.0) - nh[i] * nh[j]
    for i in range(3):
        w[i] = P[i, 0] * d0 + P[i, 1] * d1 + P[i, 2] * d2
        qv[i] = w[i] / L
    L2 = L * L
    for i in range(3):
        for j in range(3):
            Q[i, j] = -(dist * P[i, j] + nh[i] * w[j] + w[i] * nh[j]) / L2
            PL[i, j] = P[i, j] / L
    _cross_matrix(e1, E1)
    _cross_matrix(e2, E2)
    _cross_matrix(cb, CB)
    _cross_matrix(qv, Xq)
    # Q ∂n/∂a = Q [c − b]×, Q ∂n/∂b = −Q [e2]×, Q ∂n/∂c = Q [e1]×
    _mm(Q, CB, QA)
    _mm(Q, E2, QB, -1.0)
    _mm(Q, E1, QC)
    for i in range(12):
        for j in range(12):
            H[i, j] = 0.0
    # row x (0): ∂n̂ = P ∂n / |n|
    _mm(PL, CB, T)
    _put(H, 0, 1, T, 1.0)
    _mm(PL, E2, T, -1.0)
    _put(H, 0, 2, T, 1.0)
    _mm(PL, E1, T)
    _put(H, 0, 3, T, 1.0)
    # row b (2): g_b = [e2]× q
    _mm(E2, PL, T)
    _put(H, 2, 0, T, 1.0)
    _mm(E2, QA, T)
    _mm(E2, PL, T, -1.0, True)
    _put(H, 2, 1, T, 1.0)
    _put(H, 2, 1, Xq, 1.0)
    _mm(E2, QB, T)
    _put(H, 2, 2, T, 1.0)
    _mm(E2, QC, T)
    _put(H, 2, 3, T, 1.0)
    _put(H, 2, 3, Xq, -1.0)
    # row c (3): g_c = −[e1]× q
    _mm(E1, PL, T, -1.0)
    _put(H, 3, 0, T, 1.0)
    _mm(E1, QA, T, -1.0)
    _mm(E1, PL, T, 1.0, True)
    _put(H, 3, 1, T, 1.0)
    _put(H, 3, 1, Xq, -1.0)
    _mm(E1, QB, T, -1.0)
    _put(H, 3, 2, T, 1.0)
    _put(H, 3, 2, Xq, 1.0)
    _mm(E1, QC, T, -1.0)
    _put(H, 3, 3, T, 1.0)
    # row a (1) closes each column
    for j in range(12):
        for r in range(3):
            H[3 + r, j] = -(H[r, j] + H[6 + r, j] + H[9 + r, j])
    return dist


@njit(cache=True, inline="always")
def _put(H, bi, bj, T, sign):
    for r in range(3):
        for k in range(3):
            H[3 * bi + r, 3 * bj + k] += sign * T[r, k]


def _candidate_couplings(pts: np.ndarray, k: np.ndarray, cand_tris: np.ndarray) -> np.ndarray:
    """Node pairs of every (slave point pts[k[q]], triangle cand_tris[q]) candidate: the
    point's first node and the triangle's three among themselves, and an edge point's
    second node with the other four."""
    edge = pts[k, 0] != pts[k, 1]
    elems = np.column_stack([pts[k, 0], cand_tris])  # (q, 4)
    i, j = np.triu_indices(4, 1)
    pairs = [np.column_stack([elems[:, i].ravel(), elems[:, j].ravel()])]
    if edge.any():
        e = np.column_stack([pts[k[edge], 1], elems[edge]])  # (q', 5)
        pairs.append(np.column_stack([np.repeat(e[:, 0], 4), e[:, 1:].ravel()]))
    return np.concatenate(pairs)


@njit(cache=True)
def _closest_point(p, feature, tpar):
    """(closest point p* of the triangle p[1:4] for the feature, its nodes i, j in p and the
    edge parameter τ: p* = (1 − τ) p[i] + τ p[j]; a vertex has i = j, τ = 0)."""
    if feature >= VERT0:
        i = 1 + feature - VERT0
        return p[i].copy(), i, i, 0.0
    if feature == EDGE01:
        i, j = 1, 2
    elif feature == EDGE12:
        i, j = 2, 3
    else:
        i, j = 3, 1
    return (1.0 - tpar) * p[i] + tpar * p[j], i, j, tpar


@njit(cache=True)
def smooth_energy_grad(x, pts, wts, areas, tris, act_node, act_tri, act_feat, act_nrm, act_t, kappa, r, want_grad):
    """κ_p/2 Σ A d² over an active set of penetrating points (:func:`find_active` at x)
    and, with ``want_grad``, its gradient into r: a face's d is the plane distance
    n̂·(x − t0) (its gradient as in :func:`_face_distance_grad`), an edge's or vertex's the
    distance to the closest point p*, whose gradient is κ A (x − p*) on the slave point
    and −κ A (1 − τ)(x − p*), −κ A τ (x − p*) on the edge's ends (τ is optimal, so its own
    variation does not enter)."""
    p = np.empty((4, 3))
    g = np.empty((4, 3))
    e = 0.0
    for m in range(len(act_node)):
        s = act_node[m]
        a0, a1 = pts[s, 0], pts[s, 1]
        w0, w1 = wts[s, 0], wts[s, 1]
        t = act_tri[m]
        _entry_points(x, pts, wts, tris, s, t, p)
        A = areas[s]
        f = act_feat[m]
        if f == FACE:
            dist = _face_distance_grad(p, g)
            e += 0.5 * kappa * A * dist * dist
            c = kappa * A * dist
            if want_grad:
                r[a0] += (c * w0) * g[0]
                if w1 != 0.0:
                    r[a1] += (c * w1) * g[0]
                for k in range(3):
                    r[tris[t, k]] += c * g[1 + k]
            continue
        ps, i, j, tau = _closest_point(p, f, act_t[m])
        d = p[0] - ps
        e += 0.5 * kappa * A * (d @ d)
        if want_grad:
            c = kappa * A * d
            r[a0] += w0 * c
            if w1 != 0.0:
                r[a1] += w1 * c
            if i == j:
                r[tris[t, i - 1]] -= c
            else:
                r[tris[t, i - 1]] -= (1.0 - tau) * c
                r[tris[t, j - 1]] -= tau * c
    return e


@njit(cache=True)
def _edge_hessian(d, e, tau, h, psd):
    """Hessian (9 × 9 over (x, p_i, p_j)) of ½ min_τ |x − p_i − τ (p_j − p_i)|² at the
    optimal τ (interior of the edge), with r = x − p* = d and e = p_j − p_i: with
    J = [I, −(1 − τ) I, −τ I] and v = (−e, (1 − τ) e + r, τ e − r) (∂²φ/∂τ∂y),
    H = JᵀJ − v vᵀ / |e|² (the optimal τ eliminated). ``psd``: Jᵀ (I − ê êᵀ) J, the part
    without the terms in r (positive semi-definite)."""
    c = np.array([1.0, -(1.0 - tau), -tau])
    ee = e @ e
    v = np.empty(9)
    for k in range(3):
        v[k] = -e[k]
        v[3 + k] = (1.0 - tau) * e[k] + (0.0 if psd else d[k])
        v[6 + k] = tau * e[k] - (0.0 if psd else d[k])
    for bi in range(3):
        for bj in range(3):
            cij = c[bi] * c[bj]
            for k in range(3):
                for q in range(3):
                    h[3 * bi + k, 3 * bj + q] = (cij if k == q else 0.0) - v[3 * bi + k] * v[3 * bj + q] / ee


@njit(cache=True)
def smooth_tangents(x, pts, wts, areas, tris, act_node, act_tri, act_feat, act_nrm, act_t, kappa, vals, pvals, bmap,
                    remap, want_exact, want_psd):
    """The Hessian of :func:`smooth_energy_grad`'s energy into ``vals`` (``want_exact``)
    and its positive semi-definite part into ``pvals`` (``want_psd``), each entry's
    (12 × 12) block over (slave point, t0, t1, t2) expanded onto the element (a0, a1, t0,
    t1, t2) with the slave point's weights (bmap: (m, 25) block positions). A face: κ A (∇Δ∇Δᵀ +
    Δ ∇²Δ) exactly, κ A ∇Δ∇Δᵀ as its part; an edge: :func:`_edge_hessian`; a vertex:
    κ A [I −I; −I I] (exact and semi-definite)."""
    pr = np.empty((4, 3))
    gr = np.empty((4, 3))
    h = np.empty((12, 12))
    hp = np.empty((12, 12))
    hf = np.empty((12, 12))
    h9 = np.empty((9, 9))
    work = np.empty((14, 3, 3))
    we = np.empty(5)
    blk = np.array([0, 0, 1, 2, 3])
    loc = np.empty(3, dtype=np.int64)
    for m in range(len(act_node)):
        s = act_node[m]
        we[0], we[1] = wts[s, 0], wts[s, 1]
        we[2] = we[3] = we[4] = 1.0
        _entry_points(x, pts, wts, tris, s, act_tri[m], pr)
        kA = kappa * areas[s]
        f = act_feat[m]
        for row in range(12):
            for col in range(12):
                h[row, col] = 0.0
                hp[row, col] = 0.0
        if f == FACE:
            dist = _face_distance_grad(pr, gr)
            if want_exact:
                face_distance_hessian(pr, hf, work)
            c1, c2 = kA, kA * dist  # κ A (∇Δ∇Δᵀ + Δ ∇²Δ)
            for row in range(12):
                for col in range(12):
                    gg = c1 * gr[row // 3, row % 3] * gr[col // 3, col % 3]
                    hp[row, col] = gg
                    if want_exact:
                        h[row, col] = gg + c2 * hf[row, col]
        else:
            ps, i, j, tau = _closest_point(pr, f, act_t[m])
            d = pr[0] - ps
            if i == j:  # a vertex: ½|x − p_v|²
                for k in range(3):
                    h[k, k] = h[3 * i + k, 3 * i + k] = kA
                    h[k, 3 * i + k] = h[3 * i + k, k] = -kA
                for row in range(12):
                    for col in range(12):
                        hp[row, col] = h[row, col]
            else:
                loc[0], loc[1], loc[2] = 0, i, j
                ev = pr[j] - pr[i]
                for pass_ in range(2):
                    psd = pass_ == 1
                    if (not psd and not want_exact) or (psd and not want_psd):
                        continue
                    _edge_hessian(d, ev, tau, h9, psd)
                    out = hp if psd else h
                    for bi in range(3):
                        for bj in range(3):
                            for k in range(3):
                                for q in range(3):
                                    out[3 * loc[bi] + k, 3 * loc[bj] + q] = kA * h9[3 * bi + k, 3 * bj + q]
        if want_exact:
            _scatter_weighted(vals, bmap, remap, m, we, blk, h)
        if want_psd:
            _scatter_weighted(pvals, bmap, remap, m, we, blk, hp)


class SmoothContact(Term):
    """The cell-cell contact term (the module's penalty): slave points
    (``pts`` (n, 2) node pairs with ``wts`` (n, 2), tributary ``areas``) against master
    triangles ``tris`` (every master surface once, closed and outward), with each point's
    candidate triangles (CSR ``cand_ptr``, ``cand_tri``) and the surfaces' connectivity
    (``topology`` = (edges, edge id of each triangle's edges, vertices, triangles in
    vertex ids), as :func:`edge_topology` gives for them all). At every new position one
    compiled search finds each point's closest feature (:func:`find_active`, with the
    pseudo-normals of every master surface); its penetrating points carry κ_p/2 A d²
    (:func:`smooth_energy_grad`, :func:`smooth_tangents`). ``slave_cell``: the cell of
    each point (any numbering; for measurements per cell)."""

    name = "contact"
    dynamic = True

    def __init__(self, pts, wts, areas, cand_ptr, cand_tri, tris, topology, penalty: float, slave_cell=None):
        if penalty <= 0:
            raise ValueError("contact penalty must be > 0")
        self.pts = np.ascontiguousarray(pts, dtype=np.int64).reshape(-1, 2)
        self.wts = np.ascontiguousarray(wts, dtype=float).reshape(-1, 2)
        self.areas = np.ascontiguousarray(areas, dtype=float)
        self.cand_ptr = np.ascontiguousarray(cand_ptr, dtype=np.int64)
        self.cand_tri = np.ascontiguousarray(cand_tri, dtype=np.int64)
        self.tris = np.ascontiguousarray(tris, dtype=np.int64).reshape(-1, 3)
        self.n_edges, edge_of, verts, local = topology
        self.n_edges = int(self.n_edges)
        self.edge_of = np.ascontiguousarray(edge_of, dtype=np.int64).reshape(-1, 3)
        self.local = np.ascontiguousarray(local, dtype=np.int64).reshape(-1, 3)
        self.n_verts = len(verts)
        self.kappa = float(penalty)
        self.slave_cell = None if slave_cell is None else np.asarray(slave_cell)
        self._dep = np.unique(np.concatenate([self.pts.ravel(), self.tris.ravel()]))
        self._found = (None, None)

    def elements(self):
        """Every candidate (slave point, triangle) as the element (a0, a1, t0, t1, t2)."""
        k = np.repeat(np.arange(len(self.pts)), np.diff(self.cand_ptr))
        return np.column_stack([self.pts[k], self.tris[self.cand_tri]])

    def active_elements(self, x):
        """The penetrating points' elements (a0, a1, t0, t1, t2) with their closest
        triangles at x, in the order of :meth:`active`."""
        act = self.active(x)
        return np.column_stack([self.pts[act[0]], self.tris[act[1]]])

    def active(self, x):
        """The penetrating points at x with their closest features (cached for the last
        positions searched): (point, triangle, feature, pseudo-normal, edge parameter)."""
        xd = x[self._dep]
        last_x, last = self._found
        if last_x is not None and np.array_equal(last_x, xd):
            return last
        fn, en, vn = _pseudo_normals(x, self.tris, self.edge_of, self.local, self.n_edges, self.n_verts)
        # the points that cannot have reached a surface since the last search are not
        # searched (find_active_bounded: the same answer)
        if last_x is None:
            self._lower = np.full(len(self.pts), -np.inf)
        moved = np.zeros(len(x))
        if last_x is not None:
            u = xd - last_x
            moved[self._dep] = np.sqrt(np.einsum("ij,ij->i", u, u))
        found = find_active_bounded(x, self.pts, self.wts, self.cand_ptr, self.cand_tri, self.tris, self.local,
                                    fn, en, vn, self.edge_of, self._lower, moved)
        self._found = (xd, found)
        return found

    def energy(self, x):
        if not len(self.pts):
            return 0.0
        return smooth_energy_grad(x, self.pts, self.wts, self.areas, self.tris, *self.active(x), self.kappa,
                                  np.empty((0, 3)), False)

    def add_residual(self, x, r):
        if len(self.pts):
            smooth_energy_grad(x, self.pts, self.wts, self.areas, self.tris, *self.active(x), self.kappa, r, True)
        return True

    def _tangents(self, x, vals, pvals, maps: Maps, exact, psd):
        if not len(self.pts):
            return
        act = self.active(x)
        if not len(act[0]):
            return
        smooth_tangents(x, self.pts, self.wts, self.areas, self.tris, *act, self.kappa, vals, pvals, maps.bmap,
                        maps.remap, exact, psd)

    def add_tangent(self, x, vals, maps: Maps):
        self._tangents(x, vals, vals, maps, True, False)

    def add_tangent_psd(self, x, vals, maps: Maps):
        self._tangents(x, vals, vals, maps, False, True)

    def add_tangents(self, x, vals, pvals, maps: Maps):
        self._tangents(x, vals, pvals, maps, True, True)

    def penetration(self, x) -> np.ndarray:
        """Penetration d of every slave point (µm; 0 where not in contact)."""
        an, at, af, nr, tp = self.active(x)
        out = np.zeros(len(self.pts))
        p = np.empty((4, 3))
        g = np.empty((4, 3))
        for m in range(len(an)):
            s = an[m]
            p[0] = self.wts[s, 0] * x[self.pts[s, 0]] + self.wts[s, 1] * x[self.pts[s, 1]]
            p[1:] = x[self.tris[at[m]]]
            if af[m] == FACE:
                out[s] = -_face_distance_grad(p, g)
            else:
                ps = _closest_point(p, af[m], tp[m])[0]
                out[s] = np.linalg.norm(p[0] - ps)
        return out

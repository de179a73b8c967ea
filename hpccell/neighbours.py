"""Neighbour search between cells (no PETSc, no MPI): which cells, nodes and triangles
may interact.

Broad phase: every cell's bounding sphere (centre = mean of its surface nodes, radius =
farthest surface node) inflated by the interaction range plus a skin; two cells are a
candidate pair when their inflated spheres overlap (a k-d tree over the centres keeps the
cost per cell flat as the cluster grows). The list is a Verlet list: it stays valid until
some node has moved more than half the skin since it was built, and only then is rebuilt.

Narrow phase, per candidate pair: node-triangle candidates (a surface node of one cell
within range + skin of a triangle's centre of the other, inflated by the triangle's
circumradius) for contact, and triangle-triangle candidates (centres closer than range +
skin) for adhesion.

Shape convention: positions (n, 3) float64 in µm; ``node_ptr``/``tri_ptr`` (n_cells + 1)
offsets of each cell's nodes and surface triangles; ``tris`` (k, 3) store-local node ids.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.spatial import cKDTree


@dataclass
class BoundingSpheres:
    centres: np.ndarray  # (n_cells, 3)
    radii: np.ndarray  # (n_cells,)


def bounding_spheres(x: np.ndarray, tris: np.ndarray, tri_ptr: np.ndarray) -> BoundingSpheres:
    """Centre (mean of surface nodes) and radius (farthest surface node) of every cell."""
    n_cells = len(tri_ptr) - 1
    cell_of_tri = np.repeat(np.arange(n_cells), np.diff(tri_ptr))
    nodes = tris.ravel()
    cell_of_node = np.repeat(cell_of_tri, 3)
    # unique surface nodes per cell (a node belongs to one cell)
    uniq, first = np.unique(nodes, return_index=True)
    owner = cell_of_node[first]
    counts = np.bincount(owner, minlength=n_cells)
    centres = np.zeros((n_cells, 3))
    for k in range(3):
        centres[:, k] = np.bincount(owner, weights=x[uniq, k], minlength=n_cells)
    centres /= np.maximum(counts, 1)[:, None]
    d = np.linalg.norm(x[uniq] - centres[owner], axis=1)
    radii = np.zeros(n_cells)
    np.maximum.at(radii, owner, d)
    return BoundingSpheres(centres, radii)


def candidate_pairs(spheres: BoundingSpheres, reach: float) -> np.ndarray:
    """(k, 2) cell index pairs (i < j) whose spheres, each inflated by ``reach``/2, overlap:
    |c_i − c_j| < r_i + r_j + reach. Sorted lexicographically (deterministic)."""
    n = len(spheres.radii)
    if n < 2:
        return np.empty((0, 2), dtype=np.int64)
    tree = cKDTree(spheres.centres)
    rmax = float(spheres.radii.max())
    pairs = tree.query_pairs(2.0 * rmax + reach, output_type="ndarray")
    if len(pairs) == 0:
        return np.empty((0, 2), dtype=np.int64)
    i, j = pairs[:, 0], pairs[:, 1]
    d = np.linalg.norm(spheres.centres[i] - spheres.centres[j], axis=1)
    keep = d < spheres.radii[i] + spheres.radii[j] + reach
    pairs = np.sort(pairs[keep], axis=1).astype(np.int64)
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    return pairs[order]


def triangle_spheres(x: np.ndarray, tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each triangle's centre (the mean of its corners) and circumradius about it (the
    farthest corner): the spheres the point-triangle candidate searches screen by."""
    p = x[tris]
    c = p.mean(axis=1)
    return c, np.linalg.norm(p - c[:, None, :], axis=2).max(axis=1)


def node_triangle_candidates(x, nodes_a: np.ndarray, tris_b: np.ndarray, reach: float) -> tuple[np.ndarray, np.ndarray]:
    """(node, triangle) index pairs: nodes of cell A within ``reach`` of a triangle of
    cell B (triangle centre distance minus its circumradius). Returns arrays of indices
    into ``nodes_a`` and ``tris_b``."""
    if len(nodes_a) == 0 or len(tris_b) == 0:
        return np.empty(0, np.int64), np.empty(0, np.int64)
    c, circ = triangle_spheres(x, tris_b)
    tree = cKDTree(c)
    hits = tree.query_ball_point(x[nodes_a], reach + float(circ.max()))
    ni = np.repeat(np.arange(len(nodes_a)), [len(h) for h in hits])
    ti = np.concatenate([np.asarray(h, dtype=np.int64) for h in hits]) if len(ni) else np.empty(0, np.int64)
    if len(ni):
        d = np.linalg.norm(x[nodes_a[ni]] - c[ti], axis=1)
        keep = d <= reach + circ[ti]
        ni, ti = ni[keep], ti[keep]
    return ni.astype(np.int64), ti.astype(np.int64)


def triangle_pair_candidates(x, tris_a: np.ndarray, tris_b: np.ndarray, reach: float) -> np.ndarray:
    """(k, 2) pairs (triangle of A, triangle of B) with centres closer than ``reach``."""
    if len(tris_a) == 0 or len(tris_b) == 0:
        return np.empty((0, 2), dtype=np.int64)
    ca = x[tris_a].mean(axis=1)
    cb = x[tris_b].mean(axis=1)
    ta, tb = cKDTree(ca), cKDTree(cb)
    sm = ta.sparse_distance_matrix(tb, reach, output_type="ndarray")
    out = np.column_stack([sm["i"], sm["j"]]).astype(np.int64)
    return out[np.lexsort((out[:, 1], out[:, 0]))]


def cluster_triangle_pair_candidates(x: np.ndarray, tris: np.ndarray, tri_ptr: np.ndarray, pairs: np.ndarray,
                                     reach: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`triangle_pair_candidates` for every cell pair (a, b) of ``pairs`` (cell
    indices into ``tri_ptr``) in one pass: one k-d tree over all triangle centres.
    Returns the global triangle ids (of a, of b), cell pair after cell pair in the order
    of ``pairs``, each pair's sorted by (triangle of a, triangle of b): the same list as
    concatenating the per-pair calls, without a Python call and two trees per pair."""
    empty = np.empty(0, np.int64)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if len(pairs) == 0 or len(tris) == 0:
        return empty, empty
    n_cells = len(tri_ptr) - 1
    cell_of_tri = np.repeat(np.arange(n_cells), np.diff(tri_ptr))
    c = x[tris].mean(axis=1)
    near = cKDTree(c).query_pairs(reach, output_type="ndarray")
    if len(near) == 0:
        return empty, empty
    p, q = near[:, 0].astype(np.int64), near[:, 1].astype(np.int64)
    cp, cq = cell_of_tri[p], cell_of_tri[q]
    lo, hi = np.minimum(cp, cq), np.maximum(cp, cq)
    want = np.minimum(pairs[:, 0], pairs[:, 1]) * n_cells + np.maximum(pairs[:, 0], pairs[:, 1])
    order = np.argsort(want, kind="stable")
    wanted = want[order]
    key = lo * n_cells + hi
    k = np.searchsorted(wanted, key)
    hit = (cp != cq) & (k < len(wanted))
    hit[hit] = wanted[k[hit]] == key[hit]
    p, q, cp, k = p[hit], q[hit], cp[hit], order[k[hit]]
    swap = cp != pairs[k, 0]  # orient each pair as (triangle of a, triangle of b)
    ta, tb = np.where(swap, q, p), np.where(swap, p, q)
    s = np.lexsort((tb, ta, k))
    return ta[s], tb[s]


class VerletList:
    """Candidate cell pairs that stay valid until a node has moved more than skin/2.

    ``interaction_range`` (µm): the largest distance at which two surfaces interact
    (contact: 0 plus a tolerance; adhesion: δ₀). ``skin`` (µm) > 0.
    """

    def __init__(self, interaction_range: float, skin: float):
        if skin <= 0:
            raise ValueError(f"skin must be > 0 µm, got {skin}")
        if interaction_range < 0:
            raise ValueError(f"interaction range must be >= 0 µm, got {interaction_range}")
        self.range = float(interaction_range)
        self.skin = float(skin)
        self.pairs = np.empty((0, 2), dtype=np.int64)
        self.x_built: np.ndarray | None = None
        self.builds = 0
        self.checks = 0

    def needs_rebuild(self, x: np.ndarray) -> bool:
        if self.x_built is None or self.x_built.shape != x.shape:
            return True
        moved = np.einsum("ij,ij->i", x - self.x_built, x - self.x_built)
        return bool(moved.size and moved.max() > (0.5 * self.skin) ** 2)

    def update(self, x: np.ndarray, tris: np.ndarray, tri_ptr: np.ndarray, force: bool = False) -> bool:
        """Rebuild the pair list if needed (or forced); returns whether it was rebuilt."""
        self.checks += 1
        if not force and not self.needs_rebuild(x):
            return False
        self.pairs = candidate_pairs(bounding_spheres(x, tris, tri_ptr), self.range + self.skin)
        self.x_built = x.copy()
        self.builds += 1
        return True


def cluster_node_triangle_candidates(x: np.ndarray, tris: np.ndarray, tri_ptr: np.ndarray,
                                     reach: float) -> tuple[np.ndarray, np.ndarray]:
    """All (surface node, triangle) candidates between *different* cells, in one pass.

    One k-d tree over every triangle centre, queried by every surface node within
    ``reach`` + the largest circumradius, then filtered exactly; cost per cell is flat in
    the cluster size. Returns (node ids, triangle ids), sorted by node then triangle.
    """
    n_cells = len(tri_ptr) - 1
    if n_cells < 2 or len(tris) == 0:
        return np.empty(0, np.int64), np.empty(0, np.int64)
    cell_of_tri = np.repeat(np.arange(n_cells), np.diff(tri_ptr))
    nodes, first = np.unique(tris.ravel(), return_index=True)
    ni, ti = cluster_point_triangle_candidates(x[nodes], np.repeat(cell_of_tri, 3)[first], x, tris, tri_ptr, reach)
    return nodes[ni], ti


def cluster_point_triangle_candidates(points: np.ndarray, cell_of_point: np.ndarray, x: np.ndarray,
                                      tris: np.ndarray, tri_ptr: np.ndarray,
                                      reach: float) -> tuple[np.ndarray, np.ndarray]:
    """(point index, triangle id) candidates for query points (surface nodes, edge
    midpoints) of cells ``cell_of_point`` against the triangles of *other* cells within
    ``reach``; sorted by point then triangle."""
    n_cells = len(tri_ptr) - 1
    if n_cells < 2 or len(tris) == 0 or len(points) == 0:
        return np.empty(0, np.int64), np.empty(0, np.int64)
    cell_of_tri = np.repeat(np.arange(n_cells), np.diff(tri_ptr))
    c, circ = triangle_spheres(x, tris)
    pairs = cKDTree(points).sparse_distance_matrix(cKDTree(c), reach + float(circ.max()), output_type="ndarray")
    ni = pairs["i"].astype(np.int64)
    ti = pairs["j"].astype(np.int64)
    keep = (cell_of_point[ni] != cell_of_tri[ti]) & (pairs["v"] <= reach + circ[ti])
    ni, ti = ni[keep], ti[keep]
    order = np.lexsort((ti, ni))
    return ni[order], ti[order]


def pair_point_triangle_candidates(points: np.ndarray, cell_of_point: np.ndarray, x: np.ndarray,
                                   tris: np.ndarray, tri_ptr: np.ndarray, pairs: np.ndarray,
                                   reach: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`cluster_point_triangle_candidates` kept to the cell pairs ``pairs`` (cell
    indices into ``tri_ptr``, either order), both directions of each: (point index,
    triangle id) with the point within ``reach`` of the triangle (centre distance less
    its circumradius), sorted by point then triangle. The points must be grouped by cell
    (``cell_of_point`` non-decreasing). Per pair, only the points near the other cell's
    bounding sphere meet only the triangles near theirs (one compiled pass): the list
    of the k-d tree over every point and triangle, at a fraction of its cost when each
    cell touches a few."""
    empty = np.empty(0, np.int64)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    n_cells = len(tri_ptr) - 1
    if len(pairs) == 0 or len(tris) == 0 or len(points) == 0:
        return empty, empty
    lo, hi = np.minimum(pairs[:, 0], pairs[:, 1]), np.maximum(pairs[:, 0], pairs[:, 1])
    key = np.unique(lo * n_cells + hi)  # each pair once
    pairs = np.column_stack([key // n_cells, key % n_cells])
    cell_of_point = np.asarray(cell_of_point, dtype=np.int64)
    if np.any(np.diff(cell_of_point) < 0):
        raise ValueError("pair_point_triangle_candidates: the points must be grouped by cell")
    pt_ptr = np.searchsorted(cell_of_point, np.arange(n_cells + 1)).astype(np.int64)
    c, circ = triangle_spheres(x, tris)
    points = np.ascontiguousarray(points, dtype=float)
    tri_ptr = np.asarray(tri_ptr, dtype=np.int64)
    bounds = _cell_bounds(points, pt_ptr, c, circ, tri_ptr)
    n = _pair_candidates(points, pt_ptr, c, circ, tri_ptr, *bounds, pairs, float(reach), np.empty(0, np.int64),
                         np.empty(0, np.int64))
    ni, ti = np.empty(n, np.int64), np.empty(n, np.int64)
    _pair_candidates(points, pt_ptr, c, circ, tri_ptr, *bounds, pairs, float(reach), ni, ti)
    order = np.lexsort((ti, ni))
    return ni[order], ti[order]


@njit(cache=True)
def _cell_bounds(points, pt_ptr, c, circ, tri_ptr):
    """Each cell's centre C (the mean of its triangles' centres), the farthest of its
    points from it (rp) and the farthest reach of its triangles, |c_t − C| + circ_t (rt)."""
    n_cells = len(tri_ptr) - 1
    centre = np.zeros((n_cells, 3))
    rp = np.zeros(n_cells)
    rt = np.zeros(n_cells)
    for a in range(n_cells):
        t0, t1 = tri_ptr[a], tri_ptr[a + 1]
        if t1 > t0:
            for t in range(t0, t1):
                for i in range(3):
                    centre[a, i] += c[t, i]
            for i in range(3):
                centre[a, i] /= t1 - t0
        for t in range(t0, t1):
            d = np.sqrt((c[t, 0] - centre[a, 0]) ** 2 + (c[t, 1] - centre[a, 1]) ** 2 + (c[t, 2] - centre[a, 2]) ** 2)
            rt[a] = max(rt[a], d + circ[t])
        for k in range(pt_ptr[a], pt_ptr[a + 1]):
            d = np.sqrt((points[k, 0] - centre[a, 0]) ** 2 + (points[k, 1] - centre[a, 1]) ** 2
                        + (points[k, 2] - centre[a, 2]) ** 2)
            rp[a] = max(rp[a], d)
    return centre, rp, rt


@njit(cache=True)
def _pair_candidates(points, pt_ptr, c, circ, tri_ptr, centre, rp, rt, pairs, reach, out_p, out_t):
    """Count (out_p empty) or write the candidates of pair_point_triangle_candidates
    (:func:`_cell_bounds` gives centre, rp, rt): a point p of a can reach a triangle t of
    b only if |p − C_b| ≤ reach + rt_b, and t only if |c_t − C_a| ≤ reach + circ_t + rp_a
    (the triangle inequality; a relative 1e-9 more against round-off), then exactly
    |p − c_t| ≤ reach + circ_t."""
    write = len(out_p) > 0
    m = 0
    near_t = np.empty(tri_ptr[-1], dtype=np.int64)
    for q in range(len(pairs)):
        for side in range(2):
            a = pairs[q, side]
            b = pairs[q, 1 - side]
            if a == b:
                continue
            # the triangles of b near a
            nt = 0
            for t in range(tri_ptr[b], tri_ptr[b + 1]):
                d = np.sqrt((c[t, 0] - centre[a, 0]) ** 2 + (c[t, 1] - centre[a, 1]) ** 2
                            + (c[t, 2] - centre[a, 2]) ** 2)
                if d <= (reach + circ[t] + rp[a]) * (1.0 + 1e-9):
                    near_t[nt] = t
                    nt += 1
            if nt == 0:
                continue
            lim = (reach + rt[b]) * (1.0 + 1e-9)
            for k in range(pt_ptr[a], pt_ptr[a + 1]):
                px, py, pz = points[k, 0], points[k, 1], points[k, 2]
                if (px - centre[b, 0]) ** 2 + (py - centre[b, 1]) ** 2 + (pz - centre[b, 2]) ** 2 > lim * lim:
                    continue
                for j in range(nt):
                    t = near_t[j]
                    d = np.sqrt((px - c[t, 0]) ** 2 + (py - c[t, 1]) ** 2 + (pz - c[t, 2]) ** 2)
                    if d <= reach + circ[t]:
                        if write:
                            out_p[m] = k
                            out_t[m] = t
                        m += 1
    return m

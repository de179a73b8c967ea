"""The cell-cell interaction terms of a cluster over its own and halo cells
(:class:`hpccell.halo.ExtendedCells`): penalty contact (one term over every candidate)
and adhesion, built from the candidates within the neighbour-list skin of the cell pairs
this rank computes."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hpccell.halo import ExtendedCells
from hpccell.neighbours import cluster_triangle_pair_candidates, pair_point_triangle_candidates
from hpccell.physics.adhesion import Adhesion
from hpccell.physics.contact import SmoothContact, edge_topology, unique_pairs


@dataclass
class Interactions:
    """The terms of one list build: ``contact_term`` (None without contact candidates)
    and ``adhesions``."""
    contact_term: object = None
    adhesions: list = field(default_factory=list)


def build_interactions(scene, ext: ExtendedCells, xe: np.ndarray, mine: np.ndarray, kappa_p: float,
                       topology: dict) -> Interactions:
    """The terms of the cell pairs ``mine`` (global id pairs this rank computes) at the
    extended positions ``xe``. ``topology``: the cache of each cell's surface
    connectivity (a cell's never changes), filled as needed."""
    out = Interactions()
    if len(mine) == 0:
        return out
    skin = scene.contact.skin
    n_cells = len(ext.ids)
    pos = {int(i): k for k, i in enumerate(ext.ids)}
    # the pairs this rank computes, as lower * n + upper over extended cell indices
    wanted = np.array([min(pos[int(i)], pos[int(j)]) * n_cells + max(pos[int(i)], pos[int(j)]) for i, j in mine],
                      dtype=np.int64)
    # slave-point/triangle candidates of the pairs this rank computes, over own + halo
    # cells in one pass (both directions of a pair: slave points of a against the
    # surface of b, and of b against a)
    sp = slave_points(ext)
    px = sp["w0"][:, None] * xe[sp["i0"]] + sp["w1"][:, None] * xe[sp["i1"]]
    cand_pts, cand_tris = pair_point_triangle_candidates(px, sp["cell"], xe, ext.tris, ext.tri_ptr,
                                                         np.column_stack([wanted // n_cells, wanted % n_cells]), skin)
    cell_n = sp["cell"][cand_pts]
    cell_t = np.searchsorted(ext.tri_ptr, cand_tris, side="right") - 1
    # order by (global id of a, global id of b): the same term order on any rank count
    key = ext.ids[cell_n] * (int(ext.ids.max()) + 1) + ext.ids[cell_t]
    order = np.lexsort((cand_tris, cand_pts, key))
    key, cand_pts, cand_tris, cell_n = key[order], cand_pts[order], cand_tris[order], cell_n[order]
    out.contact_term = smooth_contact(ext, sp, key, cand_pts, cand_tris, cell_n, kappa_p, topology)
    if scene.adhesion.kappa > 0:
        # one term over every candidate triangle pair, cell pair after cell pair in
        # the order of ``mine`` (the same values, added in the same order, as one
        # term per cell pair, without a Python call per pair)
        cells = np.array([[pos[int(i)], pos[int(j)]] for i, j in mine], dtype=np.int64)
        a = scene.adhesion
        ta, tb = cluster_triangle_pair_candidates(xe, ext.tris, ext.tri_ptr, cells, a.delta0 + skin)
        if len(ta):
            out.adhesions.append(Adhesion(ext.tris[ta], ext.tris[tb], a.kappa, a.delta0, a.smoothing))
    return out


def smooth_contact(ext: ExtendedCells, sp: dict, key, cand_pts, cand_tris, cell_n, kappa_p: float,
                   topology: dict):
    """The contact term of every candidate at once (ordered by directed pair in global
    ids, then slave point, then triangle: the same order on any rank count): the slave
    points, their candidates as triangles of ``ext.tris`` (every own and ghost surface,
    with its cached connectivity). None without candidates."""
    if not len(key):
        return None
    new = np.r_[True, (key[1:] != key[:-1]) | (cand_pts[1:] != cand_pts[:-1])]
    first = np.flatnonzero(new)
    P = cand_pts[first]
    cand_ptr = np.r_[first, len(key)].astype(np.int64)
    edge_of, local = [], []
    n_edges = n_verts = 0
    for c in range(len(ext.ids)):
        cid = int(ext.ids[c])
        if cid not in topology:  # a cell's surface connectivity never changes
            topology[cid] = edge_topology(ext.tris[ext.tri_ptr[c]:ext.tri_ptr[c + 1]])
        ne, eo, verts, lo = topology[cid]
        edge_of.append(eo + n_edges)
        local.append(lo + n_verts)
        n_edges += ne
        n_verts += len(verts)
    topo = (n_edges, np.concatenate(edge_of), np.arange(n_verts), np.concatenate(local))
    return SmoothContact(np.column_stack([sp["i0"][P], sp["i1"][P]]), np.column_stack([sp["w0"][P], sp["w1"][P]]),
                         sp["area"][P], cand_ptr, cand_tris, ext.tris, topo, kappa_p, slave_cell=cell_n[first])


def slave_points(ext: ExtendedCells) -> dict:
    """The contact slave points of every own and halo cell, in extended numbering: the
    surface nodes with a quarter of their tributary areas and every edge midpoint with
    (3/4)(A_i/deg_i + A_j/deg_j) (once-refined nodal quadrature; the areas add up to the
    surface's; a coarse edge passing through the other cell's face with both end nodes
    outside is felt). Arrays i0, i1, w0, w1 (a node is (i, i) with weights (1, 0)),
    area, cell; per cell its nodes, then its edge midpoints."""
    nodes = np.unique(ext.tris.ravel())
    cell = np.searchsorted(ext.node_ptr, nodes, side="right") - 1
    e = np.sort(ext.tris[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    edges = unique_pairs(e)  # sorted by first node: grouped by cell
    deg = np.bincount(edges.ravel(), minlength=ext.n_nodes)
    ecell = np.searchsorted(ext.node_ptr, edges[:, 0], side="right") - 1
    a = ext.areas
    e_area = 0.75 * (a[edges[:, 0]] / deg[edges[:, 0]] + a[edges[:, 1]] / deg[edges[:, 1]])
    # per cell: its nodes, then its edge midpoints
    cells = np.concatenate([cell, ecell])
    kind = np.concatenate([np.zeros(len(nodes), np.int64), np.ones(len(edges), np.int64)])
    order = np.lexsort((np.arange(len(cells)), kind, cells))
    return dict(i0=np.concatenate([nodes, edges[:, 0]])[order], i1=np.concatenate([nodes, edges[:, 1]])[order],
                w0=np.concatenate([np.ones(len(nodes)), np.full(len(edges), 0.5)])[order],
                w1=np.concatenate([np.zeros(len(nodes)), np.full(len(edges), 0.5)])[order],
                area=np.concatenate([0.25 * a[nodes], e_area])[order], cell=cells[order])

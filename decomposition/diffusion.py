"""Diffusive rebalancing: move boundary cells along the part graph (few moves, cut kept)."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import spsolve

from decomposition.graph import CellGraph, _n_parts, check_parts, part_weights


def _flows(graph: CellGraph, parts: np.ndarray, n_parts: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Hu-Blake diffusion on the part graph: (i, j, f) with f > 0 the weight to move from
    part i to part j so that every part reaches the mean (min-2-norm flow). None when the
    part graph is disconnected (an empty part, separate clusters): diffusion cannot
    balance it."""
    u, v = graph.rows(), graph.adjncy
    pu, pv = parts[u], parts[v]
    cross = pu != pv
    q = np.unique(pu[cross] * n_parts + pv[cross])
    qi, qj = q // n_parts, q % n_parts
    adj = sp.csr_matrix((np.ones(len(q)), (qi, qj)), shape=(n_parts, n_parts))
    if connected_components(adj, directed=False)[0] != 1:
        return None
    w = part_weights(graph, parts, n_parts).astype(float)
    lap = (sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj).tocsc()
    x = np.zeros(n_parts)
    x[1:] = spsolve(lap[1:, 1:], (w - w.mean())[1:])  # potential, pinned at part 0
    f = x[qi] - x[qj]
    out = f > 0
    return qi[out], qj[out], f[out]


def diffuse(graph: CellGraph, parts, n_parts: int, imbalance_tol: float = 1.05, max_rounds: int = 10) -> np.ndarray:
    """parts with boundary cells moved to neighbouring parts until max part weight / mean
    <= imbalance_tol (or max_rounds rounds). Each round solves the diffusion problem on
    the part graph and realises each flow i -> j with the cells of i touching j, best
    edge-cut gain first. Returns parts unchanged when its part graph is disconnected.
    Deterministic."""
    n_parts = _n_parts(n_parts)
    p = check_parts(graph, parts, n_parts).copy()
    if graph.n_cells == 0 or n_parts == 1:
        return p
    vw = graph.vweights
    u, v, ew = graph.rows(), graph.adjncy, graph.eweights
    for _ in range(max_rounds):
        w = part_weights(graph, p, n_parts)
        if w.max() * n_parts <= imbalance_tol * w.sum():
            break
        flows = _flows(graph, p, n_parts)
        if flows is None:
            break
        # connection weight of each boundary cell to each part it touches
        key = u * n_parts + p[v]
        ukey, inv = np.unique(key, return_inverse=True)
        conn = np.bincount(inv, weights=ew, minlength=len(ukey))
        cell, part = ukey // n_parts, ukey % n_parts
        own = np.zeros(graph.n_cells)
        mine = part == p[cell]
        own[cell[mine]] = conn[mine]
        cand = ~mine
        c_cell, c_dst, gain = cell[cand], part[cand], conn[cand] - own[cell[cand]]
        c_src = p[c_cell]
        order = np.lexsort((c_cell, -gain, c_src * n_parts + c_dst))
        c_cell, c_key = c_cell[order], (c_src * n_parts + c_dst)[order]
        moved = np.zeros(graph.n_cells, bool)
        new = p.copy()
        n_moved = 0
        for i, j, f in sorted(zip(*flows), key=lambda t: (-t[2], t[0], t[1])):
            lo, hi = np.searchsorted(c_key, [i * n_parts + j, i * n_parts + j + 1])
            cells = c_cell[lo:hi]
            cells = cells[~moved[cells]]
            cum = np.cumsum(vw[cells])
            take = cells[cum - 0.5 * vw[cells] <= f]  # round the flow to whole cells
            moved[take] = True
            new[take] = j
            n_moved += len(take)
        if n_moved == 0:
            break
        p = new
    return p

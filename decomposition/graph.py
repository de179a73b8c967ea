"""The cell graph: cells are vertices (weight = DOFs), interacting pairs are edges
(weight = candidate node-triangle pairs), stored as symmetric CSR for METIS."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

IDX = np.int64  # METIS idx_t as built into pymetis (pymetis.zero_copy_dtype())


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _int_array(name: str, values, length: int | None = None, minimum: int | None = None) -> np.ndarray:
    """1-D int64 copy of `values`; ValueError naming `name` when it is not integral,
    has the wrong length or holds values below `minimum`."""
    a = np.asarray(values)
    if a.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {a.shape}")
    if a.size and not (np.issubdtype(a.dtype, np.integer) or
                       (np.issubdtype(a.dtype, np.floating) and np.all(a == np.round(a)))):
        raise ValueError(f"{name} must hold integers, got dtype {a.dtype}")
    if length is not None and a.size != length:
        raise ValueError(f"{name} must have length {length}, got {a.size}")
    a = a.astype(IDX)
    if minimum is not None and a.size and a.min() < minimum:
        i = int(np.argmin(a))
        raise ValueError(f"{name} must be >= {minimum}, got {name}[{i}] = {a[i]}")
    return a


def _n_parts(n_parts) -> int:
    if isinstance(n_parts, (bool, np.bool_)) or not isinstance(n_parts, (int, np.integer)) or n_parts < 1:
        raise ValueError(f"n_parts must be an int >= 1, got {n_parts!r}")
    return int(n_parts)


@dataclass(frozen=True, eq=False)
class CellGraph:
    """Symmetric CSR graph of cells. Row i is adjncy[xadj[i]:xadj[i+1]] (sorted), with
    edge weights eweights at the same positions; every undirected edge is stored twice."""

    xadj: np.ndarray      # (n_cells + 1,) int64
    adjncy: np.ndarray    # (2 * n_edges,) int64
    eweights: np.ndarray  # (2 * n_edges,) int64, > 0
    vweights: np.ndarray  # (n_cells,) int64, > 0

    @property
    def n_cells(self) -> int:
        return len(self.xadj) - 1

    @property
    def n_edges(self) -> int:
        """Number of undirected edges."""
        return len(self.adjncy) // 2

    def rows(self) -> np.ndarray:
        """Source vertex of every directed entry of adjncy."""
        return np.repeat(np.arange(self.n_cells, dtype=IDX), np.diff(self.xadj))


def cell_graph(n_cells: int, pairs, pair_weights=None, vertex_weights=None) -> CellGraph:
    """Build the CSR cell graph from interacting pairs (m, 2).

    (i, j) and (j, i) are the same edge: duplicates are merged by summing their weights.
    pair_weights: (m,) positive integers (default 1). vertex_weights: (n_cells,) positive
    integers, e.g. DOFs per cell (default 1). Self-pairs raise ValueError.
    """
    if isinstance(n_cells, (bool, np.bool_)) or not isinstance(n_cells, (int, np.integer)) or n_cells < 0:
        raise ValueError(f"n_cells must be a non-negative int, got {n_cells!r}")
    n_cells = int(n_cells)
    p = np.asarray(pairs)
    if p.size == 0:
        p = p.reshape(0, 2)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"pairs must have shape (m, 2), got {p.shape}")
    lo = _int_array("pairs[:, 0]", p[:, 0])
    hi = _int_array("pairs[:, 1]", p[:, 1])
    m = len(lo)
    for col in (lo, hi):
        bad = np.flatnonzero((col < 0) | (col >= n_cells))
        if bad.size:
            k = int(bad[0])
            raise ValueError(f"pairs[{k}] = ({lo[k]}, {hi[k]}): cell index out of range [0, {n_cells})")
    self_pairs = np.flatnonzero(lo == hi)
    if self_pairs.size:
        k = int(self_pairs[0])
        raise ValueError(f"pairs[{k}] = ({lo[k]}, {hi[k]}) is a self-pair ({self_pairs.size} in all)")
    w = np.ones(m, IDX) if pair_weights is None else _int_array("pair_weights", pair_weights, m, 1)
    vw = np.ones(n_cells, IDX) if vertex_weights is None else _int_array("vertex_weights", vertex_weights,
                                                                         n_cells, 1)
    a, b = np.minimum(lo, hi), np.maximum(lo, hi)
    n = max(n_cells, 1)
    key = a * n + b
    order = np.argsort(key, kind="stable")
    key = key[order]
    first = np.flatnonzero(np.r_[True, key[1:] != key[:-1]]) if m else np.empty(0, IDX)
    w = np.add.reduceat(w[order], first) if m else w  # merge duplicates, summing weights
    a, b = key[first] // n, key[first] % n
    src, dst, ew = np.concatenate([a, b]), np.concatenate([b, a]), np.concatenate([w, w])
    order = np.lexsort((dst, src))
    xadj = np.zeros(n_cells + 1, IDX)
    np.cumsum(np.bincount(src, minlength=n_cells), out=xadj[1:])
    return CellGraph(_readonly(xadj), _readonly(dst[order].astype(IDX)), _readonly(ew[order].astype(IDX)),
                     _readonly(vw))


def check_parts(graph: CellGraph, parts, n_parts: int, name: str = "parts") -> np.ndarray:
    """parts as int64, checked: one entry per cell, each in [0, n_parts)."""
    n_parts = _n_parts(n_parts)
    p = _int_array(name, parts, graph.n_cells, 0)
    if p.size and p.max() >= n_parts:
        i = int(np.argmax(p))
        raise ValueError(f"{name}[{i}] = {p[i]} is not in [0, n_parts={n_parts})")
    return p


def edge_cut(graph: CellGraph, parts) -> int:
    """Total weight of the undirected edges whose ends lie in different parts."""
    p = _int_array("parts", parts, graph.n_cells, 0)
    cut = p[graph.rows()] != p[graph.adjncy]
    return int(graph.eweights[cut].sum()) // 2


def part_weights(graph: CellGraph, parts, n_parts: int) -> np.ndarray:
    """Total vertex weight of each part, (n_parts,) int64 (0 for an empty part)."""
    p = check_parts(graph, parts, n_parts)
    return np.bincount(p, weights=graph.vweights, minlength=n_parts).astype(IDX)


@dataclass(frozen=True, eq=False)
class HaloStats:
    """Per part: halo_cells = foreign cells adjacent to the part's cells (what it receives);
    send_cells = (own cell, foreign part adjacent to it) pairs (what it sends);
    neighbours = number of other parts it exchanges with."""

    halo_cells: np.ndarray
    send_cells: np.ndarray
    neighbours: np.ndarray


def halo_stats(graph: CellGraph, parts, n_parts: int) -> HaloStats:
    """Halo sizes and neighbour-part counts of a partition (a one-layer halo)."""
    p = check_parts(graph, parts, n_parts)
    u, v = graph.rows(), graph.adjncy
    cross = p[u] != p[v]
    u, v = u[cross], v[cross]
    pu, pv = p[u], p[v]
    recv_part = np.unique(pu * max(graph.n_cells, 1) + v) // max(graph.n_cells, 1)  # (part, foreign cell)
    send_part = p[np.unique(u * n_parts + pv) // n_parts]                           # (own cell, foreign part)
    nbr_part = np.unique(pu * n_parts + pv) // n_parts                              # (part, foreign part)
    return HaloStats(*(_readonly(np.bincount(x, minlength=n_parts).astype(IDX))
                       for x in (recv_part, send_part, nbr_part)))

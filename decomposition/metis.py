"""Graph partitioning of the cell graph with METIS (pymetis)."""
from __future__ import annotations

import numpy as np
import pymetis

from decomposition.graph import IDX, CellGraph, _n_parts, edge_cut
from decomposition.partition import contiguous_partition, imbalance


def _metis(graph: CellGraph, n_parts: int, seed: int, ufactor: int, recursive: bool) -> np.ndarray:
    opts = pymetis.Options(seed=seed, ufactor=ufactor)
    res = pymetis.part_graph(n_parts, pymetis.CSRAdjacency(graph.xadj, graph.adjncy), vweights=graph.vweights,
                             eweights=graph.eweights, recursive=recursive, options=opts)
    return np.asarray(res.vertex_part, dtype=IDX)


def partition(graph: CellGraph, n_parts: int, seed: int = 0, imbalance_tol: float = 1.05) -> np.ndarray:
    """Part of each cell, (n_cells,) int64 in [0, n_parts): METIS minimising the edge cut
    with max part weight / mean part weight <= imbalance_tol as the target.

    Deterministic for a given (graph, n_parts, seed) and METIS build (seeds 0 and 1 give
    the same partition with the bundled METIS). Recursive bisection for n_parts <= 8,
    k-way above; if the result misses imbalance_tol the other scheme is tried and the
    better-balanced result kept (METIS does not guarantee the target, e.g. when one cell
    outweighs a part's share). Special cases, without METIS: n_parts == 1 -> all zeros;
    n_cells <= n_parts -> cell i in part i (parts above n_cells - 1 stay empty);
    no edges -> contiguous_partition of the vertex weights.
    """
    if not isinstance(graph, CellGraph):
        raise ValueError(f"graph must be a CellGraph (see cell_graph), got {type(graph).__name__}")
    n_parts = _n_parts(n_parts)
    if not imbalance_tol >= 1.001:
        raise ValueError(f"imbalance_tol must be >= 1.001 (METIS ufactor >= 1), got {imbalance_tol!r}")
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**31:
        raise ValueError(f"seed must be an int in [0, 2**31), got {seed!r}")
    n = graph.n_cells
    if n_parts == 1 or n == 0:
        return np.zeros(n, IDX)
    if n <= n_parts:
        return np.arange(n, dtype=IDX)
    if graph.n_edges == 0:
        return contiguous_partition(graph.vweights, n_parts).astype(IDX)
    ufactor = int(round((imbalance_tol - 1.0) * 1000))
    first = n_parts <= 8
    parts = _metis(graph, n_parts, int(seed), ufactor, first)
    imb = imbalance(graph.vweights, parts, n_parts)
    if imb > imbalance_tol:
        other = _metis(graph, n_parts, int(seed), ufactor, not first)
        imb_o = imbalance(graph.vweights, other, n_parts)
        if (imb_o, edge_cut(graph, other)) < (imb, edge_cut(graph, parts)):
            parts = other
    return parts

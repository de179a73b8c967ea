"""Relabelling a new partition onto the old one, and the plan of whole-cell moves."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from decomposition.diffusion import diffuse
from decomposition.graph import IDX, CellGraph, _int_array, _n_parts, _readonly, edge_cut
from decomposition.metis import partition
from decomposition.partition import imbalance

DENSE_MATCH_LIMIT = 4096  # up to this many parts: optimal assignment on the dense overlap matrix


def _weights(weights, n: int) -> np.ndarray:
    if weights is None:
        return np.ones(n)
    w = np.asarray(weights, dtype=float)
    if w.shape != (n,):
        raise ValueError(f"weights must have shape ({n},), got {w.shape}")
    if not np.isfinite(w).all() or (w < 0).any():
        raise ValueError("weights must be finite and non-negative")
    return w


def match_parts(old_parts, new_parts, n_parts: int, weights=None) -> np.ndarray:
    """new_parts with its labels permuted so that the weight of cells keeping their old
    label is maximal (same parts, same cut, fewer moves).

    Old labels may lie outside [0, n_parts) (e.g. after a change of rank count); those cells
    move whatever the labels. Optimal (Hungarian, scipy linear_sum_assignment) for n_parts
    <= DENSE_MATCH_LIMIT, greedy by decreasing overlap above. New parts that overlap no old
    part take the unused labels in ascending order. Deterministic.
    """
    n_parts = _n_parts(n_parts)
    new = _int_array("new_parts", new_parts, None, 0)
    old = _int_array("old_parts", old_parts, len(new), 0)
    if new.size and new.max() >= n_parts:
        raise ValueError(f"new_parts must lie in [0, n_parts={n_parts}), got max {new.max()}")
    w = _weights(weights, len(new))
    keep = old < n_parts
    key = old[keep] * n_parts + new[keep]
    ukey, inv = np.unique(key, return_inverse=True)
    ow = np.bincount(inv, weights=w[keep], minlength=len(ukey))
    oi, oj = ukey // n_parts, ukey % n_parts
    pos = ow > 0
    oi, oj, ow = oi[pos], oj[pos], ow[pos]
    label = np.full(n_parts, -1, IDX)  # label[new part] = old label it takes
    if n_parts <= DENSE_MATCH_LIMIT:
        overlap = np.zeros((n_parts, n_parts))
        overlap[oi, oj] = ow
        rows, cols = linear_sum_assignment(overlap, maximize=True)
        good = overlap[rows, cols] > 0
        label[cols[good]] = rows[good]
    else:
        taken = np.zeros(n_parts, bool)
        for k in np.lexsort((oj, oi, -ow)):
            if label[oj[k]] < 0 and not taken[oi[k]]:
                label[oj[k]] = oi[k]
                taken[oi[k]] = True
    free = np.setdiff1d(np.arange(n_parts, dtype=IDX), label[label >= 0])
    label[np.flatnonzero(label < 0)] = free
    return label[new]


@dataclass(frozen=True, eq=False)
class MigrationPlan:
    """Cells that change owner: cell[k] moves from rank src[k] to rank dst[k] (sorted by cell)."""

    cell: np.ndarray    # (n_moves,) int64
    src: np.ndarray     # (n_moves,) int64
    dst: np.ndarray     # (n_moves,) int64
    weight: np.ndarray  # (n_moves,) float, weight of each moved cell

    @property
    def n_moves(self) -> int:
        return len(self.cell)

    @property
    def moved_weight(self) -> float:
        return float(self.weight.sum())

    def sends(self, rank: int) -> dict[int, np.ndarray]:
        """{destination rank: cells rank sends there}, destinations ascending."""
        return self._group(self.src == rank, self.dst)

    def receives(self, rank: int) -> dict[int, np.ndarray]:
        """{source rank: cells rank receives from there}, sources ascending."""
        return self._group(self.dst == rank, self.src)

    def _group(self, mask: np.ndarray, other: np.ndarray) -> dict[int, np.ndarray]:
        cells, peers = self.cell[mask], other[mask]
        return {int(r): cells[peers == r] for r in np.unique(peers)}


def migration_plan(old_parts, new_parts, weights=None) -> MigrationPlan:
    """Moves taking old_parts to new_parts as labelled (relabel first with match_parts)."""
    old = _int_array("old_parts", old_parts, None, 0)
    new = _int_array("new_parts", new_parts, len(old), 0)
    w = _weights(weights, len(old))
    cell = np.flatnonzero(old != new).astype(IDX)
    return MigrationPlan(*(_readonly(a) for a in (cell, old[cell], new[cell], w[cell])))


def repartition(graph: CellGraph, old_parts, n_parts: int, seed: int = 0, imbalance_tol: float = 1.05,
                threshold: float | None = None, method: str = "auto",
                cut_tol: float = 1.25) -> tuple[np.ndarray, MigrationPlan]:
    """(new_parts, plan) for the vertex weights of graph.

    Rule: keep old_parts with an empty plan unless some old label is outside [0, n_parts)
    or imbalance(old) > threshold (default imbalance_tol; pass more for hysteresis).
    Otherwise, by method:
    "scratch": METIS partition(graph, n_parts, seed, imbalance_tol) relabelled by match_parts;
    "diffuse": diffuse(...) from old_parts (few moves, the cut grows a little);
    "auto": the diffused parts if they meet imbalance_tol and their edge cut is at most
    cut_tol x the METIS cut, else "scratch".
    A result that does not lower the imbalance is discarded (old kept, empty plan), except
    when old labels are out of range (then METIS always).
    """
    if not isinstance(graph, CellGraph):
        raise ValueError(f"graph must be a CellGraph (see cell_graph), got {type(graph).__name__}")
    n_parts = _n_parts(n_parts)
    if method not in ("auto", "diffuse", "scratch"):
        raise ValueError(f"method must be 'auto', 'diffuse' or 'scratch', got {method!r}")
    threshold = imbalance_tol if threshold is None else threshold
    if not threshold >= 1.0:
        raise ValueError(f"threshold must be >= 1, got {threshold!r}")
    old = _int_array("old_parts", old_parts, graph.n_cells, 0)
    stay = (old, migration_plan(old, old, graph.vweights))
    out_of_range = bool(old.size and old.max() >= n_parts)
    imb_old = np.inf if out_of_range else imbalance(graph.vweights, old, n_parts)
    if imb_old <= threshold:
        return stay
    new = None
    if method != "scratch" and not out_of_range:
        new = diffuse(graph, old, n_parts, imbalance_tol)
    if method != "diffuse" or out_of_range:
        scratch = match_parts(old, partition(graph, n_parts, seed, imbalance_tol), n_parts, graph.vweights)
        if new is None or imbalance(graph.vweights, new, n_parts) > imbalance_tol or \
                edge_cut(graph, new) > cut_tol * edge_cut(graph, scratch):
            new = scratch
    if not out_of_range and imbalance(graph.vweights, new, n_parts) >= imb_old:
        return stay
    return new, migration_plan(old, new, graph.vweights)

"""Initial assignment of cells to ranks (pure numpy; METIS graph partitioning comes with
the cell graph of interacting pairs)."""
from __future__ import annotations

import numpy as np


def contiguous_partition(weights, n_parts: int) -> np.ndarray:
    """Part of each cell: consecutive cells in blocks of near-equal total weight.

    Cells keep their order (so DOFs stay contiguous by id); a part may be empty when
    there are fewer cells than parts. Deterministic.
    """
    w = np.asarray(weights, dtype=float)
    if n_parts < 1:
        raise ValueError(f"n_parts must be >= 1, got {n_parts}")
    if (w < 0).any():
        raise ValueError("weights must be non-negative")
    if len(w) == 0:
        return np.empty(0, dtype=np.int64)
    total = w.sum()
    if total == 0:
        w = np.ones_like(w)
        total = w.sum()
    # centre of each cell's weight interval, scaled to [0, n_parts)
    mid = (np.cumsum(w) - 0.5 * w) / total * n_parts
    return np.minimum(mid.astype(np.int64), n_parts - 1)


def imbalance(weights, parts, n_parts: int) -> float:
    """max part weight / mean part weight (1 = perfect balance)."""
    w = np.bincount(np.asarray(parts), weights=np.asarray(weights, float), minlength=n_parts)
    mean = w.sum() / n_parts
    return float(w.max() / mean) if mean > 0 else 1.0

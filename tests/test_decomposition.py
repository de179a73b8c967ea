"""decomposition/: the initial contiguous assignment and the imbalance metric."""
import numpy as np
import pytest

from decomposition import contiguous_partition, imbalance


def test_contiguous_partition_balances_and_keeps_order():
    w = np.array([3, 1, 1, 1, 2, 2, 1, 1], float)
    parts = contiguous_partition(w, 3)
    assert (np.diff(parts) >= 0).all() and parts.min() == 0 and parts.max() == 2
    assert imbalance(w, parts, 3) <= 1.5


def test_more_parts_than_cells_leaves_parts_empty():
    parts = contiguous_partition([5.0], 3)
    assert parts.tolist() == [1]  # one cell: one part owns it, the others own nothing
    assert imbalance([5.0], parts, 3) == pytest.approx(3.0)
    assert contiguous_partition([], 4).size == 0


def test_bad_input():
    with pytest.raises(ValueError):
        contiguous_partition([1.0], 0)
    with pytest.raises(ValueError):
        contiguous_partition([-1.0], 2)

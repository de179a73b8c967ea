"""Sparsity patterns of node-block CSR matrices and scatter maps into their values.

Pure numpy/numba (no PETSc): the plumbing turns a :class:`Pattern` into a PETSc AIJ
matrix with block size 3, the terms use its maps to add their tangents straight into the
values array. Rows are the local nodes' DOFs ``3*a + i``; columns are global DOFs.
"""
from __future__ import annotations

import numpy as np
from numba import njit


class Pattern:
    """Scalar CSR pattern of a matrix with 3x3 node blocks.

    ``node_ptr``/``node_cols`` describe the node adjacency (local row node → sorted
    local column nodes, diagonal included). The scalar CSR (``indptr``, ``indices``)
    has, for local node ``a`` and component ``i``, the row ``3a+i`` listing columns
    ``3b+j`` for every neighbour b and j = 0..2.
    """

    def __init__(self, n_nodes: int, pairs: np.ndarray, col_offset: int = 0):
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        diag = np.arange(n_nodes, dtype=np.int64)
        rows = np.concatenate([pairs[:, 0], pairs[:, 1], diag])
        cols = np.concatenate([pairs[:, 1], pairs[:, 0], diag])
        key = np.unique(rows * n_nodes + cols)
        rows, cols = key // n_nodes, key % n_nodes
        self.n_nodes = n_nodes
        self.node_ptr = np.zeros(n_nodes + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows, minlength=n_nodes), out=self.node_ptr[1:])
        self.node_cols = cols
        deg = np.diff(self.node_ptr)
        # scalar CSR
        row_len = np.repeat(3 * deg, 3)
        self.indptr = np.zeros(3 * n_nodes + 1, dtype=np.int64)
        np.cumsum(row_len, out=self.indptr[1:])
        self.indices = _scalar_columns(self.node_ptr, self.node_cols, self.indptr) + 3 * col_offset
        self.nnz = int(self.indptr[-1])
        self.col_offset = col_offset

    def block_positions(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Position in ``vals`` of entry (3a+0, 3b+0) of each node block (a, b)."""
        a = np.asarray(a, dtype=np.int64)
        b = np.asarray(b, dtype=np.int64)
        start, stop = self.node_ptr[a], self.node_ptr[a + 1]
        # search b in node_cols[start:stop]; rows are sorted
        k = _search_sorted_rows(self.node_cols, start.ravel(), stop.ravel(), b.ravel()).reshape(a.shape)
        if (k < 0).any():
            raise ValueError("node block outside the sparsity pattern (a term did not declare its pairs)")
        return self.indptr[3 * a] + 3 * (k - start)

    def element_map(self, elems: np.ndarray) -> np.ndarray:
        """(m, (3k)^2) positions of every entry of each element's (3k x 3k) matrix.

        The element matrix is ordered (3p+i, 3q+j) for element-local nodes p, q.
        """
        elems = np.asarray(elems, dtype=np.int64)
        m, k = elems.shape
        a = np.repeat(elems, k, axis=1)  # (m, k*k): p-major
        b = np.tile(elems, (1, k))
        base = self.block_positions(a, b)  # (m, k*k)
        rowlen = 3 * (self.node_ptr[a + 1] - self.node_ptr[a])  # scalar row length of node a
        out = np.empty((m, k, 3, k, 3), dtype=np.int64)
        base = base.reshape(m, k, k)
        rowlen = rowlen.reshape(m, k, k)
        for i in range(3):
            for j in range(3):
                out[:, :, i, :, j] = base + i * rowlen + j
        return out.reshape(m, (3 * k) ** 2)

    def diagonal_map(self, nodes: np.ndarray) -> np.ndarray:
        """(n, 9) positions of the diagonal 3x3 block of each node, ordered (i, j)."""
        return self.element_map(np.asarray(nodes, dtype=np.int64).reshape(-1, 1))

    def dof_diagonal(self) -> np.ndarray:
        """(3n,) position of each scalar diagonal entry."""
        d = self.diagonal_map(np.arange(self.n_nodes)).reshape(-1, 3, 3)
        return np.stack([d[:, i, i] for i in range(3)], axis=1).ravel()


@njit(cache=True)
def _scalar_columns(node_ptr, node_cols, indptr):
    n = len(node_ptr) - 1
    out = np.empty(indptr[-1], dtype=np.int64)
    for a in range(n):
        deg = node_ptr[a + 1] - node_ptr[a]
        for i in range(3):
            p = indptr[3 * a + i]
            for k in range(deg):
                b = node_cols[node_ptr[a] + k]
                for j in range(3):
                    out[p + 3 * k + j] = 3 * b + j
    return out


@njit(cache=True)
def _search_sorted_rows(cols, start, stop, target):
    out = np.empty(len(target), dtype=np.int64)
    for t in range(len(target)):
        lo, hi = start[t], stop[t]
        while lo < hi:
            mid = (lo + hi) // 2
            if cols[mid] < target[t]:
                lo = mid + 1
            else:
                hi = mid
        if lo >= stop[t] or cols[lo] != target[t]:
            out[t] = -1
        else:
            out[t] = lo
    return out


@njit(cache=True)
def scatter_add(vals, positions, values):
    """vals[positions.ravel()] += values.ravel() (repeated positions accumulate)."""
    p = positions.ravel()
    v = values.ravel()
    for k in range(len(p)):
        vals[p[k]] += v[k]

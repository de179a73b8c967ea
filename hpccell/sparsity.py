"""Sparsity patterns of node-block CSR matrices and scatter maps into their values.

Pure numpy/numba (no PETSc): the plumbing turns a :class:`Pattern` into a PETSc AIJ
matrix with block size 3, the terms use its maps to add their tangents straight into the
values array. Rows are the local nodes' DOFs ``3*a + i``; columns are global DOFs.

On more than one rank the local nodes are a rank's own nodes followed by its ghost
nodes (the surface nodes of halo cells, :mod:`hpccell.halo`): ``col_map`` gives every
local node's global id, the rows of the ghost nodes are added into their owners' rows
at assembly, and ``extra`` declares the couplings other ranks add into this rank's rows.
"""
from __future__ import annotations

import numpy as np
from numba import njit


class Pattern:
    """Scalar CSR pattern of a matrix with 3x3 node blocks.

    Rows are the ``n_nodes`` local nodes; columns are global nodes: local node ``b`` is
    global ``col_map[b]`` (default ``col_offset + b``). ``pairs`` (local, local) are the
    couplings of the local terms; ``extra`` (local row, global column) those another rank
    adds into this rank's rows. ``node_ptr``/``node_cols`` describe the node adjacency
    (row node → sorted global column nodes, diagonal included). The scalar CSR
    (``indptr``, ``indices``) has, for row node ``a`` and component ``i``, the row
    ``3a+i`` listing global columns ``3b+j`` for every neighbour b and j = 0..2.
    """

    def __init__(self, n_nodes: int, pairs: np.ndarray, col_offset: int = 0, col_map: np.ndarray | None = None,
                 extra: np.ndarray | None = None):
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        cmap = (np.arange(n_nodes, dtype=np.int64) + col_offset if col_map is None
                else np.asarray(col_map, dtype=np.int64))
        if len(cmap) != n_nodes:
            raise ValueError(f"col_map has {len(cmap)} entries for {n_nodes} nodes")
        diag = np.arange(n_nodes, dtype=np.int64)
        rows = np.concatenate([pairs[:, 0], pairs[:, 1], diag])
        cols = cmap[np.concatenate([pairs[:, 1], pairs[:, 0], diag])]
        if extra is not None and len(extra):
            extra = np.asarray(extra, dtype=np.int64).reshape(-1, 2)
            rows = np.concatenate([rows, extra[:, 0]])
            cols = np.concatenate([cols, extra[:, 1]])
        self.n_nodes = n_nodes
        self.col_map = cmap
        # global column nodes, sorted and unique within each row (a bucket per row: the
        # rows are short, and one sort of all the keys cost more than the rest of a
        # pattern rebuild)
        self.node_ptr, self.node_cols = _unique_by_row(rows, cols, n_nodes)
        deg = np.diff(self.node_ptr)
        # scalar CSR
        row_len = np.repeat(3 * deg, 3)
        self.indptr = np.zeros(3 * n_nodes + 1, dtype=np.int64)
        np.cumsum(row_len, out=self.indptr[1:])
        # global DOF columns: int32 while they fit (PETSc's own integers on most builds,
        # then shared with the matrix's CSR instead of copied, petsc.ensure_petsc_arrays)
        top = 3 * (int(self.node_cols.max()) + 1) if len(self.node_cols) else 0
        self.indices = np.empty(self.indptr[-1], dtype=np.int32 if top < 2 ** 31 - 1 else np.int64)
        _scalar_columns(self.node_ptr, self.node_cols, self.indptr, self.indices)
        self.nnz = int(self.indptr[-1])
        self.col_offset = col_offset

    def rows_of(self, n_rows_nodes: int):
        """(indptr, indices) of the first ``n_rows_nodes`` row nodes (a rank's own rows)."""
        end = self.indptr[3 * n_rows_nodes]
        return self.indptr[:3 * n_rows_nodes + 1], self.indices[:end]

    def element_map(self, elems: np.ndarray) -> np.ndarray:
        """(m, (3k)^2) positions of every entry of each element's (3k x 3k) matrix.

        The element matrix is ordered (3p+i, 3q+j) for element-local nodes p, q. The
        positions are int32 while the values fit (``index_dtype``): the maps are the
        largest integer arrays of a step (the elastic term's alone 53 MB in int64 at 558
        cells on one rank), built in one compiled pass without (m, k²) temporaries."""
        elems = np.ascontiguousarray(elems, dtype=np.int64)
        m, k = elems.shape
        out = np.empty((m, (3 * k) ** 2), dtype=self.index_dtype)
        if not _element_map_kernel(elems, self.node_ptr, self.node_cols, self.col_map, self.indptr, out):
            raise ValueError("node block outside the sparsity pattern (a term did not declare its pairs)")
        return out

    @property
    def index_dtype(self):
        """The integer type of the positions into ``vals``: int32 below 2³¹ entries."""
        return np.int32 if self.nnz < 2 ** 31 - 1 else np.int64

    def diagonal_map(self, nodes: np.ndarray) -> np.ndarray:
        """(n, 9) positions of the diagonal 3x3 block of each node, ordered (i, j)."""
        return self.element_map(np.asarray(nodes, dtype=np.int64).reshape(-1, 1))

    def dof_diagonal(self) -> np.ndarray:
        """(3n,) position of each scalar diagonal entry."""
        d = self.diagonal_map(np.arange(self.n_nodes)).reshape(-1, 3, 3)
        return np.stack([d[:, i, i] for i in range(3)], axis=1).ravel()


@njit(cache=True)
def _unique_by_row(rows, cols, n_rows):
    """CSR (ptr, cols) of the distinct (row, col) pairs, the columns sorted in each row:
    a counting sort by row, then each row's bucket deduplicated with a marker per column
    (the terms repeat a coupling many times: every tet edge of the elastic term) and its
    distinct columns sorted in place by insertion (rows hold tens of them)."""
    count = np.zeros(n_rows + 1, dtype=np.int64)
    for k in range(len(rows)):
        count[rows[k] + 1] += 1
    for r in range(n_rows):
        count[r + 1] += count[r]
    fill = count[:-1].copy()
    bucket = np.empty(len(rows), dtype=np.int64)
    top = -1
    for k in range(len(rows)):
        r = rows[k]
        bucket[fill[r]] = cols[k]
        fill[r] += 1
        if cols[k] > top:
            top = cols[k]
    mark = np.full(top + 1, -1, dtype=np.int64)
    ptr = np.zeros(n_rows + 1, dtype=np.int64)
    m = 0
    for r in range(n_rows):
        m0 = m
        for q in range(count[r], count[r + 1]):  # m <= q: written behind the reading
            c = bucket[q]
            if mark[c] != r:
                mark[c] = r
                j = m
                while j > m0 and bucket[j - 1] > c:
                    bucket[j] = bucket[j - 1]
                    j -= 1
                bucket[j] = c
                m += 1
        ptr[r + 1] = m
    return ptr, bucket[:m].copy()


@njit(cache=True)
def _element_map_kernel(elems, node_ptr, node_cols, col_map, indptr, out):
    """Fill ``out`` (m, (3k)²) with the value positions of each element's entries
    (:meth:`Pattern.element_map`); False if a node block is not in the pattern."""
    m, k = elems.shape
    K = 3 * k
    for e in range(m):
        for p in range(k):
            a = elems[e, p]
            s = node_ptr[a]
            t = node_ptr[a + 1]
            rl = 3 * (t - s)
            r0 = indptr[3 * a]
            for q in range(k):
                at = _find_sorted(node_cols, s, t, col_map[elems[e, q]])
                if at < 0:
                    return False
                base = r0 + 3 * (at - s)
                for i in range(3):
                    for j in range(3):
                        out[e, (3 * p + i) * K + 3 * q + j] = base + i * rl + j
    return True


@njit(cache=True)
def _scalar_columns(node_ptr, node_cols, indptr, out):
    n = len(node_ptr) - 1
    for a in range(n):
        deg = node_ptr[a + 1] - node_ptr[a]
        for i in range(3):
            p = indptr[3 * a + i]
            for k in range(deg):
                b = node_cols[node_ptr[a] + k]
                for j in range(3):
                    out[p + 3 * k + j] = 3 * b + j


@njit(cache=True, inline="always")
def _find_sorted(cols, lo, hi, target):
    """The position of ``target`` in the sorted ``cols[lo:hi]``, or −1."""
    end = hi
    while lo < hi:
        mid = (lo + hi) // 2
        if cols[mid] < target:
            lo = mid + 1
        else:
            hi = mid
    return lo if lo < end and cols[lo] == target else -1


@njit(cache=True)
def search_sorted_rows(cols, start, stop, target):
    """For each t, the position of target[t] in the sorted cols[start[t]:stop[t]], or −1."""
    out = np.empty(len(target), dtype=np.int64)
    for t in range(len(target)):
        out[t] = _find_sorted(cols, start[t], stop[t], target[t])
    return out


@njit(cache=True)
def scatter_add(vals, positions, values):
    """vals[positions.ravel()] += values.ravel() (repeated positions accumulate)."""
    p = positions.ravel()
    v = values.ravel()
    for k in range(len(p)):
        vals[p[k]] += v[k]


@njit(cache=True)
def split_rows(vals, indptr, lo, hi, a, b):
    """Row by row (vals[indptr[r]:indptr[r+1]]), the entries at offsets lo[r] ≤ k < hi[r]
    of the row into ``a`` and the others into ``b``, in order: the diagonal and the
    off-diagonal part of an MPIAIJ matrix's own rows (whose own columns are one
    contiguous segment of each sorted row)."""
    ia = 0
    ib = 0
    for r in range(len(indptr) - 1):
        s = indptr[r]
        e = indptr[r + 1]
        for k in range(s, s + lo[r]):
            b[ib] = vals[k]
            ib += 1
        for k in range(s + lo[r], s + hi[r]):
            a[ia] = vals[k]
            ia += 1
        for k in range(s + hi[r], e):
            b[ib] = vals[k]
            ib += 1


@njit(cache=True)
def own_column_segments(indptr, cols, c0, c1):
    """For each row of a CSR with sorted rows: the entries before the own columns
    [c0, c1) (``lo``) and up to their end (``hi``), the own-column mask, and whether the
    own columns of every row are the one segment [lo, hi) (what :func:`split_rows`
    needs). One pass instead of numpy's temporaries (0.1 s per pattern at 1,000 cells)."""
    n = len(indptr) - 1
    lo = np.zeros(n, dtype=np.int64)
    hi = np.zeros(n, dtype=np.int64)
    own = np.zeros(len(cols), dtype=np.bool_)
    contiguous = True
    for r in range(n):
        s = indptr[r]
        nb = 0
        no = 0
        last_own = -1
        for k in range(s, indptr[r + 1]):
            c = cols[k]
            if c < c0:
                nb += 1
            elif c < c1:
                own[k] = True
                no += 1
                if last_own >= 0 and k != last_own + 1:
                    contiguous = False
                last_own = k
        lo[r] = nb
        hi[r] = nb + no
        if no and last_own - s + 1 != nb + no:
            contiguous = False
    return lo, hi, own, contiguous


@njit(cache=True)
def nonzero_counts(indptr, cols, vals, r0, c0, c1):
    """How many entries of the own rows r0 + r of a CSR with global columns a copy
    without its zeros keeps (a value other than 0.0, NaN included, or the row's
    diagonal): (those in the own columns [c0, c1), the others)."""
    nd = 0
    no = 0
    for r in range(len(indptr) - 1):
        for q in range(indptr[r], indptr[r + 1]):
            c = cols[q]
            if vals[q] != 0.0 or c == r0 + r:
                if c0 <= c < c1:
                    nd += 1
                else:
                    no += 1
    return nd, no


@njit(cache=True)
def nonzero_split(indptr, cols, vals, r0, c0, c1, dptr, dcols, dvals, optr, ocols, ovals):
    """The entries :func:`nonzero_counts` keeps, in order, into the diagonal part
    (``dcols`` local, c - c0) and the off-diagonal part (``ocols`` global) of a copy, with
    their row pointers ``dptr`` and ``optr`` (n + 1 each), in one pass over arrays of
    some capacity that hold the last copy. Returns (diagonal entries, off-diagonal
    entries, whether the row pointers and columns were those already there); (-1, -1,
    False) where the capacity does not suffice (the arrays then hold nothing usable)."""
    same = True
    pd = 0
    po = 0
    nd = len(dcols)
    no = len(ocols)
    for r in range(len(indptr) - 1):
        for q in range(indptr[r], indptr[r + 1]):
            c = cols[q]
            v = vals[q]
            if v != 0.0 or c == r0 + r:
                if c0 <= c < c1:
                    if pd >= nd:
                        return -1, -1, False
                    if dcols[pd] != c - c0:
                        same = False
                        dcols[pd] = c - c0
                    dvals[pd] = v
                    pd += 1
                else:
                    if po >= no:
                        return -1, -1, False
                    if ocols[po] != c:
                        same = False
                        ocols[po] = c
                    ovals[po] = v
                    po += 1
        if dptr[r + 1] != pd:
            same = False
            dptr[r + 1] = pd
        if optr[r + 1] != po:
            same = False
            optr[r + 1] = po
    return pd, po, same

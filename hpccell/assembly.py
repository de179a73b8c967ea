"""The tangent as a block-sparse matrix of 3x3 node blocks, over a rank's local nodes.

Pure numpy/numba (no PETSc, no MPI). Rows and columns are the local nodes: a rank's own
nodes first, then its ghost nodes (the surface nodes of its halo cells,
:mod:`hpccell.halo`). A :class:`BlockPattern` lists, for every row node, its column
nodes (sorted, the diagonal always there); the values are an array ``(nnz, 3, 3)`` of
row-major blocks. Terms add their element matrices through *block maps*: for an element
of k nodes, the k² positions of its node blocks (:meth:`BlockPattern.block_map`), int32.

A structure is the union of the couplings of a list of elements (:func:`union`): the
static ones (the cells' tets and the nodes of the diagonal terms) once per cell layout,
the interaction terms' on top of them, so that the interaction couplings can follow the
contacts that are active at each Newton iteration while the static maps stay valid
through the position of every static block in the union (``base_pos``).

The kernels here are what the solvers do with such a matrix: the product with a vector
(:func:`matvec`), the constrained rows and columns (:func:`apply_fixed`), the dense
diagonal blocks of cells (:func:`gather_cell_blocks`), and the Galerkin product with a
per-node prolongation (:func:`galerkin_blocks`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

#: the integer type of block positions and column nodes
INDEX = np.int32


@dataclass(frozen=True)
class BlockPattern:
    """Rows 0..n-1 (local nodes); row r's column nodes ``cols[ptr[r]:ptr[r+1]]``, sorted,
    with the diagonal; ``diag[r]`` the diagonal block's position."""
    n: int
    ptr: np.ndarray  # int64 (n + 1,)
    cols: np.ndarray  # int32 (nnz,)
    diag: np.ndarray  # int64 (n,)

    @property
    def nnz(self) -> int:
        return int(self.ptr[-1])

    @classmethod
    def diagonal(cls, n: int) -> "BlockPattern":
        ptr = np.arange(n + 1, dtype=np.int64)
        return cls(n, ptr, np.arange(n, dtype=INDEX), ptr[:-1].copy())

    def block_map(self, elems: np.ndarray) -> np.ndarray:
        """(m, k²) positions of the node blocks (p, q) of each element (m, k) of local
        nodes, ordered p * k + q. Raises where a coupling is not in the structure."""
        elems = np.ascontiguousarray(elems, dtype=np.int64)
        m, k = elems.shape
        out = np.empty((m, k * k), dtype=INDEX)
        if m and not _block_map(self.ptr, self.cols, elems, out):
            raise ValueError("an element couples nodes outside the block structure")
        return out

    def nbytes(self) -> int:
        return self.ptr.nbytes + self.cols.nbytes + self.diag.nbytes


def flatten(elements: list) -> tuple[np.ndarray, np.ndarray]:
    """The elements of several terms, (m_t, k_t) arrays of local nodes, as one CSR:
    (element starts (Σ m_t + 1,), their nodes)."""
    sizes = [np.full(len(e), e.shape[1], np.int64) for e in elements if len(e)]
    if not sizes:
        return np.zeros(1, np.int64), np.empty(0, np.int64)
    ptr = np.zeros(sum(len(s) for s in sizes) + 1, np.int64)
    np.cumsum(np.concatenate(sizes), out=ptr[1:])
    nodes = np.concatenate([np.ascontiguousarray(e, np.int64).ravel() for e in elements if len(e)])
    return ptr, nodes


def union(n: int, elements: list, base: BlockPattern | None = None) -> tuple[BlockPattern, np.ndarray]:
    """The structure of every coupling of ``elements`` (a list of (m, k) arrays of local
    nodes: each element couples all its nodes pairwise) and of ``base``, with the
    diagonal; and the position of each of ``base``'s blocks in it (empty without base)."""
    eptr, enodes = flatten(elements)
    if base is None:
        base = BlockPattern.diagonal(n)
        keep = False
    else:
        keep = True
    ptr, cols = _union(n, base.ptr, base.cols, eptr, enodes)
    pat = BlockPattern(n, ptr, cols, _diagonal_positions(ptr, cols))
    pos = _positions_of(base.ptr, base.cols, ptr, cols) if keep else np.empty(0, np.int64)
    return pat, pos


@njit(cache=True)
def _union(n, bptr, bcols, eptr, enodes):
    """CSR (ptr, cols) of the base's couplings and every element's, deduplicated and
    sorted in each row: a bucket per row (counted), a marker per column to drop repeats,
    insertion sort (rows hold tens of columns)."""
    count = np.zeros(n + 1, dtype=np.int64)
    for r in range(n):
        count[r + 1] += bptr[r + 1] - bptr[r] + 1
    for e in range(len(eptr) - 1):
        k = eptr[e + 1] - eptr[e]
        for p in range(eptr[e], eptr[e + 1]):
            count[enodes[p] + 1] += k
    for r in range(n):
        count[r + 1] += count[r]
    fill = count[:-1].copy()
    bucket = np.empty(count[n], dtype=np.int64)
    for r in range(n):
        bucket[fill[r]] = r
        fill[r] += 1
        for q in range(bptr[r], bptr[r + 1]):
            bucket[fill[r]] = bcols[q]
            fill[r] += 1
    for e in range(len(eptr) - 1):
        for p in range(eptr[e], eptr[e + 1]):
            r = enodes[p]
            for q in range(eptr[e], eptr[e + 1]):
                bucket[fill[r]] = enodes[q]
                fill[r] += 1
    mark = np.full(n, -1, dtype=np.int64)
    ptr = np.zeros(n + 1, dtype=np.int64)
    m = 0
    for r in range(n):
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
    cols = np.empty(m, dtype=np.int32)
    for q in range(m):
        cols[q] = bucket[q]
    return ptr, cols


@njit(cache=True, inline="always")
def find(cols, lo, hi, target):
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
def _diagonal_positions(ptr, cols):
    n = len(ptr) - 1
    out = np.empty(n, dtype=np.int64)
    for r in range(n):
        out[r] = find(cols, ptr[r], ptr[r + 1], r)
    return out


@njit(cache=True)
def _positions_of(bptr, bcols, ptr, cols):
    """Each block of the structure (bptr, bcols) in the structure (ptr, cols) that holds
    it (a row-by-row merge of the sorted columns)."""
    out = np.empty(bptr[-1], dtype=np.int64)
    for r in range(len(bptr) - 1):
        q = ptr[r]
        for b in range(bptr[r], bptr[r + 1]):
            c = bcols[b]
            while cols[q] < c:
                q += 1
            out[b] = q
    return out


@njit(cache=True)
def _block_map(ptr, cols, elems, out):
    m, k = elems.shape
    for e in range(m):
        for p in range(k):
            r = elems[e, p]
            for q in range(k):
                at = find(cols, ptr[r], ptr[r + 1], elems[e, q])
                if at < 0:
                    return False
                out[e, p * k + q] = at
    return True


# -- what the terms' kernels call ---------------------------------------------------------------
@njit(cache=True, inline="always")
def add_element(vals, bmap, e, remap, K, k):
    """Add the element matrix K (3k × 3k, rows 3p + i, columns 3q + j) of element e into
    the blocks ``vals[remap[bmap[e, p k + q]]]`` (``remap`` of length 0: the map's
    positions as they are)."""
    for p in range(k):
        for q in range(k):
            at = bmap[e, p * k + q]
            if len(remap):
                at = remap[at]
            B = vals[at]
            for i in range(3):
                for j in range(3):
                    B[i, j] += K[3 * p + i, 3 * q + j]


@njit(cache=True, inline="always")
def add_block(vals, at, remap, B3):
    """Add one 3x3 block at position ``at`` (through ``remap`` as in :func:`add_element`)."""
    if len(remap):
        at = remap[at]
    B = vals[at]
    for i in range(3):
        for j in range(3):
            B[i, j] += B3[i, j]


@njit(cache=True)
def add_node_blocks(vals, bmap, remap, blocks):
    """Add blocks[a] (m, 3, 3) at each one-node element's block (bmap (m, 1))."""
    for a in range(len(blocks)):
        add_block(vals, bmap[a, 0], remap, blocks[a])


# -- the solvers' kernels ------------------------------------------------------------------------
@njit(cache=True)
def matvec(ptr, cols, vals, x, y):
    """y (n, 3) = A x (x: (n_cols, 3))."""
    for r in range(len(ptr) - 1):
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        for q in range(ptr[r], ptr[r + 1]):
            c = cols[q]
            B = vals[q]
            x0 = x[c, 0]
            x1 = x[c, 1]
            x2 = x[c, 2]
            s0 += B[0, 0] * x0 + B[0, 1] * x1 + B[0, 2] * x2
            s1 += B[1, 0] * x0 + B[1, 1] * x1 + B[1, 2] * x2
            s2 += B[2, 0] * x0 + B[2, 1] * x1 + B[2, 2] * x2
        y[r, 0] = s0
        y[r, 1] = s1
        y[r, 2] = s2


@njit(cache=True)
def apply_fixed(ptr, cols, vals, fixed, n_own):
    """Rows and columns of the fixed DOFs (``fixed`` (n, 3) bool over the local nodes)
    zero; the diagonal entry of an own fixed DOF one (its row is x − x̄ = Δ)."""
    n = len(ptr) - 1
    for r in range(n):
        rf = fixed[r, 0] or fixed[r, 1] or fixed[r, 2]
        for q in range(ptr[r], ptr[r + 1]):
            c = cols[q]
            if not (rf or fixed[c, 0] or fixed[c, 1] or fixed[c, 2]):
                continue
            B = vals[q]
            for i in range(3):
                for j in range(3):
                    if fixed[r, i] or fixed[c, j]:
                        B[i, j] = 0.0
            if c == r and r < n_own:
                for i in range(3):
                    if fixed[r, i]:
                        B[i, i] = 1.0


def gather_cell_blocks(ptr, cols, vals, starts, size, out):
    """The upper triangles of the dense diagonal blocks out[c] (3 size × 3 size) of the
    node rows starts[c] ... starts[c] + size (one size group), from the blocks whose
    column is in the same range, symmetrised (:func:`add_cell_blocks` on zeroed upper
    triangles; the strict lower triangle is not touched). Returns whether every entry
    gathered is finite."""
    _zero_upper(out)
    return add_cell_blocks(ptr, cols, vals, starts, size, out)


@njit(cache=True)
def _zero_upper(out):
    m = out.shape[1]
    for c in range(out.shape[0]):
        for i in range(m):
            for j in range(i, m):
                out[c, i, j] = 0.0


@njit(cache=True)
def add_cell_blocks(ptr, cols, vals, starts, size, out):
    """Add the blocks of the rows starts[c] ... starts[c] + size whose column is in the
    same range into the upper triangle of out[c], symmetrised: U[a, b] += (B_ab +
    B_baᵀ)/2 (each half added as it comes: 0.5 a + 0.5 b is 0.5 (a + b) exactly).
    Returns whether every entry is finite."""
    finite = True
    for c in range(len(starts)):
        s = starts[c]
        U = out[c]
        for a in range(size):
            r = s + a
            for q in range(ptr[r], ptr[r + 1]):
                b = cols[q] - s
                if b < 0 or b >= size:
                    continue
                B = vals[q]
                for i in range(3):
                    for j in range(3):
                        v = B[i, j]
                        if not np.isfinite(v):
                            finite = False
                        I = 3 * a + i
                        J = 3 * b + j
                        if I == J:
                            U[I, I] += v
                        elif J > I:
                            U[I, J] += 0.5 * v
                        else:
                            U[J, I] += 0.5 * v
    return finite


@njit(cache=True)
def restrict(Q, cell, x, out):
    """out[cell[a]] += Q_aᵀ x_a over the nodes a (out zeroed by the caller)."""
    k = Q.shape[2]
    for a in range(len(cell)):
        c = cell[a]
        for m in range(k):
            out[c, m] += Q[a, 0, m] * x[a, 0] + Q[a, 1, m] * x[a, 1] + Q[a, 2, m] * x[a, 2]


@njit(cache=True)
def prolong_add(Q, cell, z, y):
    """y_a += Q_a z[cell[a]] over the nodes a."""
    k = Q.shape[2]
    for a in range(len(cell)):
        c = cell[a]
        for i in range(3):
            s = 0.0
            for m in range(k):
                s += Q[a, i, m] * z[c, m]
            y[a, i] += s


@njit(cache=True)
def galerkin_blocks(ptr, cols, vals, Q, cell, cptr, ccols, out):
    """Σ over the blocks (r, c) of Q_rᵀ A_rc Q_c into the coarse block of (cell[r],
    cell[c]) (its position in the coarse structure (cptr, ccols) over coarse cells),
    ``out`` (coarse nnz, k, k); Q (n, 3, k) the prolongation's rows of each node. Nodes
    with cell < 0 are skipped. Per row and column cell, the blocks A_rc Q_c are summed
    first (3 x k), then multiplied by Q_rᵀ once."""
    k = Q.shape[2]
    W = np.zeros((3, k))
    for r in range(len(ptr) - 1):
        cr = cell[r]
        if cr < 0:
            continue
        q = ptr[r]
        end = ptr[r + 1]
        while q < end:
            cc = cell[cols[q]]
            if cc < 0:
                q += 1
                continue
            W[:] = 0.0
            # the run of columns in the same cell (a cell's nodes are contiguous)
            while q < end and cell[cols[q]] == cc:
                c = cols[q]
                B = vals[q]
                for i in range(3):
                    for m in range(k):
                        W[i, m] += B[i, 0] * Q[c, 0, m] + B[i, 1] * Q[c, 1, m] + B[i, 2] * Q[c, 2, m]
                q += 1
            at = find(ccols, cptr[cr], cptr[cr + 1], cc)
            if at < 0:
                continue
            C = out[at]
            for a in range(k):
                for b in range(k):
                    C[a, b] += Q[r, 0, a] * W[0, b] + Q[r, 1, a] * W[1, b] + Q[r, 2, a] * W[2, b]


def scalar_csr(pat: BlockPattern, vals: np.ndarray, rows: int, col_dof) -> tuple:
    """The first ``rows`` block rows as scalar CSR (indptr, columns, values), the blocks
    (k × k: ``vals`` (nnz, k, k)) expanded, column node c's DOFs ``col_dof[c] + j``: what a
    PETSc AIJ matrix takes."""
    k = vals.shape[1]
    deg = np.diff(pat.ptr[:rows + 1])
    indptr = np.zeros(k * rows + 1, np.int64)
    np.cumsum(np.repeat(k * deg, k), out=indptr[1:])
    cols = np.empty(indptr[-1], np.int64)
    out = np.empty(indptr[-1])
    _to_scalar(pat.ptr, pat.cols, vals, rows, np.asarray(col_dof, np.int64), indptr, cols, out)
    return indptr, cols, out


@njit(cache=True)
def _to_scalar(ptr, bcols, vals, rows, col_dof, indptr, cols, out):
    k = vals.shape[1]
    for r in range(rows):
        deg = ptr[r + 1] - ptr[r]
        for i in range(k):
            p = indptr[k * r + i]
            for t in range(deg):
                q = ptr[r] + t
                base = col_dof[bcols[q]]
                for j in range(k):
                    cols[p + k * t + j] = base + j
                    out[p + k * t + j] = vals[q, i, j]


@njit(cache=True)
def block_to_scalar_values(ptr, vals, out):
    """The values of :func:`scalar_csr` (every row) again, into ``out``, for the same
    structure: a matrix refilled in place."""
    k = vals.shape[1]
    p = 0
    for r in range(len(ptr) - 1):
        deg = ptr[r + 1] - ptr[r]
        for i in range(k):
            for t in range(deg):
                q = ptr[r] + t
                for j in range(k):
                    out[p] = vals[q, i, j]
                    p += 1

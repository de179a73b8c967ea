"""The block-sparse tangent's structure and kernels against dense references."""
import numpy as np
import pytest

from hpccell import assembly as asm


def _random_elements(rng, n, m, k):
    return np.array([rng.choice(n, size=k, replace=False) for _ in range(m)], np.int64)


def _dense(pat, vals):
    A = np.zeros((3 * pat.n, 3 * pat.n))
    for r in range(pat.n):
        for q in range(pat.ptr[r], pat.ptr[r + 1]):
            c = pat.cols[q]
            A[3 * r:3 * r + 3, 3 * c:3 * c + 3] += vals[q]
    return A


def _filled(pat, rng, symmetric=False):
    vals = rng.standard_normal((pat.nnz, 3, 3))
    if symmetric:  # block (c, r) = block (r, c)ᵀ
        for r in range(pat.n):
            for q in range(pat.ptr[r], pat.ptr[r + 1]):
                c = pat.cols[q]
                if c < r:
                    t = asm.find(pat.cols, pat.ptr[c], pat.ptr[c + 1], r)
                    vals[q] = vals[t].T
                elif c == r:
                    vals[q] = 0.5 * (vals[q] + vals[q].T)
    return vals


def test_union_holds_exactly_the_couplings_sorted_with_the_diagonal():
    rng = np.random.default_rng(1)
    n = 40
    tets, pairs = _random_elements(rng, n, 30, 4), _random_elements(rng, n, 12, 2)
    pat, pos = asm.union(n, [tets, pairs])
    want = {(r, r) for r in range(n)}
    for e in list(tets) + list(pairs):
        want |= {(int(a), int(b)) for a in e for b in e}
    got = {(r, int(c)) for r in range(n) for c in pat.cols[pat.ptr[r]:pat.ptr[r + 1]]}
    assert got == want
    for r in range(n):
        row = pat.cols[pat.ptr[r]:pat.ptr[r + 1]]
        assert np.all(np.diff(row) > 0)
        assert pat.cols[pat.diag[r]] == r
    assert len(pos) == 0


def test_union_with_a_base_keeps_every_base_block_at_a_known_position():
    rng = np.random.default_rng(2)
    n = 50
    base, _ = asm.union(n, [_random_elements(rng, n, 40, 4)])
    extra = _random_elements(rng, n, 15, 5)
    pat, pos = asm.union(n, [extra], base)
    assert len(pos) == base.nnz
    for r in range(n):
        for b in range(base.ptr[r], base.ptr[r + 1]):
            assert pat.ptr[r] <= pos[b] < pat.ptr[r + 1]
            assert pat.cols[pos[b]] == base.cols[b]


def test_block_map_points_at_each_element_block_and_refuses_outsiders():
    rng = np.random.default_rng(3)
    n = 30
    el = _random_elements(rng, n, 20, 4)
    pat, _ = asm.union(n, [el])
    bmap = pat.block_map(el)
    for e in range(len(el)):
        for p in range(4):
            for q in range(4):
                at = bmap[e, 4 * p + q]
                assert pat.ptr[el[e, p]] <= at < pat.ptr[el[e, p] + 1] and pat.cols[at] == el[e, q]
    far = np.array([[0, 1]])
    if asm.find(pat.cols, pat.ptr[0], pat.ptr[1], 1) < 0:
        with pytest.raises(ValueError, match="outside"):
            pat.block_map(far)


def test_add_element_through_a_map_and_a_remap_equals_the_dense_sum():
    from numba import njit

    @njit
    def scatter(vals, bmap, remap, Ks):
        for e in range(len(Ks)):
            asm.add_element(vals, bmap, e, remap, Ks[e], 4)

    rng = np.random.default_rng(4)
    n = 25
    el = _random_elements(rng, n, 10, 4)
    base, _ = asm.union(n, [el])
    pat, pos = asm.union(n, [_random_elements(rng, n, 6, 3)], base)
    Ks = rng.standard_normal((len(el), 12, 12))
    vals = np.zeros((pat.nnz, 3, 3))
    scatter(vals, base.block_map(el), pos.astype(np.int64), Ks)
    want = np.zeros((3 * n, 3 * n))
    for e in range(len(el)):
        dofs = (3 * el[e][:, None] + np.arange(3)).ravel()
        want[np.ix_(dofs, dofs)] += Ks[e]
    np.testing.assert_allclose(_dense(pat, vals), want, atol=1e-14)


def test_matvec_is_the_dense_product():
    rng = np.random.default_rng(5)
    n = 35
    pat, _ = asm.union(n, [_random_elements(rng, n, 25, 4)])
    vals = _filled(pat, rng)
    x = rng.standard_normal((n, 3))
    y = np.empty((n, 3))
    asm.matvec(pat.ptr, pat.cols, vals, x, y)
    np.testing.assert_allclose(y.ravel(), _dense(pat, vals) @ x.ravel(), rtol=1e-13, atol=1e-13)


def test_apply_fixed_zeroes_rows_and_columns_and_puts_one_on_own_diagonals():
    rng = np.random.default_rng(6)
    n, n_own = 20, 15
    pat, _ = asm.union(n, [_random_elements(rng, n, 15, 4)])
    vals = _filled(pat, rng)
    fixed = rng.random((n, 3)) < 0.2
    A = _dense(pat, vals)
    asm.apply_fixed(pat.ptr, pat.cols, vals, fixed, n_own)
    B = _dense(pat, vals)
    f = fixed.ravel()
    want = A.copy()
    want[f, :] = 0.0
    want[:, f] = 0.0
    own_fixed = np.flatnonzero(f[:3 * n_own])
    want[own_fixed, own_fixed] = 1.0
    np.testing.assert_array_equal(B, want)


def test_gather_cell_blocks_symmetrises_each_cells_diagonal_block():
    rng = np.random.default_rng(7)
    n, size = 24, 6
    el = [np.concatenate([_random_elements(rng, size, 8, 4) + s for s in range(0, n, size)]),
          _random_elements(rng, n, 5, 2)]
    pat, _ = asm.union(n, el)
    vals = _filled(pat, rng)
    A = _dense(pat, vals)
    starts = np.arange(0, n, size, dtype=np.int64)
    out = np.full((len(starts), 3 * size, 3 * size), np.nan)
    assert asm.gather_cell_blocks(pat.ptr, pat.cols, vals, starts, size, out)
    for c, s in enumerate(starts):
        D = A[3 * s:3 * (s + size), 3 * s:3 * (s + size)]
        S = 0.5 * (D + D.T)
        np.testing.assert_allclose(np.triu(out[c]), np.triu(S), atol=1e-14)


def test_galerkin_blocks_is_the_coarse_product():
    rng = np.random.default_rng(8)
    n, size, k = 24, 4, 6
    cells = np.repeat(np.arange(n // size), size)
    el = [np.concatenate([_random_elements(rng, size, 6, 3) + s for s in range(0, n, size)]),
          _random_elements(rng, n, 8, 2)]
    pat, _ = asm.union(n, el)
    vals = _filled(pat, rng)
    Q = rng.standard_normal((n, 3, k))
    nc = n // size
    cptr = np.arange(0, nc * nc + 1, nc, dtype=np.int64)  # a full coarse structure
    ccols = np.tile(np.arange(nc, dtype=np.int32), nc)
    out = np.zeros((nc * nc, k, k))
    asm.galerkin_blocks(pat.ptr, pat.cols, vals, Q, cells.astype(np.int64), cptr, ccols, out)
    P = np.zeros((3 * n, k * nc))
    for a in range(n):
        P[3 * a:3 * a + 3, k * cells[a]:k * cells[a] + k] = Q[a]
    want = P.T @ _dense(pat, vals) @ P
    got = np.zeros_like(want)
    for c in range(nc):
        for d in range(nc):
            got[k * c:k * c + k, k * d:k * d + k] = out[c * nc + d]
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_scalar_csr_is_the_dense_rows_with_global_columns():
    rng = np.random.default_rng(9)
    n = 12
    pat, _ = asm.union(n, [_random_elements(rng, n, 8, 3)])
    vals = _filled(pat, rng)
    col_dof = 3 * (np.arange(n) + 100)
    indptr, cols, v = asm.scalar_csr(pat, vals, 8, col_dof)
    A = _dense(pat, vals)
    for row in range(24):
        for t in range(indptr[row], indptr[row + 1]):
            c = (cols[t] - 300)
            assert v[t] == A[row, c]


def test_packed_cholesky_solves_each_block_to_single_precision():
    from hpccell import packed
    rng = np.random.default_rng(10)
    k, m = 5, 21
    M = rng.standard_normal((k, m, m))
    B = np.einsum("kij,klj->kil", M, M) + m * np.eye(m)
    out = np.empty((k, packed.packed_size(m)), np.float32)
    ok = np.empty(k, np.bool_)
    packed.cholesky_packed(B, out, ok)
    assert ok.all()
    x = rng.standard_normal(k * m)
    y = np.empty_like(x)
    packed.cholesky_solve_packed(out, m, np.arange(0, k * m, m, dtype=np.int64), x, y)
    for c in range(k):
        want = np.linalg.solve(B[c], x[c * m:(c + 1) * m])
        np.testing.assert_allclose(y[c * m:(c + 1) * m], want, rtol=2e-5)
    B[2, 3, 3] = -1.0  # not positive definite: reported
    packed.cholesky_packed(B, out, ok)
    assert not ok[2] and ok[[0, 1, 3, 4]].all()

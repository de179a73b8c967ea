"""The cluster's linear solver (hpccell.cellpc, hpccell.coarse) and the positive
semi-definite tangents it preconditions with: the analytic projection of the elastic
stress derivative, the contact's Gauss-Newton part, adhesion's central-force part; the
cell blocks, the rigid modes, the coarse level, the block operator, the truncated CG."""
import numpy as np
import pytest
from petsc4py import PETSc

from hpccell import assembly as asm
from hpccell import coarse
from hpccell import mesh as M
from hpccell.cellpc import CellBlockSolver, CellLayout, TruncatedCG
from hpccell.physics.adhesion import Adhesion
from hpccell.physics.elastic import NeoHookeanGrowth, reference_gradients
from tests.test_contact import contact_of, pressed_pair
from tests.test_terms import _tangent_matrix

LAM, MU = 40.3, 4.48


def _dense(term, n_nodes, x, psd):
    K = _tangent_matrix(term, x, psd=psd).toarray()
    assert K.shape == (3 * n_nodes, 3 * n_nodes)
    return K


def _blocks_of(K):
    """K (dense, 3n × 3n) as a block structure holding its nonzero 3x3 blocks and their
    values."""
    n = len(K) // 3
    B = K.reshape(n, 3, n, 3).transpose(0, 2, 1, 3)
    r, c = np.nonzero(np.abs(B).sum(axis=(2, 3)) > 0)
    pat, _ = asm.union(n, [np.column_stack([r, c])])
    vals = np.zeros((pat.nnz, 3, 3))
    for a in range(n):
        for q in range(pat.ptr[a], pat.ptr[a + 1]):
            vals[q] = B[a, pat.cols[q]]
    return pat, vals


def _projected_reference(x, X, g):
    """V_g Dᵀ 𝔸⁺ D with 𝔸 = ∂P/∂F_d assembled as a 9 × 9 matrix and clamped by eigh."""
    G, vol = reference_gradients(X, np.array([[0, 1, 2, 3]]))
    Gd = G[0] / g
    F = x.T @ Gd
    J = np.linalg.det(F)
    Fi = np.linalg.inv(F)
    A = MU * np.eye(9)
    for i in range(3):
        for K in range(3):
            for j in range(3):
                for L in range(3):
                    A[3 * i + K, 3 * j + L] += (MU - LAM * np.log(J)) * Fi[K, j] * Fi[L, i] + LAM * Fi[K, i] * Fi[L, j]
    w, Q = np.linalg.eigh(A)
    D = np.zeros((9, 12))
    for a in range(4):
        for i in range(3):
            D[3 * i:3 * i + 3, 3 * a + i] = Gd[a]
    return vol[0] * g ** 3 * D.T @ ((Q * np.maximum(w, 0.0)) @ Q.T) @ D, w.min()


def test_the_analytic_projection_of_the_elastic_tangent_is_the_numeric_one():
    X = M.ellipsoid_mesh((2.8, 2.8, 2.8), 1, 1).nodes[[0, 5, 9, 12]]
    rng = np.random.default_rng(3)
    seen_negative = 0
    for _ in range(200):
        x = X @ (np.eye(3) + 0.3 * rng.standard_normal((3, 3))).T
        g = 1.0 + 0.1 * rng.random()
        if np.linalg.det(x[1:] - x[0]) * np.linalg.det(X[1:] - X[0]) <= 0:
            continue
        term = NeoHookeanGrowth(X, np.array([[0, 1, 2, 3]]), LAM, MU)
        term.set_growth(np.array([g]))
        K_psd = _dense(term, 4, x, psd=True)
        ref, wmin = _projected_reference(x, X, g)
        seen_negative += wmin < 0
        assert np.abs(K_psd - ref).max() <= 1e-12 * np.abs(ref).max()
        if wmin >= 0:  # nothing to clamp: the exact tangent
            assert np.allclose(K_psd, _dense(term, 4, x, psd=False), rtol=0, atol=1e-12 * np.abs(ref).max())
    assert seen_negative > 20  # the random states do include indefinite ones


def test_a_compressed_growing_cell_is_indefinite_and_its_projection_is_not():
    """A cell left at its reference shape while g grows by 2 % (the first guess of a step
    that lags the growth): its exact tangent has negative eigenvalues (rotations under
    compression), the projected one none, and both agree on a stress-free state."""
    m = M.ellipsoid_mesh((2.8, 2.8, 2.8), 1, 1)
    term = NeoHookeanGrowth(m.nodes, m.tets, LAM, MU)
    term.set_growth(np.full(len(m.tets), 1.02))
    w_exact = np.linalg.eigvalsh(_dense(term, m.n_nodes, m.nodes, psd=False))
    w_psd = np.linalg.eigvalsh(_dense(term, m.n_nodes, m.nodes, psd=True))
    assert w_exact.min() < -1e-3 * w_exact.max()
    assert w_psd.min() > -1e-12 * w_psd.max()
    term.set_growth(np.ones(len(m.tets)))
    rot = np.linalg.qr(np.random.default_rng(1).standard_normal((3, 3)))[0]
    rot *= np.sign(np.linalg.det(rot))
    x = m.nodes @ rot.T
    assert np.allclose(_dense(term, m.n_nodes, x, psd=True), _dense(term, m.n_nodes, x, psd=False), atol=1e-9)


def test_contact_and_adhesion_psd_tangents_are_positive_semi_definite():
    st = pressed_pair()
    x = st.x + 0.01 * np.random.default_rng(5).standard_normal(st.x.shape)
    t = contact_of(st, (0, 1))
    assert (t.penetration(x) > 0).sum() >= 3
    K = _dense(t, st.n_nodes, x, psd=True)
    w = np.linalg.eigvalsh(0.5 * (K + K.T))
    assert w.min() > -1e-10 * w.max() and w.max() > 0
    ta = st.tris[st.tri_ptr[0]:st.tri_ptr[1]]
    tb = st.tris[st.tri_ptr[1]:st.tri_ptr[2]]
    ca, cb = x[ta].mean(axis=1), x[tb].mean(axis=1)
    i, j = np.nonzero(np.linalg.norm(ca[:, None] - cb[None], axis=2) < 1.0)  # pairs inside δ₀ and its ramp
    assert len(i) > 10
    a = Adhesion(ta[i], tb[j], 0.5, 1.0, 0.3)
    Ka = _dense(a, st.n_nodes, x, psd=True)
    wa = np.linalg.eigvalsh(Ka)
    assert wa.max() > 0 and wa.min() > -1e-10 * wa.max()


def test_rigid_modes_are_orthonormal_per_cell_and_null_for_elasticity():
    m = M.ellipsoid_mesh((2.8, 2.4, 2.0), 1, 1)
    x = np.concatenate([m.nodes, m.nodes + 7.0])
    ptr = np.array([0, m.n_nodes, 2 * m.n_nodes])
    R = coarse.rigid_modes(x, ptr).reshape(len(x) * 3, 6)
    n = 3 * m.n_nodes
    assert np.allclose(R[:n].T @ R[:n], np.eye(6)) and np.allclose(R[n:].T @ R[n:], np.eye(6))
    term = NeoHookeanGrowth(m.nodes, m.tets, LAM, MU)
    K = _dense(term, m.n_nodes, m.nodes, psd=False)  # stress-free: rigid motions cost nothing
    assert np.abs(K @ R[:n]).max() < 1e-9 * np.abs(K).max()


def _petsc_matrix(K):
    A = PETSc.Mat().createAIJ(size=K.shape, comm=PETSc.COMM_SELF)
    A.setUp()
    r, c = np.nonzero(K)
    for i, j in zip(r, c):
        A.setValue(i, j, K[i, j])
    A.assemble()
    return A


def _ksp(A, pc_type="jacobi", krylov=None):
    ksp = PETSc.KSP().create(comm=PETSc.COMM_SELF)
    ksp.setOperators(A)
    krylov = krylov or TruncatedCG()
    ksp.setType(PETSc.KSP.Type.PYTHON)
    ksp.setPythonContext(krylov)
    ksp.getPC().setType(pc_type)
    ksp.setTolerances(rtol=1e-12, atol=0.0, max_it=500)
    return ksp, krylov


class _Vec:
    """The array a cell-block solve reads and writes (what a PETSc Vec's getArray gives)."""

    def __init__(self, a):
        self.a = a

    def getArray(self, readonly=False):
        return self.a


def _apply_cell_blocks(K, node_ptr, rng, held=None):
    """The cell-block solver set up on the matrix K (cells by node_ptr, ``held`` a mask
    of cells with prescribed DOFs) and applied to a random b: (blocks, b, y)."""
    pat, vals = _blocks_of(K)
    blocks = CellBlockSolver(CellLayout(node_ptr, held))
    blocks.setup(pat, vals)
    b = rng.standard_normal(len(K))
    y = np.zeros(len(K))
    blocks.apply(b, y)
    return blocks, _Vec(b), _Vec(y)


def test_cell_blocks_invert_each_cells_diagonal_block():
    rng = np.random.default_rng(0)
    sizes = [6, 9, 6]
    n = sum(sizes)
    K = 0.1 * rng.standard_normal((n, n))
    K = K + K.T
    ptr = np.concatenate([[0], np.cumsum(sizes)]) // 3
    for c in range(3):
        s, e = 3 * ptr[c], 3 * ptr[c + 1]
        B = rng.standard_normal((e - s, e - s))
        K[s:e, s:e] = B @ B.T + (e - s) * np.eye(e - s)
    blocks, b, y = _apply_cell_blocks(K, ptr, rng)
    for c in range(3):
        s, e = 3 * ptr[c], 3 * ptr[c + 1]
        assert np.allclose(y.getArray()[s:e], np.linalg.solve(K[s:e, s:e], b.getArray()[s:e]))
    assert blocks.clamped == 0


def test_held_cells_blocks_are_applied_as_the_identity_and_the_others_as_before():
    """A local solve's held cells (every DOF prescribed: identity rows) are not
    factorised: their rows of y are those of b; the other cells' are what they are
    without the mask, bit for bit."""
    rng = np.random.default_rng(3)
    sizes = [6, 9, 6]
    n = sum(sizes)
    ptr = np.concatenate([[0], np.cumsum(sizes)]) // 3
    K = 0.1 * rng.standard_normal((n, n))
    K = K + K.T
    for c in range(3):
        s, e = 3 * ptr[c], 3 * ptr[c + 1]
        B = rng.standard_normal((e - s, e - s))
        K[s:e, s:e] = B @ B.T + (e - s) * np.eye(e - s)
    s1, e1 = 3 * ptr[1], 3 * ptr[2]
    K[s1:e1, :] = 0.0
    K[:, s1:e1] = 0.0
    K[s1:e1, s1:e1] = np.eye(e1 - s1)  # cell 1 held, as the Dirichlet rows make it
    _, b, y = _apply_cell_blocks(K, ptr, np.random.default_rng(5), held=np.array([False, True, False]))
    _, b0, y0 = _apply_cell_blocks(K, ptr, np.random.default_rng(5))
    assert np.array_equal(b.getArray(), b0.getArray())
    assert np.array_equal(y.getArray()[s1:e1], b.getArray()[s1:e1])
    keep = np.r_[0:s1, e1:n]
    assert np.array_equal(y.getArray()[keep], y0.getArray()[keep])
    assert [(m, i.tolist()) for m, i in CellLayout(ptr, np.array([False, True, False])).groups] == [(2, [0, 2])]


def test_cell_blocks_symmetrise_and_clamp_indefinite_blocks():
    """A block is used as (B + Bᵀ)/2 (gathered into its upper triangle), and one that is
    not positive definite is replaced by V|Λ|Vᵀ and counted."""
    rng = np.random.default_rng(4)
    sizes = [9, 6]
    n = sum(sizes)
    K = np.zeros((n, n))
    S = rng.standard_normal((9, 9))
    S = S @ S.T + 9 * np.eye(9)
    N = rng.standard_normal((9, 9))
    K[:9, :9] = S + (N - N.T)  # SPD part plus an antisymmetric one
    M = rng.standard_normal((6, 6))
    M = M + M.T  # symmetric indefinite
    w, V = np.linalg.eigh(M)
    assert (w < 0).any() and (w > 0).any()
    K[9:, 9:] = M
    blocks, b, y = _apply_cell_blocks(K, np.array([0, 3, 5]), rng)
    ya, ba = y.getArray(), b.getArray()
    np.testing.assert_allclose(ya[:9], np.linalg.solve(S, ba[:9]), rtol=1e-5)
    clamp = (V * np.maximum(np.abs(w), 1e-8 * np.abs(w).max())) @ V.T
    np.testing.assert_allclose(ya[9:], np.linalg.solve(clamp, ba[9:]), rtol=1e-5)
    assert blocks.clamped == 1


def test_truncated_cg_solves_spd_systems_and_stops_on_negative_curvature():
    rng = np.random.default_rng(1)
    n = 30
    Q = np.linalg.qr(rng.standard_normal((n, n)))[0]
    b_np = rng.standard_normal(n)
    # positive definite: the solution
    K = (Q * np.linspace(1.0, 50.0, n)) @ Q.T
    ksp, kr = _ksp(_petsc_matrix(K))
    b = PETSc.Vec().createWithArray(b_np.copy(), comm=PETSc.COMM_SELF)
    y = b.duplicate()
    ksp.solve(b, y)
    assert np.allclose(y.getArray(), np.linalg.solve(K, b_np), rtol=1e-8)
    assert ksp.getConvergedReason() > 0 and kr.exits["converged"] == 1
    # indefinite: a descent direction (bᵀy > 0), where the curvature turned negative
    K2 = (Q * np.linspace(-5.0, 50.0, n)) @ Q.T
    kr2 = TruncatedCG()
    ksp2, _ = _ksp(_petsc_matrix(K2), krylov=kr2)
    ksp2.solve(b, y)
    assert b.dot(y) > 0 and kr2.exits["negative_curvature"] == 1
    assert ksp2.getConvergedReason() == PETSc.KSP.ConvergedReason.CONVERGED_CG_NEG_CURVE


@pytest.mark.parametrize("fallback", [True, False])
def test_truncated_cg_falls_back_to_the_preconditioner_matrix_on_negative_curvature(fallback):
    """With an indefinite Newton matrix and a positive definite preconditioning matrix,
    the step is the preconditioning matrix's (projected Newton) solution."""
    rng = np.random.default_rng(2)
    n = 24
    Q = np.linalg.qr(rng.standard_normal((n, n)))[0]
    K = (Q * np.linspace(-3.0, 20.0, n)) @ Q.T
    P = (Q * np.linspace(0.5, 20.0, n)) @ Q.T
    ksp = PETSc.KSP().create(comm=PETSc.COMM_SELF)
    ksp.setOperators(_petsc_matrix(K), _petsc_matrix(P))
    kr = TruncatedCG(fallback=fallback)
    ksp.setType(PETSc.KSP.Type.PYTHON)
    ksp.setPythonContext(kr)
    ksp.getPC().setType("jacobi")
    ksp.setTolerances(rtol=1e-12, atol=0.0, max_it=500)
    b_np = rng.standard_normal(n)
    b = PETSc.Vec().createWithArray(b_np.copy(), comm=PETSc.COMM_SELF)
    y = b.duplicate()
    ksp.solve(b, y)
    assert b.dot(y) > 0
    if fallback:
        assert kr.exits["projected"] == 1
        assert np.allclose(y.getArray(), np.linalg.solve(P, b_np), rtol=1e-8)
    else:
        assert kr.exits["negative_curvature"] == 1 and kr.exits["projected"] == 0


def test_constrained_dofs_stay_exactly_where_the_two_level_solver_is_told():
    """The identity rows of the constrained DOFs are solved exactly, not to the Krylov
    tolerance: else they drift off x̄ by round-off, and the reaction forces' work along
    the drift stalls the line search at a rank-dependent residual (two_cells on 2 ranks
    took 20 instead of 16 Newton iterations at its second step)."""
    from mpi4py import MPI
    from hpccell.scene import load_scene
    from hpccell.twocells import TwoCellRun
    sc = load_scene("two_cells", ["loading.steps=6", "loading.duration=12.0", "output.every=0"])
    run = TwoCellRun(sc, MPI.COMM_SELF)
    try:
        assert run.solver.cells is not None and run.solver.ew  # the two-level solver, inexact Newton
        run.run(writers=False)
        pb = run.problem
        assert len(pb.fixed_dofs) > 0
        x = run.store.x.reshape(-1)
        assert np.array_equal(x[pb.fixed_dofs], pb.fixed_values)
    finally:
        run.destroy()


def test_the_two_level_preconditioner_is_set_up_once_per_jacobian(monkeypatch):
    """The two-level preconditioner is set up once per Jacobian (PETSc asks for it when
    the shell operators' state changed, and only then): a state raised elsewhere, e.g.
    by reading a matrix, would set it up again at every apply."""
    from mpi4py import MPI
    from hpccell.cellpc import TwoLevelPC
    from hpccell.scene import load_scene
    from hpccell.twocells import TwoCellRun
    calls = []
    setup = TwoLevelPC.setUp
    monkeypatch.setattr(TwoLevelPC, "setUp", lambda self, pc: (calls.append(1), setup(self, pc)))
    sc = load_scene("two_cells", ["loading.steps=3", "loading.duration=6.0", "output.every=0"])
    run = TwoCellRun(sc, MPI.COMM_SELF)
    try:
        assert run.solver.system.kind == "two-level" and run.solver.system.P_op is not None
        run.run(writers=False)
        jacobians = run.problem.counts["elastic"]["tangent"] // 2  # the exact and the projected tangent
        assert jacobians > 3
        assert len(calls) == jacobians
    finally:
        run.destroy()


def test_coarse_solver_defaults_follow_the_size_and_yield_to_the_user():
    """The coarse factorisation's defaults (PETSc's Cholesky for small coarse problems,
    MUMPS beyond) are set per KSP, a later one replaces an earlier default (a cluster
    that grew past COARSE_NATIVE_MAX gets MUMPS), an option the user gave is never
    touched, and the owner's release leaves the database as it found it."""
    from hpccell.petsc import PETSc, OptionDefaults
    pre = "hpccell_test_coarse_"
    opts = PETSc.Options(pre)
    mine = OptionDefaults()
    try:
        mine.set(pre, {"pc_factor_mat_solver_type": "petsc", "pc_factor_mat_ordering_type": "nd"})
        assert opts.getString("pc_factor_mat_solver_type") == "petsc"
        assert opts.getString("pc_factor_mat_ordering_type") == "nd"
        mine.set(pre, {"pc_factor_mat_solver_type": "mumps", "pc_factor_mat_ordering_type": None})
        assert opts.getString("pc_factor_mat_solver_type") == "mumps"
        assert not opts.hasName("pc_factor_mat_ordering_type")
        opts["pc_type"] = "lu"  # the user's
        mine.set(pre, {"pc_type": "cholesky"})
        assert opts.getString("pc_type") == "lu"
        # a second live owner of the same default keeps it until both are gone
        other = OptionDefaults()
        other.set(pre, {"pc_factor_mat_solver_type": "mumps"})
        mine.release()
        assert opts.getString("pc_factor_mat_solver_type") == "mumps"
        other.release()
        assert not opts.hasName("pc_factor_mat_solver_type")
        assert opts.getString("pc_type") == "lu"  # still the user's
        assert not any(n.startswith(pre) for n in OptionDefaults.held())
    finally:
        for name in ("pc_factor_mat_solver_type", "pc_factor_mat_ordering_type", "pc_type"):
            if opts.hasName(name):
                opts.delValue(name)


@pytest.mark.parametrize("solver", ["two_level", "direct"])
def test_a_destroyed_solver_leaves_no_option_in_the_global_database(solver):
    """The defaults a run's solvers put into PETSc's options database (the line search,
    MUMPS' ICNTLs, the coarse solver) are gone once the run is destroyed, whichever
    linear solver it used: the database holds what it held before."""
    from mpi4py import MPI
    from hpccell.petsc import OptionDefaults
    from hpccell.scene import load_scene
    from hpccell.twocells import TwoCellRun
    opts = PETSc.Options()
    before = opts.getAll()
    sets = ["loading.steps=2", "loading.duration=4.0", "output.every=0"]
    user = {"ksp_type": "preonly", "pc_type": "cholesky"} if solver == "direct" else {}  # docs/solvers.md
    for k, v in user.items():
        opts[k] = v
    try:
        run = TwoCellRun(load_scene("two_cells", sets), MPI.COMM_SELF)
        try:
            run.run(writers=False)
            during = set(opts.getAll()) - set(before)
            assert during & OptionDefaults.held()  # it did put defaults there
        finally:
            run.destroy()
        after = opts.getAll()
        assert {k: after.pop(k) for k in user} == user  # the user's options stay
        assert after == before
        assert not OptionDefaults.held()
    finally:
        for k in user:
            if opts.hasName(k) and k not in before:
                opts.delValue(k)


def test_no_parallel_object_is_left_to_petscs_deferred_destruction():
    """Objects a run drops must be destroyed, not left to petsc4py's deferred list
    (which only a collective clean-up empties; it grew by five Vecs and two Mats per
    pattern rebuild, 2.8 GB per rank at 300 cells): the truncated CG destroys its work
    vectors when its KSP is reset, and an assembled matrix its Mat."""
    from mpi4py import MPI
    from hpccell.petsc import Layout, OwnerMatrix
    pat, _ = asm.union(4, [np.array([[0, 1], [1, 2], [2, 3]])])
    layout = Layout(MPI.COMM_SELF, 4)
    A = OwnerMatrix(layout, pat, np.arange(4))
    A.fill(np.ones((pat.nnz, 3, 3)))
    ksp = PETSc.KSP().create(comm=PETSc.COMM_SELF)
    ksp.setOperators(A.mat)
    cg = TruncatedCG()
    b = A.mat.createVecs()[0]
    work = cg._vecs(b)
    assert all(v.handle for v in work)
    cg.reset(ksp)
    assert not any(v.handle for v in work)
    ksp.destroy()
    A.destroy()
    assert not A.mat.handle


def test_the_assembled_matrix_is_the_local_blocks_and_the_block_operator_its_products():
    """On one rank: the AIJ matrix of the block values is their dense matrix, refilled
    in place; the block operator multiplies as it does."""
    from mpi4py import MPI
    from hpccell.cellpc import BlockOperator
    from hpccell.petsc import Layout, OwnerMatrix
    rng = np.random.default_rng(9)
    n = 10
    K = np.zeros((3 * n, 3 * n))
    for e in rng.choice(n, size=(12, 3)):
        d = (3 * e[:, None] + np.arange(3)).ravel()
        K[np.ix_(d, d)] += rng.standard_normal((9, 9))
    pat, vals = _blocks_of(K)
    A = OwnerMatrix(Layout(MPI.COMM_SELF, n), pat, np.arange(n))
    try:
        for scale in (1.0, 2.5):
            A.fill(scale * vals)
            ip, ix, v = A.mat.getValuesCSR()
            D = np.zeros_like(K)
            D[np.repeat(np.arange(3 * n), np.diff(ip)), ix] = v
            assert np.array_equal(D, scale * K)
        op = BlockOperator(n)
        op.set(pat, vals)
        x, y = A.mat.createVecs()
        x.getArray()[:] = rng.standard_normal(3 * n)
        op.mult(x, y)
        np.testing.assert_allclose(y.getArray(), K @ x.getArray(), rtol=1e-13, atol=1e-12)
    finally:
        A.destroy()


def test_coarse_defaults_by_the_coarse_size():
    """PETSc's Cholesky up to COARSE_NATIVE_MAX coarse unknowns (or where PETSc has no
    MUMPS), MUMPS up to COARSE_DIRECT_MAX, GAMG beyond; each regime takes back the
    options of the others (a value None), so a cluster that grows changes regime."""
    small = coarse.coarse_defaults(coarse.COARSE_NATIVE_MAX, True)
    mid = coarse.coarse_defaults(coarse.COARSE_NATIVE_MAX + 6, True)
    large = coarse.coarse_defaults(coarse.COARSE_DIRECT_MAX + 6, True)
    assert small["pc_type"] == mid["pc_type"] == "cholesky" and large["pc_type"] == "gamg"
    assert small["pc_factor_mat_solver_type"] == "petsc" and mid["pc_factor_mat_solver_type"] == "mumps"
    assert coarse.coarse_defaults(coarse.COARSE_NATIVE_MAX + 6, False)["pc_factor_mat_solver_type"] == "petsc"
    assert large["pc_factor_mat_solver_type"] is None and large["pc_factor_mat_ordering_type"] is None
    assert set(small) == set(mid) == set(large)


#: the 27-cell lattice 5 % apart: the cells' adhesion acts across the gaps, and no contact
#: during its 3 steps, so that its equilibria are unique. Pressed together (spacing 1),
#: the cells' contact has several equilibria close to each other (two converged states
#: 0.0055 µm apart after one step, with an energy barrier between them: where a
#: penetrating point's closest triangle changes inside the other cell, the contact force
#: turns and the energy has a kink), and the linear solver's path picks one: a GAMG
#: coarse level's end state there lies up to 0.15 µm from the factorised one's after 3
#: steps (docs/notebook/2026-12-25-one-contact.md)
APART = ["lattice.n=3", "lattice.spacing=1.05", "loading.steps=3", "loading.duration=3.0", "output.every=0"]


def test_a_gamg_coarse_level_gives_the_factorised_ones_solution(monkeypatch):
    """The 27-cell lattice (3 steps) on one rank with the coarse level solved by one GAMG
    V-cycle (COARSE_DIRECT_MAX lowered to 0, as for clusters of more than 3,072 cells)
    instead of its Cholesky factorisation: GAMG was the coarse solver, the run converged
    at every step, pressed (spacing 1) and apart (APART), and apart, where the
    equilibrium is unique, the positions agree with the factorised coarse level's within
    the Newton tolerance."""
    from mpi4py import MPI
    from hpccell.lattice import LatticeRun
    from hpccell.scene import load_scene
    pressed = ["lattice.n=3", "loading.steps=3", "loading.duration=3.0", "output.every=0"]
    out, types = {}, {}
    for gamg, overrides in ((False, APART), (True, APART), ("pressed", pressed)):
        if gamg:
            monkeypatch.setattr(coarse, "COARSE_DIRECT_MAX", 0)
        run = LatticeRun(load_scene("lattice", overrides), MPI.COMM_SELF)
        try:
            recs = run.run(writers=False)
            types[gamg] = PETSc.Options().getString("coarse_pc_type")
            pos = run.gather_positions()
            out[gamg] = (np.array([r.newton_its for r in recs]), np.concatenate([pos[i] for i in sorted(pos)]),
                         sum(r.cuts for r in recs))
        finally:
            run.destroy()
    assert types == {False: "cholesky", True: "gamg", "pressed": "gamg"}
    assert all((o[0] > 0).all() and len(o[0]) == 3 for o in out.values())
    assert all(o[2] == 0 for o in out.values())  # no step cut: every solve converged
    assert np.abs(out[True][1] - out[False][1]).max() < 1e-6

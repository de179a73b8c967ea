"""The cluster's linear solver: a two-level preconditioner that knows the cells, and a
truncated conjugate gradient (docs/solvers.md#two-level).

A cluster's tangent is a sparse graph of cell blocks (129 DOFs for a 43-node cell)
coupled through contact and adhesion; each cell's rigid motions are held only by the
weak drag and by its neighbours (a condition number of about 1e7 for one-level methods).
The preconditioner has two levels (PETSc's PCMG, two levels, Galerkin coarse operator):

* **fine**: an exact solve with each cell's own diagonal block (:class:`CellBlocks`, a
  Python PC in a one-step Richardson smoother). A cell never spans ranks, so this is
  rank-local and O(DOFs per cell) per cell: the blocks are taken from the assembled
  matrix's own-rows diagonal part, factorised in batches (Cholesky; a block that is not
  positive definite is made so by clamping its eigenvalues, counted) and applied by
  forward and backward substitution;
* **coarse**: the six rigid-body modes of every cell at the current positions,
  orthonormalised per cell (:func:`rigid_modes`), the Galerkin operator PᵀAP (6
  unknowns per cell, coupled through contact and adhesion), solved
  by default redundantly on every rank with a sequential Cholesky factorisation
  (deterministic for a rank count, unlike parallel MUMPS), by one sequential GAMG V-cycle
  past ``COARSE_DIRECT_MAX`` coarse unknowns (:func:`coarse_defaults`), or by any PETSc
  solver from the options database (``-mg_coarse_pc_type ...``).

:class:`TruncatedCG` is the Krylov method (a Python KSP): preconditioned CG on the Newton
system that stops where the model turns out not to be convex along a search direction
(negative curvature: the step so far, or the preconditioned gradient), so every
direction it returns is a descent direction of the energy (the step bound,
``contact.max_step``, scales it afterwards: :mod:`hpccell.descent`). Each part stays
configurable from the options database under the solver's
prefix (``-ksp_type``, ``-pc_type``, ``-mg_levels_1_*``, ``-mg_coarse_*``); the direct
solver is ``-ksp_type preonly -pc_type cholesky``.

petsc4py is imported here and in :mod:`hpccell.solver` only (the plumbing layer).
"""
from __future__ import annotations

import ctypes

import numpy as np
from numba import njit

from hpccell.petsc import PETSc, IntType, OptionDefaults, _libpetsc, has_package
from hpccell.scene import TWO_LEVEL_MAX_DOFS

#: PCMGGalerkinType values (petscpctypes.h): PC_MG_GALERKIN_BOTH, PC_MG_GALERKIN_PMAT
_PC_MG_GALERKIN_BOTH = 0
_PC_MG_GALERKIN_PMAT = 1
#: the largest cell (DOFs) the two-level solver is the default for: its blocks are
#: factorised dense (a 43-node cell has 129 DOFs, a 163-node one 489); clusters of finer
#: cells keep the direct solver
MAX_BLOCK = TWO_LEVEL_MAX_DOFS
#: cell blocks gathered (double precision) and factorised per batch in the set-up
GATHER_CHUNK = 64
#: the default linear tolerance and iteration cap (-ksp_rtol, -ksp_max_it override)
LINEAR_RTOL = 1e-8
LINEAR_MAX_IT = 2000


# -- cell blocks -------------------------------------------------------------------------
@njit(cache=True)
def _gather_blocks(indptr, indices, data, starts, size, out):
    """The upper triangles of the dense diagonal blocks out[c] (size × size) of the rows
    starts[c] ... starts[c] + size of a CSR matrix with local column numbers (the blocks
    of one size group), symmetrised: out[c][i, j] = (B_ij + B_ji)/2 for j ≥ i, each half
    added as it comes (0.5 a + 0.5 b is 0.5 (a + b) exactly); the strict lower triangle
    is not touched. Returns whether every entry gathered is finite."""
    finite = True
    for c in range(len(starts)):
        s = starts[c]
        U = out[c]
        for i in range(size):
            for j in range(i, size):
                U[i, j] = 0.0
        for i in range(size):
            for q in range(indptr[s + i], indptr[s + i + 1]):
                col = indices[q] - s
                if 0 <= col < size:
                    v = data[q]
                    if not np.isfinite(v):
                        finite = False
                    if col == i:
                        U[i, i] += v
                    elif col > i:
                        U[i, col] += 0.5 * v
                    else:
                        U[col, i] += 0.5 * v
    return finite


class CellLayout:
    """The own cells' DOF ranges: cell c owns local DOFs [3 node_ptr[c], 3 node_ptr[c+1]).
    Shared by the solver (which updates the positions at every Jacobian) and the PCs."""

    def __init__(self, node_ptr: np.ndarray, held: np.ndarray | None = None):
        """``held``: cells whose DOFs are all prescribed (a local solve's neighbours): their
        diagonal blocks are the identity, which the cell-block PC applies as it is
        instead of factorising it."""
        self.node_ptr = np.asarray(node_ptr, dtype=np.int64)
        self.dof_ptr = 3 * self.node_ptr
        self.n_cells = len(self.node_ptr) - 1
        self.x = None  # own positions (n_own, 3) where the last Jacobian was evaluated
        sizes = np.diff(self.dof_ptr)
        solved = np.ones(self.n_cells, bool) if held is None else ~np.asarray(held, bool)
        self.groups = [(int(m), np.flatnonzero((sizes == m) & solved)) for m in np.unique(sizes[solved])]
        self.held_dofs = np.concatenate([np.arange(self.dof_ptr[c], self.dof_ptr[c + 1])
                                         for c in np.flatnonzero(~solved)]) if not solved.all() else None


@njit(cache=True, fastmath={"reassoc", "contract"})
def _cholesky_f32(B, out, ok):
    """Lower Cholesky factor of every block B[c] (its upper triangle read, by rows; B
    kept) into out[c] (single precision, lower triangle; left-looking in double precision
    in a scratch block); ok[c] False where B[c] is not positive definite (out[c] then
    undefined)."""
    k, m, _ = B.shape
    L = np.empty((m, m))
    for c in range(k):
        Bc = B[c]
        ok[c] = True
        for j in range(m):
            s = Bc[j, j]
            for q in range(j):
                s -= L[j, q] * L[j, q]
            if not s > 0.0:
                ok[c] = False
                break
            d = np.sqrt(s)
            L[j, j] = d
            inv = 1.0 / d
            for i in range(j + 1, m):
                s2 = Bc[j, i]
                for q in range(j):
                    s2 -= L[i, q] * L[j, q]
                L[i, j] = s2 * inv
        if ok[c]:
            for i in range(m):
                for j in range(i + 1):
                    out[c, i, j] = L[i, j]


@njit(cache=True, fastmath={"reassoc", "contract"})
def _cholesky_apply(L, rows_start, x, y):
    """y = (L Lᵀ)⁻¹ x block by block: cell c's rows start at rows_start[c] (size m = L's);
    forward, then backward substitution, both reading L by rows, in double precision
    whatever L's. Reassociated (SIMD) dot products: deterministic for a build,
    round-off-level different from the sequential sums."""
    k, m, _ = L.shape
    t = np.empty(m)
    for c in range(k):
        Lc = L[c]
        s0 = rows_start[c]
        for i in range(m):
            s = x[s0 + i]
            for j in range(i):
                s -= Lc[i, j] * t[j]
            t[i] = s / Lc[i, i]
        for i in range(m - 1, -1, -1):
            yi = t[i] / Lc[i, i]
            y[s0 + i] = yi
            for j in range(i):
                t[j] -= Lc[i, j] * yi


class CellBlocks:
    """Python PC: the exact solve with every own cell's diagonal block of the operator
    (batched Cholesky factors, forward and backward substitution).

    ``clamped`` counts the blocks (at the last set-up) that were not positive definite
    and were made so (|eigenvalue|, at least 1e-8 of the largest), ``setups`` the
    set-ups."""

    def __init__(self, cells: CellLayout):
        self.cells = cells
        self.factors = []  # per size group: (first rows of its cells, Cholesky factors (k, m, m))
        self._buffers = {}  # per block size: the gather buffer
        #: callable(P) -> (indptr, local columns, values) of P's own diagonal part without
        #: a copy, or None (then P.getDiagonalBlock().getValuesCSR(), a copy)
        self.source = None
        self.clamped = 0
        self.setups = 0

    def setUp(self, pc):
        """Collective: a failure on any rank (memory, a non-finite block) fails the set-up
        on every rank, so that none waits in the coarse level's collectives; the solver
        then cuts the step."""
        _, P = pc.getOperators()
        comm = P.getComm()
        error = None
        try:
            src = self.source(P) if self.source is not None else None
            if src is None:
                D = P.getDiagonalBlock() if comm.getSize() > 1 else P
                src = D.getValuesCSR()
            indptr, indices, data = src
            cells = self.cells
            self.factors = []
            self.clamped = 0
            for m, idx in cells.groups:
                starts = np.ascontiguousarray(cells.dof_ptr[idx])
                k = len(idx)
                factors = self._buffer(m, k, np.float32)
                # gathered and factorised GATHER_CHUNK blocks at a time: the double-precision
                # blocks never exist all at once (0.5 GB at 4,096 cells), only the factors
                scratch = self._buffer(m, min(k, GATHER_CHUNK))
                for c0 in range(0, k, GATHER_CHUNK):
                    c1 = min(k, c0 + GATHER_CHUNK)
                    blocks = scratch[:c1 - c0]
                    if not _gather_blocks(indptr, indices, data, starts[c0:c1], m, blocks):
                        raise FloatingPointError("a cell block is not finite")
                    self._factor(blocks, factors[c0:c1])
                self.factors.append((starts, factors))
        except Exception as exc:  # noqa: BLE001 - reported on every rank below
            error = f"{type(exc).__name__}: {exc}"
        errors = comm.tompi4py().allgather(error)
        if any(e is not None for e in errors):
            raise RuntimeError("cell-block set-up failed: " + "; ".join(f"rank {r}: {e}" for r, e in enumerate(errors)
                                                                         if e is not None))
        self.setups += 1

    def _buffer(self, m: int, k: int, dtype=np.float64) -> np.ndarray:
        """A buffer (k, m, m) of one size group, kept between set-ups (at 4,096 cells the
        factors are 0.25 GB: allocating them anew cost as much as gathering)."""
        key = (m, np.dtype(dtype).char)
        buf = self._buffers.get(key)
        if buf is None or buf.shape[0] != k:
            buf = self._buffers[key] = np.empty((k, m, m), dtype=dtype)
        return buf

    def _factor(self, blocks: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Cholesky factors of the blocks into ``out``, stored in single precision and
        applied in double: the exact inverse of L₃₂L₃₂ᵀ, an SPD matrix within 1e-7 of the
        block, at half the memory traffic of the (memory-bound) substitutions. A block
        that is not positive definite is clamped (|eigenvalue|, at least 1e-8 of the
        largest)."""
        k = blocks.shape[0]
        ok = np.empty(k, dtype=np.bool_)
        _cholesky_f32(blocks, out, ok)
        for c in np.flatnonzero(~ok):
            w, v = np.linalg.eigh(blocks[c], UPLO="U")
            w = np.maximum(np.abs(w), 1e-8 * np.abs(w).max())
            out[c] = np.linalg.cholesky((v * w) @ v.T)
            self.clamped += 1
        return out

    def apply(self, pc, x, y):
        xa = x.getArray(readonly=True)
        ya = y.getArray()
        held = self.cells.held_dofs
        if held is not None:
            ya[held] = xa[held]
        for starts, L in self.factors:
            if len(starts):
                _cholesky_apply(L, starts, xa, ya)

    applySymmetricLeft = apply
    applySymmetricRight = apply

    def view(self, pc, viewer):
        viewer.printfASCII(f"  hpccell cell blocks: {self.cells.n_cells} own cells, "
                           f"{self.clamped} clamped at the last set-up\n")


# -- the coarse space ----------------------------------------------------------------------
#: coarse unknowns per cell: its rigid-body modes
MODES = 6


def rigid_modes(x: np.ndarray, node_ptr: np.ndarray) -> np.ndarray:
    """(3 n, 6) per-cell orthonormal bases of the rigid-body modes at positions x (n, 3):
    rows of cell c span its 3 translations and its 3 rotations about its node centroid,
    only on its own rows (the prolongation's values, cell by cell)."""
    modes = MODES
    n = len(x)
    out = np.zeros((3 * n, modes))
    sizes = np.diff(node_ptr)
    for m in np.unique(sizes):
        idx = np.flatnonzero(sizes == m)
        if m == 0 or len(idx) == 0:
            continue
        rows = node_ptr[idx][:, None] + np.arange(m)[None, :]  # (k, m) node rows
        B = np.zeros((len(idx), m, 3, modes))
        for i in range(3):
            B[:, :, i, i] = 1.0
        d = x[rows] - x[rows].mean(axis=1, keepdims=True)  # (k, m, 3)
        # rotations e_j × d: (ω × d)_i = ε_ijk ω_j d_k
        B[:, :, 0, 4], B[:, :, 0, 5] = d[:, :, 2], -d[:, :, 1]
        B[:, :, 1, 3], B[:, :, 1, 5] = -d[:, :, 2], d[:, :, 0]
        B[:, :, 2, 3], B[:, :, 2, 4] = d[:, :, 1], -d[:, :, 0]
        Q, _ = np.linalg.qr(B.reshape(len(idx), 3 * m, modes))
        dofs = (3 * rows[:, :, None] + np.arange(3)[None, None, :]).reshape(len(idx), -1)
        out[dofs] = Q
    return out


class _NoOperations:
    """Context of the coarse KSP's Amat: a Python matrix without operations."""


class Prolongation:
    """The fine × coarse AIJ matrix of the cells' rigid modes (6 columns per own cell,
    :func:`rigid_modes`), created once per cell layout and refilled (same pattern) at
    each Jacobian."""

    def __init__(self, cells: CellLayout, comm):
        self.cells = cells
        k = MODES
        n = int(cells.dof_ptr[-1])
        nc = cells.n_cells
        mpi = comm.tompi4py()
        counts = mpi.allgather(nc)
        c0 = sum(counts[:mpi.rank])
        self.N, self.Nc = mpi.allreduce(n), k * sum(counts)
        cell_of_row = np.repeat(np.arange(nc), np.diff(cells.dof_ptr))
        self.indptr = (k * np.arange(n + 1)).astype(IntType)
        self.indices = (k * (c0 + cell_of_row)[:, None] + np.arange(k)[None, :]).ravel().astype(IntType)
        self.P = PETSc.Mat().createAIJ(size=((n, self.N), (k * nc, self.Nc)),
                                       csr=(self.indptr, self.indices, np.zeros(len(self.indices))), comm=comm)
        self.P.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
        self.P.assemble()
        #: the coarse KSP's Amat under PC_MG_GALERKIN_PMAT (:func:`configure_two_level`):
        #: one per prolongation, shared by the KSPs of its pattern rebuilds and destroyed
        #: with it (docs/incidents.md#coarse-amat)
        self.coarse_amat = PETSc.Mat().createPython((self.P.getSizes()[1],) * 2, context=_NoOperations(), comm=comm)
        self.coarse_amat.setUp()

    def update(self, x: np.ndarray) -> None:
        """Collective. The rigid modes at the own positions x (n_own, 3)."""
        vals = rigid_modes(x, self.cells.node_ptr)
        self.P.setValuesCSR(self.indptr, self.indices, vals.ravel())
        self.P.assemble()

    def destroy(self) -> None:
        self.P.destroy()
        self.coarse_amat.destroy()


# -- the Krylov method ---------------------------------------------------------------------
class TruncatedCG:
    """Python KSP: preconditioned CG for the Newton system J y = F that returns a descent
    direction, for any J:

    * converged: ‖r‖ ≤ max(rtol ‖F‖, atol) (the KSP's tolerances; Eisenstat-Walker sets
      rtol per Newton iteration);
    * negative curvature pᵀJp ≤ 0: the iterate so far (at the first iteration the
      preconditioned gradient); reason CONVERGED_CG_NEG_CURVE;
    * max_it: the iterate so far (reason CONVERGED_ITS: still a descent direction).

    The counts by exit are kept in ``exits``. ``products``, where set, gives the matrix to
    multiply by in place of an operator (collective; the solver's copy without the zero
    entries, :class:`hpccell.petsc.NonzeroCopy`): the same products, made faster."""

    def __init__(self, fallback: bool = True):
        self.fallback = fallback
        self.products = None
        #: iterations allowed on the exact tangent before the projected one takes over
        #: (an indefinite tangent can keep CG from converging without showing pᵀJp ≤ 0)
        self.exact_max_it = 100
        self.exits = {"converged": 0, "negative_curvature": 0, "max_it": 0, "projected": 0}
        self.iterations = 0
        self._work = None

    def _vecs(self, b):
        if self._work is None or self._work[0].getSize() != b.getSize() \
                or self._work[0].getLocalSize() != b.getLocalSize():
            self._work = [b.duplicate() for _ in range(5)]
        return self._work

    def reset(self, ksp):
        """Called by KSPReset and KSPDestroy (collective on the KSP): the work vectors are
        destroyed here, explicitly; dropping their handles would leave them in petsc4py's
        deferred-destruction list, five per pattern rebuild, until a collective clean-up."""
        for v in self._work or ():
            v.destroy()
        self._work = None

    def solve(self, ksp, b, x):
        A, P = ksp.getOperators()
        products = self.products or _as_given
        if self.fallback and P.handle != A.handle:
            if self._cg(ksp, products(A), b, x, self.exact_max_it, keep_z0=True) not in ("negative_curvature",
                                                                                       "max_it"):
                return
            # the exact tangent is not convex along the search: the projected Newton step,
            # from the same preconditioned residual (no second PC apply on b)
            self._cg(ksp, products(P), b, x, reuse_z0=True)
            self.exits["projected"] += 1
            return
        self._cg(ksp, products(A), b, x)

    def _cg(self, ksp, A, b, x, max_it: int | None = None, keep_z0: bool = False, reuse_z0: bool = False) -> str:
        pc = ksp.getPC()
        rtol, atol, _, ksp_max_it = ksp.getTolerances()
        max_it = ksp_max_it if max_it is None else min(max_it, ksp_max_it)
        r, z, p, q, z0 = self._vecs(b)
        x.set(0.0)
        b.copy(r)
        _preconditioned(pc, r, z, z0, keep_z0, reuse_z0)
        z.copy(p)
        rz = r.dot(z)
        rnorm = r.norm()
        stop = max(rtol * rnorm, atol)
        k = 0
        reason = PETSc.KSP.ConvergedReason.CONVERGED_ITS
        exit = "max_it"
        ksp.setResidualNorm(rnorm)
        ksp.monitor(0, rnorm)
        while True:
            if rnorm <= stop:
                reason = PETSc.KSP.ConvergedReason.CONVERGED_RTOL
                exit = "converged"
                break
            if k >= max_it:
                break
            A.mult(p, q)
            pq = p.dot(q)
            if not pq > 0.0 or not np.isfinite(pq):
                if k == 0:  # the preconditioned gradient
                    p.copy(x)
                reason = PETSc.KSP.ConvergedReason.CONVERGED_CG_NEG_CURVE
                exit = "negative_curvature"
                break
            alpha = rz / pq
            x.axpy(alpha, p)
            r.axpy(-alpha, q)
            k += 1
            rnorm = r.norm()
            ksp.setIterationNumber(k)
            ksp.setResidualNorm(rnorm)
            ksp.monitor(k, rnorm)
            if rnorm <= stop:
                continue
            pc.apply(r, z)
            rz_new = r.dot(z)
            beta = rz_new / rz
            rz = rz_new
            p.aypx(beta, z)  # p = z + β p
        ksp.setIterationNumber(k)
        ksp.setResidualNorm(rnorm)
        ksp.setConvergedReason(reason)
        self.exits[exit] += 1
        self.iterations += k
        return exit


def _as_given(M):
    return M


def _preconditioned(pc, r, z, z0, keep_z0: bool, reuse_z0: bool) -> None:
    """z = M⁻¹r: kept from the attempt before (``reuse_z0``, in z0), or applied (and kept
    in z0 with ``keep_z0``)."""
    if reuse_z0:
        z0.copy(z)
        return
    pc.apply(r, z)
    if keep_z0:
        z.copy(z0)


# -- assembling the default -----------------------------------------------------------------
def set_mg_galerkin(pc, which: int = _PC_MG_GALERKIN_BOTH) -> None:
    """PCMGSetGalerkin(pc, which): petsc4py 3.18 has no setter, the C library has (every
    PETSc since 3.8)."""
    f = _libpetsc().PCMGSetGalerkin
    f.argtypes = [ctypes.c_void_p, ctypes.c_int]
    f.restype = ctypes.c_int
    err = f(ctypes.c_void_p(pc.handle), int(which))
    if err:
        raise RuntimeError(f"PCMGSetGalerkin returned {err}")


def configure_two_level(ksp, cells: CellLayout, prolongation: Prolongation, krylov: TruncatedCG,
                        defaults: OptionDefaults) -> CellBlocks:
    """Collective. The default cluster solver on ``ksp`` (before its setFromOptions):
    TruncatedCG, PCMG with two levels, the rigid-mode prolongation, Galerkin coarse
    operator, a one-step Richardson smoother with :class:`CellBlocks`, and a redundant
    sequential Cholesky on the coarse level. Returns the cell-block context."""
    ksp.setType(PETSc.KSP.Type.PYTHON)
    ksp.setPythonContext(krylov)
    ksp.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
    # the relative tolerance without Eisenstat-Walker; with it (the default) the
    # NonlinearSolver sets rtol at every Jacobian (docs/solvers.md#two-level)
    ksp.setTolerances(rtol=LINEAR_RTOL, max_it=LINEAR_MAX_IT)
    pc = ksp.getPC()
    pc.setType(PETSc.PC.Type.MG)
    pc.setMGLevels(2)
    # additive: B + P A_c⁻¹ Pᵀ is symmetric positive definite whenever the blocks and the
    # coarse operator are; the multiplicative cycle is not when the contact couplings
    # are stiff against the blocks (one-step block Jacobi is then no convergent smoother)
    pc.setMGType(PETSc.PC.MGType.ADDITIVE)
    pc.setMGInterpolation(1, prolongation.P)
    # the Galerkin product of the preconditioning matrix only: the coarse level is a
    # preconditioner, its Amat is never applied (PᵀJP as well cost a third of the
    # set-up's products at 4,096 cells). PCMG then takes the coarse KSP's Amat as it is:
    # a shell of the coarse size without operations (an error, not a wrong answer, if
    # anything ever applied it)
    set_mg_galerkin(pc, _PC_MG_GALERKIN_PMAT)
    smoother = pc.getMGSmoother(1)
    smoother.setType(PETSc.KSP.Type.RICHARDSON)
    smoother.setTolerances(max_it=1)
    smoother.setNormType(PETSc.KSP.NormType.NONE)
    blocks = CellBlocks(cells)
    spc = smoother.getPC()
    spc.setType(PETSc.PC.Type.PYTHON)
    spc.setPythonContext(blocks)
    coarse = pc.getMGCoarseSolve()
    coarse.setOperators(prolongation.coarse_amat, prolongation.coarse_amat)
    coarse.setType(PETSc.KSP.Type.PREONLY)
    coarse.getPC().setType(PETSc.PC.Type.REDUNDANT)
    prefix = ksp.getOptionsPrefix() or ""
    defaults.set(prefix + "mg_coarse_redundant_", coarse_defaults(prolongation.Nc, has_package("mumps")))
    return blocks


#: the largest coarse problem (unknowns: 3 or 6 per cell) factorised by PETSc's own Cholesky;
#: larger ones by MUMPS where PETSc has it
COARSE_NATIVE_MAX = 6 * 128
#: the largest coarse problem factorised at all; larger ones get one V-cycle of PETSc's
#: smoothed aggregation (GAMG) instead, sequential and redundant like the factorisation
COARSE_DIRECT_MAX = 6 * 3072


def coarse_defaults(nc: int, mumps: bool) -> dict:
    """The coarse level's option defaults (under ``mg_coarse_redundant_``) for ``nc``
    coarse unknowns: PETSc's own Cholesky (nested dissection) while the coarse problem is
    small, where MUMPS' fixed cost per solve dominates (the main job to 70 cells: 0.5
    against 2.3 s of factorisations and solves), MUMPS beyond (132-150 cells: even;
    217-239 cells: 2.5 against 5.1 s), and past ``COARSE_DIRECT_MAX`` one GAMG V-cycle,
    whose set-up and apply grow as the coarse problem and not as its factor
    (docs/solvers.md#coarse-gamg). By the global size, so every rank and rank count takes
    the same one; a value None takes an earlier default back (a cluster that grew), and
    options the user gave win (:class:`hpccell.petsc.OptionDefaults`)."""
    # pc_use_amat false, whatever the PC: the coarse KSP's Amat is the shell without
    # operations (configure_two_level), which one rank's PCREDUNDANT hands on as it is,
    # and GAMG (as other PCs a user may choose here) would apply it: a segmentation fault
    # in PETSc 3.18; the Galerkin matrix is the one to use
    if nc > COARSE_DIRECT_MAX:
        pc_type, solver, ordering = "gamg", None, None
    else:
        native = nc <= COARSE_NATIVE_MAX or not mumps
        pc_type, solver, ordering = "cholesky", "petsc" if native else "mumps", "nd" if native else None
    return {"pc_type": pc_type, "pc_use_amat": "false",
            "pc_factor_mat_solver_type": solver, "pc_factor_mat_ordering_type": ordering}

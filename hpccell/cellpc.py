"""The cluster's linear solver: a two-level preconditioner that knows the cells, a
truncated conjugate gradient, and the linear algebra of block-sparse matrices of the
active couplings they work on (docs/solvers.md#two-level).

A cluster's tangent is a sparse graph of cell blocks (129 DOFs for a 43-node cell)
coupled through contact and adhesion; each cell's rigid motions are held only by the
weak drag and by its neighbours (a condition number of about 1e7 for one-level methods).

A rank holds the blocks it computed (:mod:`hpccell.assembly`): its own nodes' rows and
its ghost nodes' rows (contributions of the pairs it computes to another rank's nodes),
over its own and ghost columns, only the couplings active at the Newton iterate. The
product with a vector is therefore

    y = reverse(A · forward(x)):

the ghost entries of x from their owners, the local blocks' product, the ghost rows'
results added into their owners' rows (:class:`hpccell.halo.GhostExchange`, the same
exchange as the residual's). No rank assembles another's rows.

The preconditioner is additive in two levels, B⁻¹ + Q A_c⁻¹ Qᵀ, symmetric positive
definite whenever the blocks and the coarse operator are:

* **fine** (:class:`CellBlockSolver`): the exact solve with each own cell's dense
  diagonal block of the preconditioner's matrix: the blocks gathered from the own rows,
  plus those of the own cells' nodes that other ranks computed (the ghost rows of their
  pairs, sent to the owner at each set-up), symmetrised, factorised in batches
  (Cholesky, stored packed in single precision, :mod:`hpccell.packed`); a block that is
  not positive definite is clamped (|eigenvalue|, at least 1e-8 of the largest) and
  counted. A cell never spans ranks, so the solve is rank-local;
* **coarse** (:class:`hpccell.coarse.CoarseLevel`): each cell's six rigid modes, the
  Galerkin operator, solved redundantly on every rank.

:class:`TruncatedCG` is the Krylov method (a Python KSP): preconditioned CG on the Newton
system that stops where the model turns out not to be convex along a search direction
(negative curvature: the step so far, or the preconditioned gradient), so that every
direction it returns is a descent direction of the energy. Options under the solver's
prefix: ``-ksp_rtol``, ``-ksp_max_it``, and the coarse level's ``-coarse_*``;
``-ksp_type``/``-pc_type`` select PETSc's own solvers on the assembled matrix instead
(e.g. ``-ksp_type preonly -pc_type cholesky``, the direct solver).

petsc4py is imported here, in :mod:`hpccell.coarse` and in the plumbing
(:mod:`hpccell.petsc`, :mod:`hpccell.solver`, :mod:`hpccell.halo`).
"""
from __future__ import annotations

import numpy as np
from mpi4py import MPI

from hpccell import assembly as asm
from hpccell import packed
from hpccell.coarse import MODES, CoarseLevel
from hpccell.parallel import alltoall_rows
from hpccell.petsc import PETSc
from hpccell.scene import TWO_LEVEL_MAX_DOFS

#: the largest cell (DOFs) the two-level solver is the default for: its blocks are
#: factorised dense (a 43-node cell has 129 DOFs, a 163-node one 489); clusters of finer
#: cells keep the direct solver
MAX_BLOCK = TWO_LEVEL_MAX_DOFS
#: cell blocks gathered (double precision) and factorised per batch in the set-up
GATHER_CHUNK = 16
#: the default linear tolerance and iteration cap (-ksp_rtol, -ksp_max_it override)
LINEAR_RTOL = 1e-8
LINEAR_MAX_IT = 2000


class CellLayout:
    """The own cells' node ranges (own-node numbering): cell c owns local nodes
    [node_ptr[c], node_ptr[c+1]). ``held``: cells whose DOFs are all prescribed (a local
    solve's neighbours): their blocks are the identity, applied as it is."""

    def __init__(self, node_ptr: np.ndarray, held: np.ndarray | None = None):
        self.node_ptr = np.asarray(node_ptr, dtype=np.int64)
        self.dof_ptr = 3 * self.node_ptr
        self.n_cells = len(self.node_ptr) - 1
        self.n_nodes = int(self.node_ptr[-1]) if self.n_cells else 0
        sizes = np.diff(self.node_ptr)
        solved = np.ones(self.n_cells, bool) if held is None else ~np.asarray(held, bool)
        self.groups = [(int(m), np.flatnonzero((sizes == m) & solved)) for m in np.unique(sizes[solved])]
        self.held_dofs = np.concatenate([np.arange(self.dof_ptr[c], self.dof_ptr[c + 1])
                                         for c in np.flatnonzero(~solved)]) if not solved.all() else None
        self.cell_of_node = np.repeat(np.arange(self.n_cells), sizes)


# -- the operator ------------------------------------------------------------------------------
class BlockOperator:
    """Collective (``mult``). y = A x for the blocks (``pat``, ``vals``) of the local
    nodes, with the ghost exchange ``exchange`` (None: no ghosts on any rank)."""

    def __init__(self, n_own: int, exchange=None):
        self.n_own = n_own
        self.exchange = exchange
        self.pat = None
        self.vals = None
        self._ye = None
        self.products = 0

    def set(self, pat: asm.BlockPattern, vals: np.ndarray, exchange=None) -> None:
        self.pat, self.vals = pat, vals
        if exchange is not None:
            self.exchange = exchange
        if self._ye is None or len(self._ye) != pat.n:
            self._ye = np.empty((pat.n, 3))

    def mult(self, X, Y) -> None:
        x = X.getArray(readonly=True).reshape(-1, 3)
        xe = self.exchange.forward(x) if self.exchange is not None else x
        self.products += 1
        if self.exchange is None:
            asm.matvec(self.pat.ptr, self.pat.cols, self.vals, xe, Y.getArray().reshape(-1, 3))
            return
        asm.matvec(self.pat.ptr, self.pat.cols, self.vals, xe, self._ye)
        self.exchange.reverse(self._ye, Y.getArray())


class ShellContext:
    """The MATPYTHON context of the SNES's Jacobian (or preconditioner) matrix: its
    products are the :class:`BlockOperator`'s."""

    def __init__(self, op: BlockOperator):
        self.op = op

    def mult(self, mat, X, Y):
        self.op.mult(X, Y)


def shell_matrix(layout, op: BlockOperator) -> PETSc.Mat:
    """Collective. A MATPYTHON matrix of the layout's sizes whose products are ``op``'s."""
    n, N = 3 * layout.n_local, 3 * layout.n_global
    M = PETSc.Mat().createPython(((n, N), (n, N)), context=ShellContext(op), comm=layout.petsc_comm)
    M.setUp()
    return M


# -- the fine level ------------------------------------------------------------------------------
def ghost_cell_blocks(mpi, pat: asm.BlockPattern, vals: np.ndarray, n_own: int, col_map: np.ndarray,
                      cell_of_ext: np.ndarray, owners: np.ndarray, start: int) -> tuple:
    """Collective. The blocks of this rank's ghost rows whose column is a node of the
    same ghost cell (what another rank's pairs add to an own cell's diagonal block), sent
    to the cells' owners; returns what this rank received for its own nodes as a block
    structure over the own rows (own columns), the senders in rank order, each sender's
    blocks in its order: (pattern-like (ptr, cols), vals)."""
    rows, cols, pos = _ghost_intra_blocks(pat.ptr, pat.cols, n_own, cell_of_ext)
    if mpi.size == 1:
        return None
    keys = np.column_stack([col_map[rows], col_map[cols], pos]) if len(rows) else np.empty((0, 3), np.int64)
    dest = owners[cell_of_ext[rows]] if len(rows) else np.empty(0, np.int64)
    got, order, send_counts, recv_counts = alltoall_rows(mpi, keys, dest, with_plan=True)
    send = np.ascontiguousarray(vals[keys[order, 2]] if len(keys) else np.empty((0, 3, 3)))
    recv = np.empty((len(got), 3, 3))
    mpi.Alltoallv([send, (send_counts * 9, None), MPI.DOUBLE], [recv, (recv_counts * 9, None), MPI.DOUBLE])
    r = got[:, 0] - start
    c = got[:, 1] - start
    order = np.argsort(r, kind="stable")  # by row, the senders' order kept
    ptr = np.zeros(n_own + 1, np.int64)
    np.cumsum(np.bincount(r, minlength=n_own), out=ptr[1:])
    return ptr, c[order].astype(np.int32), np.ascontiguousarray(recv[order])


def _ghost_intra_blocks(ptr, cols, n_own, cell_of_ext):
    rows = np.repeat(np.arange(len(ptr) - 1), np.diff(ptr))
    pos = np.arange(len(cols))
    keep = (rows >= n_own) & (cell_of_ext[rows] == cell_of_ext[cols])
    return rows[keep], cols[keep].astype(np.int64), pos[keep]


class CellBlockSolver:
    """The exact solve with every own cell's diagonal block (batched packed Cholesky
    factors, forward and backward substitution). ``clamped`` counts the blocks of the
    last set-up that were not positive definite."""

    def __init__(self, cells: CellLayout):
        self.cells = cells
        self.factors = []  # per size group: (first DOF of each of its cells, packed factors)
        self._buffers = {}
        self.clamped = 0
        self.setups = 0

    def setup(self, pat: asm.BlockPattern, vals: np.ndarray, extra=None) -> None:
        """The factors from the blocks of the own rows (and the blocks other ranks
        computed for them, ``extra`` from :func:`ghost_cell_blocks`). Raises
        FloatingPointError on a non-finite block."""
        cells = self.cells
        self.factors = []
        self.clamped = 0
        for m, idx in cells.groups:
            starts = np.ascontiguousarray(cells.node_ptr[idx])
            k = len(idx)
            size = 3 * m
            factors = self._buffer(("f", size), (k, packed.packed_size(size)), np.float32)
            scratch = self._buffer(("d", size), (min(k, GATHER_CHUNK), size, size), np.float64)
            for c0 in range(0, k, GATHER_CHUNK):
                c1 = min(k, c0 + GATHER_CHUNK)
                blocks = scratch[:c1 - c0]
                ok = asm.gather_cell_blocks(pat.ptr, pat.cols, vals, starts[c0:c1], m, blocks)
                if extra is not None:
                    ok &= asm.add_cell_blocks(extra[0], extra[1], extra[2], starts[c0:c1], m, blocks)
                if not ok:
                    raise FloatingPointError("a cell block is not finite")
                self._factor(blocks, factors[c0:c1])
            self.factors.append((3 * starts, size, factors))
        self.setups += 1

    def _buffer(self, key, shape, dtype) -> np.ndarray:
        """A buffer of one size group, kept between set-ups while its shape holds."""
        buf = self._buffers.get(key)
        if buf is None or buf.shape != shape:
            buf = self._buffers[key] = np.empty(shape, dtype=dtype)
        return buf

    def _factor(self, blocks: np.ndarray, out: np.ndarray) -> None:
        ok = np.empty(len(blocks), dtype=np.bool_)
        packed.cholesky_packed(blocks, out, ok)
        for c in np.flatnonzero(~ok):
            w, v = np.linalg.eigh(blocks[c], UPLO="U")
            w = np.maximum(np.abs(w), 1e-8 * np.abs(w).max())
            packed.pack_lower(np.linalg.cholesky((v * w) @ v.T), out[c])
            self.clamped += 1

    def apply(self, xa: np.ndarray, ya: np.ndarray) -> None:
        held = self.cells.held_dofs
        if held is not None:
            ya[held] = xa[held]
        for starts, size, L in self.factors:
            if len(starts):
                packed.cholesky_solve_packed(L, size, starts, xa, ya)

    def nbytes(self) -> int:
        return sum(b.nbytes for b in self._buffers.values())


# -- the two levels ----------------------------------------------------------------------------
class TwoLevelPC:
    """Python PC: B⁻¹ + Q A_c⁻¹ Qᵀ with the cell blocks and the coarse level, from the
    data the solver hands over at each Jacobian (:meth:`prepare`); set up by PETSc when
    the operators changed (or not, when the preconditioner is lagged)."""

    def __init__(self, cells: CellLayout, coarse: CoarseLevel, mpi):
        self.cells = cells
        self.fine = CellBlockSolver(cells)
        self.coarse = coarse
        self.mpi = mpi
        self._data = None
        self.Q = None
        self.setups = 0

    @property
    def clamped(self) -> int:
        return self.fine.clamped

    def prepare(self, pat, vals, Q_ext, cell_of_ext, extra_fn) -> None:
        """What the next set-up uses: the preconditioner's blocks, the prolongation's rows
        of every local node and the extended cell of each, and a collective callable that
        returns the ghost blocks for the own cells (:func:`ghost_cell_blocks`)."""
        self._data = (pat, vals, Q_ext, cell_of_ext, extra_fn)

    def setUp(self, pc) -> None:
        """Collective: a failure on any rank fails the set-up on every rank (none then
        waits in the coarse level's collectives); the solver then cuts the step."""
        pat, vals, Q_ext, cell_of_ext, extra_fn = self._data
        extra = extra_fn()
        error = None
        try:
            self.fine.setup(pat, vals, extra)
        except Exception as exc:  # noqa: BLE001 - reported on every rank below
            error = f"{type(exc).__name__}: {exc}"
        errors = self.mpi.allgather(error)
        if any(e is not None for e in errors):
            raise RuntimeError("cell-block set-up failed: " + "; ".join(f"rank {r}: {e}" for r, e in enumerate(errors)
                                                                         if e is not None))
        self.coarse.assemble(pat, vals, Q_ext, cell_of_ext)
        self.Q = Q_ext[:self.cells.n_nodes]
        self.setups += 1

    def apply(self, pc, x, y) -> None:
        xa = x.getArray(readonly=True)
        ya = y.getArray()
        self.fine.apply(xa, ya)
        cells = self.cells
        rc = np.zeros((cells.n_cells, MODES))
        if cells.n_cells:
            asm.restrict(self.Q, cells.cell_of_node, xa.reshape(-1, 3), rc)
        zc = self.coarse.solve(rc)
        if cells.n_cells:
            asm.prolong_add(self.Q, cells.cell_of_node, zc, ya.reshape(-1, 3))

    applySymmetricLeft = apply
    applySymmetricRight = apply

    def view(self, pc, viewer):
        viewer.printfASCII(f"  hpccell two-level: {self.cells.n_cells} own cells (packed single-precision "
                           f"Cholesky blocks, {self.fine.clamped} clamped at the last set-up), coarse level of "
                           f"{self.coarse.n} unknowns (KSP prefix {self.coarse.prefix})\n")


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
    multiply by in place of an operator (collective; the solver's block operators,
    :class:`BlockOperator`, instead of their PETSc shells)."""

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



def configure_two_level(ksp, krylov: TruncatedCG, pc: TwoLevelPC) -> None:
    """The cluster solver on ``ksp`` (before its setFromOptions): TruncatedCG and the
    two-level Python PC."""
    ksp.setType(PETSc.KSP.Type.PYTHON)
    ksp.setPythonContext(krylov)
    ksp.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
    # the relative tolerance without Eisenstat-Walker; with it (the default) the
    # NonlinearSolver sets rtol at every Jacobian (docs/solvers.md#two-level)
    ksp.setTolerances(rtol=LINEAR_RTOL, max_it=LINEAR_MAX_IT)
    p = ksp.getPC()
    p.setType(PETSc.PC.Type.PYTHON)
    p.setPythonContext(pc)

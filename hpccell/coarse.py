"""The coarse level of the cluster's two-level solver: six unknowns per cell, its rigid
motions (docs/solvers.md#two-level).

Coarse cell c is the c-th cell in the order of the global cell ids, on every rank and
for any rank count. The prolongation is each cell's orthonormal basis of its rigid
modes at the current positions (:func:`rigid_modes`), a (3 × 6) block Q_a per node a.
The coarse operator is the Galerkin product Σ_ab Q_aᵀ A_ab Q_b over the blocks of the
preconditioner's matrix, computed by each rank over the blocks it holds (own and ghost
rows, :mod:`hpccell.assembly`; the ghost nodes' Q from their owners), on the structure
of every candidate cell pair of the neighbour lists (fixed between list rebuilds, so
that a factorisation's symbolic part is reused), and summed over the ranks in rank
order (deterministic for a rank count). Every rank then holds the whole coarse matrix
and solves it itself with a sequential PETSc KSP (redundantly, as PCREDUNDANT would:
the same factorisation on every rank), options under the solver's prefix + ``coarse_``
(:func:`coarse_defaults`: PETSc's own Cholesky while it is small, MUMPS beyond, one GAMG
V-cycle past :data:`COARSE_DIRECT_MAX` unknowns).
"""
from __future__ import annotations

import numpy as np
from mpi4py import MPI
from numba import njit

from hpccell import assembly as asm
from hpccell.petsc import PETSc, IntType, OptionDefaults, has_package

#: unknowns per cell: 3 translations and 3 rotations
MODES = 6
#: the largest coarse problem (unknowns) factorised by PETSc's own Cholesky; larger ones
#: by MUMPS where PETSc has it
COARSE_NATIVE_MAX = 6 * 128
#: the largest coarse problem factorised at all; larger ones get one V-cycle of PETSc's
#: smoothed aggregation (GAMG) instead
COARSE_DIRECT_MAX = 6 * 3072


def rigid_modes(x: np.ndarray, node_ptr: np.ndarray) -> np.ndarray:
    """(n, 3, 6) per-cell orthonormal bases of the rigid-body modes at positions x (n, 3):
    the rows of cell c's nodes span its 3 translations and its 3 rotations about its
    node centroid (QR per cell)."""
    n = len(x)
    out = np.zeros((n, 3, MODES))
    sizes = np.diff(node_ptr)
    for m in np.unique(sizes):
        idx = np.flatnonzero(sizes == m)
        if m == 0 or len(idx) == 0:
            continue
        rows = node_ptr[idx][:, None] + np.arange(m)[None, :]  # (k, m) node rows
        B = np.zeros((len(idx), m, 3, MODES))
        for i in range(3):
            B[:, :, i, i] = 1.0
        d = x[rows] - x[rows].mean(axis=1, keepdims=True)  # (k, m, 3)
        # rotations e_j × d: (ω × d)_i = ε_ijk ω_j d_k
        B[:, :, 0, 4], B[:, :, 0, 5] = d[:, :, 2], -d[:, :, 1]
        B[:, :, 1, 3], B[:, :, 1, 5] = -d[:, :, 2], d[:, :, 0]
        B[:, :, 2, 3], B[:, :, 2, 4] = d[:, :, 1], -d[:, :, 0]
        Q, _ = np.linalg.qr(B.reshape(len(idx), 3 * m, MODES))
        out[rows] = Q.reshape(len(idx), m, 3, MODES)
    return out


def coarse_defaults(nc: int, mumps: bool) -> dict:
    """The coarse KSP's option defaults (under ``coarse_``) for ``nc`` coarse unknowns:
    PETSc's own Cholesky (nested dissection) while the coarse problem is small, where
    MUMPS' fixed cost per solve dominates, MUMPS beyond, and past ``COARSE_DIRECT_MAX``
    one GAMG V-cycle, whose set-up and apply grow as the coarse problem and not as its
    factor (docs/solvers.md#coarse-gamg). By the global size, so every rank and rank
    count takes the same one; a value None takes an earlier default back (a cluster that
    grew), and options the user gave win (:class:`hpccell.petsc.OptionDefaults`)."""
    if nc > COARSE_DIRECT_MAX:
        pc_type, solver, ordering = "gamg", None, None
    else:
        native = nc <= COARSE_NATIVE_MAX or not mumps
        pc_type, solver, ordering = "cholesky", "petsc" if native else "mumps", "nd" if native else None
    return {"ksp_type": "preonly", "pc_type": pc_type, "pc_factor_mat_solver_type": solver,
            "pc_factor_mat_ordering_type": ordering}


def coarse_structure(n_cells: int, pairs: np.ndarray) -> asm.BlockPattern:
    """The coarse block structure over ``n_cells`` coarse cells: the diagonal and both
    blocks of every pair (coarse indices)."""
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    pat, _ = asm.union(n_cells, [pairs])
    return pat


class CoarseLevel:
    """Collective (every method). The coarse problem of one solver, on the mpi4py
    communicator ``mpi``: its structure (:meth:`set_structure`, at each list rebuild),
    its operator (:meth:`assemble`, at each preconditioner set-up) and its solve
    (:meth:`solve`, at each preconditioner apply)."""

    def __init__(self, mpi, prefix: str, defaults: OptionDefaults):
        self.mpi = mpi
        self.prefix = prefix + "coarse_"
        self.defaults = defaults
        self.ksp = None
        self.mat = None
        self.pat = None
        self.n = 0
        self.setups = 0

    # -- the structure -------------------------------------------------------------------------
    def set_structure(self, own_ids: np.ndarray, ext_ids: np.ndarray, pairs: np.ndarray) -> None:
        """The coarse cells (every rank's ``own_ids``, in global id order), each rank's own
        and extended (own + halo) cells' coarse indices, and the structure of every
        rank's candidate ``pairs`` (global ids)."""
        mpi = self.mpi
        counts = np.array(mpi.allgather(len(own_ids)), np.int64)
        every = np.empty(int(counts.sum()), np.int64)
        mpi.Allgatherv([np.ascontiguousarray(own_ids, np.int64), MPI.INT64_T],
                       [every, (counts, None), MPI.INT64_T])
        # coarse cell c is the gathered (rank-major) cell gathered_order[c]
        self.gathered_order = np.argsort(every, kind="stable")
        ids = every[self.gathered_order]
        self.ids = ids
        self.counts = counts
        self.own_index = np.searchsorted(ids, own_ids)
        self.ext_index = np.searchsorted(ids, ext_ids)
        local = np.asarray(pairs, np.int64).reshape(-1, 2)
        pc = np.array(mpi.allgather(len(local)), np.int64)
        allp = np.empty((int(pc.sum()), 2), np.int64)
        mpi.Allgatherv([np.ascontiguousarray(local), MPI.INT64_T], [allp, (2 * pc, None), MPI.INT64_T])
        structure = coarse_structure(len(ids), np.searchsorted(ids, allp))
        if self.pat is not None and self.pat.n == structure.n and np.array_equal(self.pat.ptr, structure.ptr) \
                and np.array_equal(self.pat.cols, structure.cols):
            return
        self.pat = structure
        self.n = MODES * len(ids)
        self.vals = np.zeros((structure.nnz, MODES, MODES))
        indptr, cols, _ = asm.scalar_csr(structure, self.vals, structure.n, MODES * np.arange(structure.n))
        self._indptr = indptr.astype(IntType)
        self._cols = cols.astype(IntType)
        self._values = np.zeros(len(cols))
        self._new_matrix()

    def _new_matrix(self) -> None:
        if self.mat is not None:
            self.mat.destroy()
        self.mat = PETSc.Mat().createAIJWithArrays((self.n, self.n), (self._indptr, self._cols, self._values),
                                                   comm=PETSc.COMM_SELF)
        kept = self.mat.getAttr("__csr__")
        self._in_place = kept is not None and np.shares_memory(kept[2], self._values)
        if self.ksp is None:
            self.ksp = PETSc.KSP().create(comm=PETSc.COMM_SELF)
            self.ksp.setOptionsPrefix(self.prefix)
        self.defaults.set(self.prefix, coarse_defaults(self.n, has_package("mumps")))
        self.ksp.reset()
        self.ksp.setFromOptions()
        self.ksp.setOperators(self.mat)

    # -- the operator ---------------------------------------------------------------------------
    def assemble(self, pat: asm.BlockPattern, vals: np.ndarray, Q_ext: np.ndarray, cell_of_node: np.ndarray) -> None:
        """The Galerkin operator of the matrix (``pat``, ``vals``) over this rank's local
        nodes, with ``Q_ext`` (n_ext, 3, 6) the prolongation's rows of every local node
        and ``cell_of_node`` the extended cell of each (−1: none), summed over the ranks
        in rank order; the coarse matrix refilled and its KSP told."""
        out = np.zeros_like(self.vals)
        cells = np.where(cell_of_node >= 0, self.ext_index[np.maximum(cell_of_node, 0)], -1)
        asm.galerkin_blocks(pat.ptr, pat.cols, vals, Q_ext, cells, self.pat.ptr, self.pat.cols, out)
        touched = np.flatnonzero(np.any(out != 0.0, axis=(1, 2)))
        self.vals[:] = 0.0
        if self.mpi.size == 1:
            self.vals[touched] = out[touched]
        else:
            counts = np.array(self.mpi.allgather(len(touched)), np.int64)
            pos = np.empty(int(counts.sum()), np.int64)
            self.mpi.Allgatherv([touched.astype(np.int64), MPI.INT64_T], [pos, (counts, None), MPI.INT64_T])
            got = np.empty((len(pos), MODES, MODES))
            self.mpi.Allgatherv([np.ascontiguousarray(out[touched]), MPI.DOUBLE],
                                [got, (counts * MODES * MODES, None), MPI.DOUBLE])
            start = 0
            for c in counts:  # rank order
                _add_rows(self.vals, pos[start:start + c], got[start:start + c])
                start += c
        asm.block_to_scalar_values(self.pat.ptr, self.vals, self._values)
        if not self._in_place:
            self.mat.setValuesCSR(self._indptr, self._cols, self._values)
        self.mat.assemble()
        self.ksp.setOperators(self.mat)
        self.setups += 1

    # -- the solve --------------------------------------------------------------------------------
    def solve(self, rc_own: np.ndarray) -> np.ndarray:
        """The coarse correction of the own cells (n_own_cells, 6) for their restricted
        residual ``rc_own`` (n_own_cells, 6)."""
        g = np.empty((len(self.ids), MODES))
        self.mpi.Allgatherv([np.ascontiguousarray(rc_own, float), MPI.DOUBLE],
                            [g, (self.counts * MODES, None), MPI.DOUBLE])
        b = PETSc.Vec().createWithArray(g[self.gathered_order].ravel(), comm=PETSc.COMM_SELF)
        z = b.duplicate()
        self.ksp.solve(b, z)
        out = z.getArray(readonly=True).reshape(-1, MODES)[self.own_index].copy()
        b.destroy()
        z.destroy()
        return out

    def nbytes(self) -> int:
        if self.pat is None:
            return 0
        return self.vals.nbytes + self._values.nbytes + self._cols.nbytes + self.pat.nbytes()

    def destroy(self) -> None:
        for obj in (self.ksp, self.mat):
            if obj is not None:
                obj.destroy()
        self.ksp = self.mat = None


@njit(cache=True)
def _add_rows(vals, pos, got):
    for t in range(len(pos)):
        B = vals[pos[t]]
        G = got[t]
        for a in range(B.shape[0]):
            for b in range(B.shape[1]):
                B[a, b] += G[a, b]

"""PETSc plumbing: DOF layout, vectors and matrices with block size 3, log events.

The only module besides :mod:`hpccell.solver` that imports petsc4py. Every cell's nodes
are contiguous and owned by one rank, so a rank's DOFs are one contiguous range of the
global vector (an MPI layout even on one rank; a rank that owns nothing has an empty
range and still takes part in every collective).
"""
from __future__ import annotations

import ctypes
from functools import lru_cache

import numpy as np

from mpi4py import MPI
from petsc4py import PETSc  # the CLI calls petsc4py.init(argv) before this import

from hpccell.parallel import alltoall_rows
from hpccell.sparsity import (nonzero_counts, nonzero_split, own_column_segments, scatter_add, search_sorted_rows,
                              split_rows)

MPI_DOUBLE = MPI.DOUBLE

IntType = PETSc.IntType

EVENTS = ("Assembly", "Residual", "Energy", "ContactSearch", "PatternRebuild", "HaloExchange", "SNESSolve",
          "Lifecycle", "Migration", "IO")


@lru_cache(maxsize=None)
def event(name: str) -> PETSc.Log.Event:
    """The PETSc log event of a phase (shown by -log_view)."""
    return PETSc.Log.Event(name)


def options() -> PETSc.Options:
    return PETSc.Options()


class OptionDefaults:
    """The defaults one solver puts into PETSc's options database, under its prefixes, for
    as long as it lives. PETSc objects read their options at set-up (MUMPS' ICNTLs at each
    factorisation), so a default must be in the database then; ``release`` takes out what
    this owner put there once no other live owner holds the same name, so that nothing of
    a destroyed solver is left in the global database (where the next solver, or the
    unused-options report, would find it as if the user had given it). A name already in
    the database that no owner put there is the user's and is never touched."""

    #: full option name -> number of live owners holding it as their default
    _held: dict[str, int] = {}

    def __init__(self):
        self._mine: set[str] = set()

    def set(self, prefix: str, values: dict) -> None:
        """Each option ``prefix + name`` to ``value`` unless the user gave it; a value None
        takes back this owner's earlier default of that name."""
        opts = PETSc.Options(prefix)
        for name, value in values.items():
            full = prefix + name
            if value is None:
                if full in self._mine:
                    self._drop(full)
                continue
            if opts.hasName(name) and full not in self._held:
                continue  # the user's
            if full not in self._mine:
                self._mine.add(full)
                self._held[full] = self._held.get(full, 0) + 1
            opts[name] = value

    def _drop(self, full: str) -> None:
        self._mine.discard(full)
        left = self._held.get(full, 1) - 1
        if left > 0:
            self._held[full] = left
            return
        self._held.pop(full, None)
        opts = PETSc.Options()
        if opts.hasName(full):
            opts.delValue(full)

    def release(self) -> None:
        """Take this owner's defaults out of the database (those no other owner holds)."""
        for full in list(self._mine):
            self._drop(full)

    @classmethod
    def held(cls) -> set[str]:
        """The option names some live owner holds as its default (not the user's)."""
        return set(cls._held)


#: per MPI communicator (Fortran handle): a vector that keeps PETSc's inner communicator
#: alive for the whole run (see :func:`hold_communicator`)
_HELD: dict = {}


def hold_communicator(mpi) -> None:
    """Collective on ``mpi`` (the first time per communicator). PETSc frees its inner
    duplicate of a communicator with the last object on it and duplicates it afresh
    (MPI_Comm_dup, collective) with the next one; where one rank has destroyed all its
    objects on it and another has not, the next creation duplicates on one rank only, and
    both wait forever. One small vector per communicator, never destroyed, keeps the inner
    communicator alike on every rank; at the interpreter's exit its handle is the last
    reference on every rank, so every rank also has deferred garbage for the collective
    clean-up at PETSc's finalisation (which waits forever where one rank has none)."""
    if mpi.size == 1:
        return
    key = mpi.py2f()
    if key not in _HELD:
        _HELD[key] = PETSc.Vec().createMPI(1, comm=PETSc.Comm(mpi))


class Layout:
    """Ownership of nodes by rank: rank p owns global nodes [start, start + n_local).

    Collective (construction).
    """

    def __init__(self, comm, n_local_nodes: int):
        self.comm = comm
        self.n_local = int(n_local_nodes)
        mpi = comm.tompi4py() if hasattr(comm, "tompi4py") else comm
        self.mpi = mpi
        hold_communicator(mpi)
        counts = mpi.allgather(self.n_local)
        self.counts = np.array(counts, dtype=np.int64)
        self.start = int(self.counts[: mpi.rank].sum())
        self.n_global = int(self.counts.sum())

    @property
    def petsc_comm(self):
        return PETSc.Comm(self.mpi)

    def create_vec(self) -> PETSc.Vec:
        """Collective. A global vector of 3 DOFs per node, block size 3."""
        v = PETSc.Vec().create(comm=self.petsc_comm)
        v.setSizes((3 * self.n_local, 3 * self.n_global), bsize=3)
        v.setType(PETSc.Vec.Type.STANDARD)
        v.setUp()
        return v

    def create_matrix(self, pattern) -> PETSc.Mat:
        """Collective. An AIJ matrix with block size 3 on ``pattern``'s own rows (the first
        ``n_local`` row nodes; ghost rows are added into their owners at assembly)."""
        n = 3 * self.n_local
        N = 3 * self.n_global
        ensure_petsc_arrays(pattern, self.n_local)
        A = PETSc.Mat().createAIJ(size=((n, N), (n, N)), bsize=3,
                                  csr=(pattern.indptr_petsc, pattern.indices_petsc,
                                       np.zeros(len(pattern.indices_petsc))),
                                  comm=self.petsc_comm)
        A.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
        A.assemble()
        return A

    def set_matrix_values(self, A: PETSc.Mat, pattern, vals: np.ndarray) -> None:
        """Collective. The own rows' values on the fixed pattern plus the ghost rows'
        values other ranks computed for them, inserted and assembled.

        The ghost rows travel by :class:`GhostRowPlan` and are added in a fixed order
        (the owner's own values, then each sender's in rank order), not through PETSc's
        assembly stash, which adds messages in their order of arrival: with three or more
        ranks that made two runs differ in the last bits. With ghost rows, ``vals``' own
        part is left holding the summed values (no copy)."""
        ensure_petsc_arrays(pattern, self.n_local)
        own = len(pattern.indices_petsc)
        if self.mpi.size > 1:
            plan = getattr(pattern, "ghost_plan", None)
            if plan is None or plan.layout is not self:
                plan = pattern.ghost_plan = GhostRowPlan(self, pattern)
            # in place: the values are refilled from zero at every assembly
            local = plan.add_into(vals[:own], vals[own:], inplace=True)
        else:
            local = vals[:own]
        writer = _direct_writer(A, pattern)
        if writer is not None:
            writer.write(local)
        else:
            A.setValuesCSR(pattern.indptr_petsc, pattern.indices_petsc, local)
        A.assemble()

    def diagonal_csr(self, A: PETSc.Mat, pattern):
        """(indptr, local columns, values) of A's own rows and own columns without a
        copy, for a matrix filled by :meth:`set_matrix_values` on ``pattern`` through
        :class:`DirectValues`; None otherwise (then ``getDiagonalBlock().getValuesCSR()``)."""
        w = pattern.__dict__.get("_direct_writers", {}).get(A.handle)
        if w is None or w.A.handle != A.handle:
            return None
        indptr, cols = w.diagonal_csr(pattern)
        return indptr, cols, w.values_of_diagonal()

    def rigid_body_modes(self, x_local: np.ndarray) -> PETSc.NullSpace:
        """Collective. The six rigid-body modes at positions x (for GAMG's near-null space)."""
        c = self.create_vec()
        c.array[:] = np.asarray(x_local).ravel()
        return PETSc.NullSpace().createRigidBody(c)


class GhostRowPlan:
    """Collective (construction, :meth:`add_into`). Where each ghost-row value of this
    rank's pattern lands in its owner's CSR values: built once per pattern from the
    (row, column) lists, then one Alltoallv of values per assembly."""

    def __init__(self, layout: "Layout", pattern):
        mpi = layout.mpi
        self.layout = layout
        rows = pattern.ghost_rows_petsc.ravel().astype(np.int64) if pattern.ghost_rows_petsc is not None else \
            np.empty(0, np.int64)
        cols = pattern.ghost_cols_petsc.ravel().astype(np.int64) if pattern.ghost_cols_petsc is not None else \
            np.empty(0, np.int64)
        starts = 3 * np.concatenate([[0], np.cumsum(layout.counts)])
        owner = np.searchsorted(starts, rows, side="right") - 1
        # the ghost values travel as their (row, column) pairs did: grouped by owner
        pairs, self.order, self.send_counts, self.recv_counts = alltoall_rows(
            mpi, np.column_stack([rows, cols]), owner, with_plan=True)
        ip = pattern.indptr_petsc.astype(np.int64)
        ix = pattern.indices_petsc  # PETSc's integers as they are (search_sorted_rows takes them)
        # each coupling's column in its own row (the rows' columns are sorted)
        r = pairs[:, 0] - 3 * layout.start
        if len(r) and (r.min() < 0 or r.max() >= len(ip) - 1):
            raise RuntimeError("a ghost-row coupling is not in its owner's rows")
        pos = search_sorted_rows(ix, ip[r], ip[r + 1], np.ascontiguousarray(pairs[:, 1]))
        if len(pos) and pos.min() < 0:
            raise RuntimeError("a ghost-row coupling is not in its owner's pattern")
        self.positions = pos
        self._recv = np.empty(len(pairs))

    def add_into(self, own_vals: np.ndarray, ghost_vals: np.ndarray, inplace: bool = False) -> np.ndarray:
        """The own rows' values plus the ghost values other ranks computed for them (into
        ``own_vals`` itself with ``inplace``: no copy of the matrix's values)."""
        mpi = self.layout.mpi
        send = np.ascontiguousarray(ghost_vals[self.order])
        mpi.Alltoallv([send, (self.send_counts, None), MPI_DOUBLE],
                      [self._recv, (self.recv_counts, None), MPI_DOUBLE])
        out = own_vals if inplace else np.array(own_vals, dtype=float)
        scatter_add(out, self.positions, self._recv)  # np.add.at's order, compiled
        return out


class DirectValues:
    """Writes a pattern's own-row CSR values straight into an assembled (MPI)AIJ
    matrix's value arrays (MatSeqAIJGetArray of the matrix, or of the diagonal and
    off-diagonal parts of an MPIAIJ one): a copy of the values instead of
    ``setValuesCSR``'s search of every entry's column, which took 0.2 s per assembly at
    4,096 cells. The order is checked once per (matrix, pattern) by writing test values
    and reading them back with ``getValuesCSR`` (:func:`_direct_writer`); a matrix of
    another type or another order keeps ``setValuesCSR``."""

    def __init__(self, A: PETSc.Mat, pattern):
        lib = _libpetsc()
        self.lib = lib
        self.A = A
        self._segments = None  # MPIAIJ: per own row, the own columns' segment
        cols = np.asarray(pattern.indices_petsc)
        if A.getType() == PETSc.Mat.Type.SEQAIJ:
            self.parts = [A.handle]
            self.masks = [None]
            counts = [len(cols)]
        else:  # MPIAIJ: the own-column entries in the diagonal part, the rest off it
            c0, c1 = A.getOwnershipRangeColumn()
            ip = np.asarray(pattern.indptr_petsc, dtype=np.int64)
            lo, hi, own, contiguous = own_column_segments(ip, cols, c0, c1)
            ad, ao = ctypes.c_void_p(), ctypes.c_void_p()
            colmap = ctypes.c_void_p()
            fn = lib.MatMPIAIJGetSeqAIJ
            fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
            fn.restype = ctypes.c_int
            if fn(ctypes.c_void_p(A.handle), ctypes.byref(ad), ctypes.byref(ao), ctypes.byref(colmap)):
                raise RuntimeError("MatMPIAIJGetSeqAIJ failed")
            self.parts = [ad.value, ao.value]
            self.masks = [own, ~own]
            counts = [int(own.sum()), int((~own).sum())]
            # the own columns of a sorted row are one segment [lo, hi) of it: one pass
            # over the values fills both parts (split_rows) instead of two compresses
            if contiguous:
                self._segments = (ip, lo, hi)
        total = int(A.getInfo(PETSc.Mat.InfoType.LOCAL)["nz_used"])
        if total != len(cols):
            raise ValueError("the matrix's nonzeros are not the pattern's")
        if len(self.parts) == 2:
            d = int(A.getDiagonalBlock().getInfo(PETSc.Mat.InfoType.LOCAL)["nz_used"])
            if d != counts[0]:
                raise ValueError("the diagonal part's nonzeros are not the pattern's own columns")
        self.counts = counts
        for name in ("MatSeqAIJGetArray", "MatSeqAIJRestoreArray", "MatSeqAIJGetArrayRead",
                     "MatSeqAIJRestoreArrayRead"):
            f = getattr(lib, name)
            f.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
            f.restype = ctypes.c_int

    def diagonal_csr(self, pattern):
        """(indptr, local columns) of the own rows' own-column part (the diagonal part),
        computed once; with :meth:`values_of_diagonal`, what
        :class:`hpccell.cellpc.CellBlocks` gathers its blocks from."""
        if getattr(self, "_diag_structure", None) is None:
            # PETSc's integers as they are (no int64 copy of the whole pattern: 18 MB at
            # 244 cells on one rank, held as long as the pattern)
            ip = np.asarray(pattern.indptr_petsc)
            cols = np.asarray(pattern.indices_petsc)
            if self.masks[0] is None:
                self._diag_structure = (ip, cols)
            else:
                own = self.masks[0]
                c0 = self.A.getOwnershipRangeColumn()[0]
                kept = np.concatenate([[0], np.cumsum(own)])
                self._diag_structure = (kept[ip], (cols[own] - c0).astype(cols.dtype, copy=False))
        return self._diag_structure

    def values_of_diagonal(self) -> np.ndarray:
        """A read-only copy-free view of the diagonal part's values (the array the matrix
        holds; valid until its next write)."""
        handle, n = self.parts[0], self.counts[0]
        ptr = ctypes.POINTER(ctypes.c_double)()
        if n == 0:
            return np.empty(0)
        # the Read variants: GetArray/RestoreArray would raise the matrix's state, and
        # every PC on it would set itself up again at its next apply
        get, restore = self.lib.MatSeqAIJGetArrayRead, self.lib.MatSeqAIJRestoreArrayRead
        if get(ctypes.c_void_p(handle), ctypes.byref(ptr)):
            raise RuntimeError("MatSeqAIJGetArrayRead failed")
        arr = np.ctypeslib.as_array(ptr, shape=(n,))
        restore(ctypes.c_void_p(handle), ctypes.byref(ptr))
        arr.flags.writeable = False
        return arr

    def write(self, local: np.ndarray) -> None:
        if self._segments is not None and all(self.counts):
            self._write_split(local)
            return
        for handle, mask, n in zip(self.parts, self.masks, self.counts):
            if handle is None or n == 0:
                continue
            ptr = ctypes.POINTER(ctypes.c_double)()
            if self.lib.MatSeqAIJGetArray(ctypes.c_void_p(handle), ctypes.byref(ptr)):
                raise RuntimeError("MatSeqAIJGetArray failed")
            try:
                arr = np.ctypeslib.as_array(ptr, shape=(n,))
                if mask is None:
                    arr[:] = local
                else:
                    np.compress(mask, local, out=arr)
            finally:
                self.lib.MatSeqAIJRestoreArray(ctypes.c_void_p(handle), ctypes.byref(ptr))


    def _write_split(self, local: np.ndarray) -> None:
        ptrs = [ctypes.POINTER(ctypes.c_double)() for _ in self.parts]
        got = []
        try:
            for handle, ptr in zip(self.parts, ptrs):
                if self.lib.MatSeqAIJGetArray(ctypes.c_void_p(handle), ctypes.byref(ptr)):
                    raise RuntimeError("MatSeqAIJGetArray failed")
                got.append((handle, ptr))
            a, b = (np.ctypeslib.as_array(ptr, shape=(n,)) for ptr, n in zip(ptrs, self.counts))
            ip, lo, hi = self._segments
            split_rows(local, ip, lo, hi, a, b)
        finally:
            for handle, ptr in got:
                self.lib.MatSeqAIJRestoreArray(ctypes.c_void_p(handle), ctypes.byref(ptr))


def _direct_writer(A: PETSc.Mat, pattern) -> DirectValues | None:
    """Collective (on the first call per matrix and pattern). The matrix's
    :class:`DirectValues`, checked by a write-and-read-back of test values on every rank
    for the first matrix of its type, or None (then ``setValuesCSR``)."""
    cache = pattern.__dict__.setdefault("_direct_writers", {})
    key = A.handle
    if key in cache:
        return cache[key]
    writer, ok = None, False
    if PETSc.ScalarType == np.float64 and A.getType() in (PETSc.Mat.Type.SEQAIJ, PETSc.Mat.Type.MPIAIJ):
        try:
            writer = DirectValues(A, pattern)
            ok = True
        except (ValueError, RuntimeError, AttributeError):
            writer = None
    mpi = A.getComm().tompi4py()
    ok = mpi.allreduce(ok, op=MPI.LAND)
    if ok and A.getType() not in _DIRECT_VERIFIED:
        # once per matrix type and process: the layout DirectValues assumes is PETSc's,
        # not the pattern's (a probe per pattern rebuild cost 15 ms at 250 cells)
        probe = np.arange(1, len(pattern.indices_petsc) + 1, dtype=float)
        writer.write(probe)
        A.assemble()
        indptr, indices, back = A.getValuesCSR()
        same = np.array_equal(indptr, pattern.indptr_petsc) and np.array_equal(indices, pattern.indices_petsc) \
            and np.array_equal(back, probe)
        ok = mpi.allreduce(same, op=MPI.LAND)
        if ok:
            _DIRECT_VERIFIED.add(A.getType())
    cache[key] = writer if ok else None
    return cache[key]


#: matrix types whose in-place writes a probe has verified in this process
_DIRECT_VERIFIED: set = set()


def release_writers(pattern) -> None:
    """Collective (where the pattern's matrices are destroyed, on every rank alike). The
    handles the pattern's :class:`DirectValues` hold (those the Jacobian callback passed)
    are destroyed here, explicitly: dropped with the pattern, each would be its matrix's
    last reference, which petsc4py defers to a collective clean-up (two matrices per
    pattern rebuild piled up)."""
    cache = pattern.__dict__.pop("_direct_writers", {}) if pattern is not None else {}
    for w in cache.values():
        if w is not None:
            w.A.destroy()


class NonzeroCopy:
    """A copy of a matrix filled by :meth:`Layout.set_matrix_values` without the entries
    that are exactly zero (each row's diagonal kept), for the Krylov method's products
    (docs/solvers.md#nonzero-products). The pattern holds every coupling the neighbour
    lists allow, so that contacts may open and close within its lifetime, and most of
    them are zero at any one state (63 % of the stored entries at 217 cells, 58 % at
    930): a product with the copy is the same sum without its zero terms, at a quarter
    of the time on the growing cluster. Made from the own rows' values in the pattern's
    order (what :class:`DirectValues` writes), in one compiled pass
    (:func:`hpccell.sparsity.nonzero_split`), as the two parts of an MPIAIJ matrix (or
    one SeqAIJ) on arrays this object keeps and PETSc uses as they are; where the kept
    entries are those of the last copy (no contact opened or closed), only their values
    change, in place, instead of a new matrix being made. ``builds`` and ``reuses``
    count both."""

    #: headroom of the arrays over the entries kept when they were sized
    HEADROOM = 1.25

    def __init__(self, comm: PETSc.Comm):
        self.comm = comm
        self.mat = None
        self._arrays = None  # (dptr, dcols, dvals, optr, ocols (global), ovals), with headroom
        self._in_place = False  # whether PETSc's value arrays are ours (petsc4py kept them)
        self.builds = 0
        self.reuses = 0

    def _sized(self, ip, cols, own_vals, r0, c0, c1) -> tuple:
        n = len(ip) - 1
        kd, ko = nonzero_counts(ip, cols, own_vals, r0, c0, c1)
        nd = int(self.HEADROOM * kd) + 16
        no = int(self.HEADROOM * ko) + 16
        return (np.zeros(n + 1, dtype=IntType), np.full(nd, -1, dtype=IntType), np.empty(nd),
                np.zeros(n + 1, dtype=IntType), np.full(no, -1, dtype=IntType), np.empty(no))

    def update(self, like: PETSc.Mat, pattern, own_vals: np.ndarray) -> PETSc.Mat:
        """Collective. The copy of ``like`` (sizes, ownership) whose own rows have the
        values ``own_vals`` on ``pattern``'s own-row CSR (global columns)."""
        ip = np.asarray(pattern.indptr_petsc)
        cols = np.asarray(pattern.indices_petsc)
        r0 = like.getOwnershipRange()[0]
        c0, c1 = like.getOwnershipRangeColumn()
        arrays = self._arrays
        if arrays is None or len(arrays[0]) != len(ip):
            arrays = self._sized(ip, cols, own_vals, r0, c0, c1)
        nd, no, same = nonzero_split(ip, cols, own_vals, r0, c0, c1, *arrays)
        if nd < 0:  # more entries than the arrays hold: sized anew
            arrays = self._sized(ip, cols, own_vals, r0, c0, c1)
            nd, no, same = nonzero_split(ip, cols, own_vals, r0, c0, c1, *arrays)
        same = same and self._in_place and arrays is self._arrays
        if self.comm.getSize() > 1:  # a new matrix is made on every rank or on none
            same = bool(self.comm.tompi4py().allreduce(int(same), op=MPI.MIN))
        self._arrays = arrays
        if same:
            self.reuses += 1
            self.mat.assemble()  # the values changed in place: a new state for PETSc
            return self.mat
        if self.mat is not None:
            self.mat.destroy()
        dptr, dcols, dvals, optr, ocols, ovals = arrays
        diag = (dptr, dcols[:nd], dvals[:nd])
        if self.comm.getSize() > 1:
            # PETSc renumbers the off-diagonal part's columns in place: it gets a copy
            offd = (optr, ocols[:no].copy(), ovals[:no])
            self.mat = PETSc.Mat().createAIJWithArrays(like.getSizes(), (diag, offd), comm=self.comm)
        else:
            self.mat = PETSc.Mat().createAIJWithArrays(like.getSizes(), diag, comm=self.comm)
        # the values in place later only where PETSc's arrays are ours (petsc4py keeps
        # the arrays it was given, converted only where their types differ)
        kept = self.mat.getAttr("__csr__")
        if kept is None:
            self._in_place = False
        elif self.comm.getSize() == 1:
            self._in_place = np.shares_memory(kept[2], dvals) and kept[0] is dptr
        else:
            self._in_place = (np.shares_memory(kept[0][2], dvals) and np.shares_memory(kept[1][2], ovals)
                              and kept[0][0] is dptr and kept[1][0] is optr)
        self.builds += 1
        return self.mat

    def destroy(self) -> None:
        if self.mat is not None:
            self.mat.destroy()
        self.mat = self._arrays = None


def ensure_petsc_arrays(pattern, n_own: int | None = None) -> None:
    """Cache PETSc-integer copies of a pattern's CSR arrays: the own rows (the first
    ``n_own`` row nodes, all by default) as CSR, the ghost rows as (row, column) lists."""
    if hasattr(pattern, "petsc_own") and pattern.petsc_own == n_own:
        return
    n = pattern.n_nodes if n_own is None else n_own
    indptr, indices = pattern.rows_of(n)
    pattern.indptr_petsc = indptr.astype(IntType)
    pattern.indices_petsc = indices.astype(IntType, copy=False)  # a view where the types agree
    if n < pattern.n_nodes:
        rows = np.repeat(np.arange(3 * n, 3 * pattern.n_nodes), np.diff(pattern.indptr[3 * n:]))
        dof = 3 * pattern.col_map[rows // 3] + rows % 3
        pattern.ghost_rows_petsc = dof.astype(IntType).reshape(-1, 1)
        pattern.ghost_cols_petsc = pattern.indices[len(indices):].astype(IntType).reshape(-1, 1)
    else:
        pattern.ghost_rows_petsc = pattern.ghost_cols_petsc = None
    pattern.petsc_own = n_own


@lru_cache(maxsize=1)
def _libpetsc():
    return ctypes.CDLL(PETSc.__file__)


def set_function_domain_error(snes: PETSc.SNES) -> None:
    """Tell SNES the last function evaluation left the domain (feature-detected).

    petsc4py >= 3.20 wraps SNESSetFunctionDomainError; older ones (Debian's 3.18) do not,
    so call the C function of the already loaded PETSc library directly.
    """
    if hasattr(snes, "setFunctionDomainError"):
        snes.setFunctionDomainError()
        return
    fn = _libpetsc().SNESSetFunctionDomainError
    fn.argtypes = [ctypes.c_void_p]
    fn.restype = ctypes.c_int
    err = fn(ctypes.c_void_p(snes.handle))
    if err:
        raise RuntimeError(f"SNESSetFunctionDomainError returned {err}")


def set_lag_preconditioner(snes: PETSc.SNES, lag: int) -> None:
    """SNESSetLagPreconditioner (feature-detected: petsc4py 3.18 has no wrapper)."""
    if hasattr(snes, "setLagPreconditioner"):
        snes.setLagPreconditioner(int(lag))
        return
    fn = _libpetsc().SNESSetLagPreconditioner
    fn.argtypes = [ctypes.c_void_p, _petsc_int()]
    fn.restype = ctypes.c_int
    if fn(ctypes.c_void_p(snes.handle), int(lag)):
        raise RuntimeError("SNESSetLagPreconditioner failed")


def get_lag_preconditioner(snes: PETSc.SNES) -> int:
    """SNESGetLagPreconditioner (feature-detected)."""
    if hasattr(snes, "getLagPreconditioner"):
        return int(snes.getLagPreconditioner())
    fn = _libpetsc().SNESGetLagPreconditioner
    out = _petsc_int()()
    fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
    fn.restype = ctypes.c_int
    if fn(ctypes.c_void_p(snes.handle), ctypes.byref(out)):
        raise RuntimeError("SNESGetLagPreconditioner failed")
    return int(out.value)


def _petsc_int():
    return ctypes.c_int64 if np.dtype(IntType).itemsize == 8 else ctypes.c_int32


_CONVERGED_DEFAULT = []


def snes_converged_default(snes: PETSc.SNES, its: int, xnorm: float, ynorm: float, fnorm: float) -> int:
    """SNESConvergedDefault's reason for these norms (for a Python convergence test that
    adds to PETSc's own; petsc4py wraps no call of it, so the C function of the loaded
    library is called directly, as for :func:`set_function_domain_error`)."""
    if not _CONVERGED_DEFAULT:
        f = _libpetsc().SNESConvergedDefault
        f.argtypes = [ctypes.c_void_p, _petsc_int(), ctypes.c_double, ctypes.c_double, ctypes.c_double,
                      ctypes.POINTER(ctypes.c_int), ctypes.c_void_p]
        f.restype = ctypes.c_int
        _CONVERGED_DEFAULT.append(f)
    reason = ctypes.c_int(0)
    if _CONVERGED_DEFAULT[0](ctypes.c_void_p(snes.handle), int(its), float(xnorm), float(ynorm), float(fnorm),
                             ctypes.byref(reason), None):
        raise RuntimeError("SNESConvergedDefault failed")
    return reason.value


def has_package(name: str) -> bool:
    try:
        return bool(PETSc.Sys.hasExternalPackage(name))
    except Exception:  # pragma: no cover - very old petsc4py
        return False


def set_direct_solver(ksp: PETSc.KSP, defaults: OptionDefaults, serial: bool) -> None:
    """MUMPS' symmetric LDLᵀ factorisation where PETSc has MUMPS: the fastest in
    docs/solvers.md's table (26-31 % below MUMPS LU). The tangent is the symmetric
    Hessian of the energy; MUMPS' pivoting LDLᵀ also handles it when indefinite.

    Without MUMPS: PETSc's own LU in serial (``serial``), SuperLU_DIST in parallel, else
    block Jacobi with LU blocks (feature detection, not version checks). ``defaults``: the
    solver's OptionDefaults, which hold the MUMPS settings under the KSP's prefix for the
    solver's lifetime.
    """
    ksp.setType("preonly")
    pc = ksp.getPC()
    if has_package("mumps"):
        pc.setType("cholesky")
        pc.setFactorSolverType("mumps")
        # defaults under the KSP's prefix, for this solver's lifetime (OptionDefaults):
        # MUMPS also when an option changes only the PC type, null-pivot detection
        # (ICNTL 24) and 200 % more working space (ICNTL 14) for indefinite tangents
        # (docs/incidents.md#mumps-icntl)
        defaults.set(ksp.getOptionsPrefix() or "", {"pc_factor_mat_solver_type": "mumps",
                                                         "mat_mumps_icntl_24": 1, "mat_mumps_icntl_14": 200})
    elif serial:
        pc.setType("lu")
    elif has_package("superlu_dist"):
        pc.setType("lu")
        pc.setFactorSolverType("superlu_dist")
    else:  # pragma: no cover - PETSc without parallel direct solvers
        ksp.setType("gmres")
        pc.setType("bjacobi")


# -- the options the user gave -------------------------------------------------------------
#: hpccell's own solver options (hpccell/solver.py) and what each takes: a type, or the
#: tuple of its words
OWN_OPTIONS = {"newton_tangent": ("exact", "projected"), "newton_pc_tangent": ("exact", "projected"),
               "newton_ksp_ew": bool, "newton_ksp_ew_finish": float, "newton_nonzero_products": bool}


def check_options(prefixes: tuple[str, ...] = ("", "shift_")) -> str | None:
    """Serial (every rank holds the same options). None when the PETSc options given are
    usable, else one line naming the first bad one: an unknown type (``-pc_type foo``) or
    a value of the wrong type (``-ksp_rtol abc``), found by a solver object of each prefix
    reading the options on PETSC_COMM_SELF before the run writes anything, and hpccell's
    own ``-newton_*`` options (OWN_OPTIONS). Options for objects that only the run
    creates (e.g. ``-mg_coarse_*``) are read, and checked, by the run."""
    given = PETSc.Options().getAll()
    for prefix in prefixes:
        obj = PETSc.SNES().create(PETSc.COMM_SELF) if prefix == "" else PETSc.KSP().create(PETSc.COMM_SELF)
        try:
            obj.setOptionsPrefix(prefix)
            obj.setFromOptions()
        except PETSc.Error as exc:
            return option_error(str(exc), given, prefix)
        finally:
            obj.destroy()
    opts = PETSc.Options()
    for name, kind in OWN_OPTIONS.items():
        if not opts.hasName(name):
            continue
        value = given.get(name)
        try:
            if isinstance(kind, tuple):
                if opts.getString(name) not in kind:
                    return f"PETSc option -{name} {value}: expected {' or '.join(kind)}"
            elif kind is bool:
                opts.getBool(name)
            else:
                opts.getReal(name)
        except PETSc.Error:
            return f"PETSc option -{name} {value}: expected {'a boolean' if kind is bool else 'a number'}"
    return None


def option_error(text: str, given: dict, prefix: str) -> str:
    """One line from a PETSc error's message lines (``[0] ...``): the innermost message,
    the option whose value it names (or the prefix's options when none does)."""
    lines = [ln.split("] ", 1)[1].strip() for ln in text.splitlines() if ln.startswith("[") and "] " in ln]
    lines = [ln for ln in lines if " at " not in ln or not ln.split(" at ")[0].endswith(")")]
    why = lines[-1] if lines else text.splitlines()[0]
    named = [f"-{k} {v}" for k, v in given.items() if v and k.startswith(prefix) and str(v) in why.split()]
    if not named:
        named = [f"-{k}" + (f" {v}" if v else "") for k, v in given.items() if k.startswith(prefix)]
    head = "PETSc option" + ("s " if len(named) != 1 else " ") + ", ".join(named)
    return f"{head}: {why}" + (f" ({lines[-2].split('. ')[0]})" if len(lines) > 1 else "")


def unused_options() -> list[tuple[str, str | None]] | None:
    """Serial. The options given that nothing read (PetscOptionsLeftGet): misspelt, or
    for an object this run does not have, as (name without the dash, value or None). None
    where the library does not offer the call (feature-detected)."""
    try:
        lib = _libpetsc()
        get, restore = lib.PetscOptionsLeftGet, lib.PetscOptionsLeftRestore
    except (OSError, AttributeError):  # pragma: no cover
        return None
    Int = _petsc_int()
    strings = ctypes.POINTER(ctypes.c_char_p)
    for fn in (get, restore):
        fn.argtypes = [ctypes.c_void_p, ctypes.POINTER(Int), ctypes.POINTER(strings), ctypes.POINTER(strings)]
        fn.restype = ctypes.c_int
    n, names, values = Int(), strings(), strings()
    if get(None, ctypes.byref(n), ctypes.byref(names), ctypes.byref(values)):
        return None
    left = [(names[i].decode(), values[i].decode() if values[i] else None) for i in range(n.value)]
    restore(None, ctypes.byref(n), ctypes.byref(names), ctypes.byref(values))
    return left

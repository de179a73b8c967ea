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

from numba import njit

from hpccell.parallel import alltoall_rows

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

    def rigid_body_modes(self, x_local: np.ndarray) -> PETSc.NullSpace:
        """Collective. The six rigid-body modes at positions x (for GAMG's near-null space)."""
        c = self.create_vec()
        c.array[:] = np.asarray(x_local).ravel()
        return PETSc.NullSpace().createRigidBody(c)


class OwnerMatrix:
    """Collective (construction, :meth:`fill`). The PETSc AIJ matrix of the rank's own
    rows, assembled from the block values of its local nodes (:mod:`hpccell.assembly`):
    the own rows' blocks as they are, the ghost rows' blocks (what this rank's pairs add
    to other ranks' nodes) sent to their owners and added there in rank order
    (deterministic, unlike PETSc's assembly stash, whose messages are added in their
    order of arrival). Its structure is that of the local structure it was made for
    (``pattern``, over local nodes whose global ids are ``col_map``), its values refilled
    in place at each :meth:`fill` (the matrix's arrays are this object's:
    MatCreate*AIJWithArrays), so a factorisation's symbolic part is reused while it
    lives."""

    def __init__(self, layout: "Layout", pattern, col_map: np.ndarray):
        mpi = layout.mpi
        self.layout = layout
        n_own = layout.n_local
        col_map = np.asarray(col_map, np.int64)
        rows = np.repeat(np.arange(pattern.n), np.diff(pattern.ptr))
        gc = col_map[pattern.cols]
        ghost = rows >= n_own
        self._own_q, self._ghost_q = np.flatnonzero(~ghost), np.flatnonzero(ghost)
        starts = np.concatenate([[0], np.cumsum(layout.counts)])
        owner = np.searchsorted(starts, col_map[rows[ghost]], side="right") - 1
        got, self._order, self._send, self._recv = alltoall_rows(
            mpi, np.column_stack([col_map[rows[ghost]], gc[ghost]]), owner, with_plan=True)
        width = int(layout.n_global) + 1
        own_keys = rows[~ghost] * width + gc[~ghost]
        got_keys = (got[:, 0] - layout.start) * width + got[:, 1]
        keys = np.unique(np.concatenate([own_keys, got_keys]))
        self.rows, self.gcols = keys // width, keys % width
        self._own_pos = np.searchsorted(keys, own_keys)
        self._ghost_pos = np.searchsorted(keys, got_keys)
        self.blocks = np.zeros((len(keys), 3, 3))
        self._recv_vals = np.empty((len(got), 3, 3))
        self._make()

    def _make(self) -> None:
        """The AIJ arrays (on more than one rank the own columns' part and the others',
        each row's columns sorted) and the matrix on them."""
        layout = self.layout
        n_own = layout.n_local
        own = (self.gcols >= layout.start) & (self.gcols < layout.start + n_own)
        parts = [(own, layout.start)] + ([(~own, 0)] if layout.mpi.size > 1 else [])
        self._parts, arrays = [], []
        for mask, offset in parts:
            q = np.flatnonzero(mask)
            bptr = np.zeros(n_own + 1, np.int64)
            np.cumsum(np.bincount(self.rows[q], minlength=n_own), out=bptr[1:])
            indptr = np.zeros(3 * n_own + 1, IntType)
            np.cumsum(np.repeat(3 * np.diff(bptr), 3), out=indptr[1:])
            cols = np.empty(indptr[-1], IntType)
            _scalar_columns(bptr, self.gcols[q] - offset, indptr, cols)
            vals = np.zeros(indptr[-1])
            self._parts.append((q, bptr, vals))
            arrays.append((indptr, cols, vals))
        n, N = 3 * n_own, 3 * layout.n_global
        if layout.mpi.size == 1:
            self.mat = PETSc.Mat().createAIJWithArrays(((n, N), (n, N)), arrays[0], comm=layout.petsc_comm)
        else:
            # PETSc renumbers the off-diagonal part's columns in place: it gets a copy
            offd = (arrays[1][0], arrays[1][1].copy(), arrays[1][2])
            self.mat = PETSc.Mat().createAIJWithArrays(((n, N), (n, N)), (arrays[0], offd), comm=layout.petsc_comm)
        self.mat.setBlockSize(3)  # (the WithArrays constructors take none; MUMPS' analysis reads it)
        kept = self.mat.getAttr("__csr__")
        values = [kept[2]] if layout.mpi.size == 1 else [kept[0][2], kept[1][2]] if kept is not None else []
        if kept is None or not all(len(a[2]) == 0 or np.shares_memory(k, a[2]) for k, a in zip(values, arrays)):
            raise RuntimeError("petsc4py copied the matrix's arrays: its values cannot be refilled in place")
        self.mat.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
        self.mat.assemble()

    def fill(self, vals: np.ndarray) -> None:
        """Collective. The own rows' values from the local block values ``vals`` (nnz, 3,
        3) of the structure it was made for, plus the ghost rows' from their senders."""
        mpi = self.layout.mpi
        b = self.blocks
        b[:] = 0.0
        add_rows_at(b, self._own_pos, vals[self._own_q])
        if mpi.size > 1:
            send = np.ascontiguousarray(vals[self._ghost_q][self._order])
            mpi.Alltoallv([send, (self._send * 9, None), MPI_DOUBLE],
                          [self._recv_vals, (self._recv * 9, None), MPI_DOUBLE])
            add_rows_at(b, self._ghost_pos, self._recv_vals)
        for q, bptr, out in self._parts:
            _scalar_values(bptr, b[q], out)
        self.mat.assemble()

    def destroy(self) -> None:
        self.mat.destroy()


@njit(cache=True)
def add_rows_at(out, pos, vals):
    """out[pos[t]] += vals[t], in order."""
    for t in range(len(pos)):
        B = out[pos[t]]
        V = vals[t]
        for i in range(3):
            for j in range(3):
                B[i, j] += V[i, j]


@njit(cache=True)
def _scalar_columns(bptr, bcols, indptr, cols):
    for r in range(len(bptr) - 1):
        deg = bptr[r + 1] - bptr[r]
        for i in range(3):
            p = indptr[3 * r + i]
            for t in range(deg):
                base = 3 * bcols[bptr[r] + t]
                for j in range(3):
                    cols[p + 3 * t + j] = base + j


@njit(cache=True)
def _scalar_values(bptr, blocks, out):
    p = 0
    for r in range(len(bptr) - 1):
        for i in range(3):
            for t in range(bptr[r], bptr[r + 1]):
                for j in range(3):
                    out[p] = blocks[t, i, j]
                    p += 1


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

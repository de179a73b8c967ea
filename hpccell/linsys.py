"""The Newton systems a :class:`hpccell.solver.NonlinearSolver` solves, two kinds:

* :class:`TwoLevelSystem` (problems of small cells, the cluster scenes' default): the
  Newton and preconditioner matrices hold only the couplings active at the iterate, as
  block operators over the ranks (:mod:`hpccell.cellpc`), given to SNES as PETSc shell
  matrices; the linear solver is :class:`hpccell.cellpc.TruncatedCG` with the
  two-level preconditioner, which keep their state across list rebuilds;
* :class:`AssembledSystem` (single bodies, cells too fine for dense blocks, or PETSc's
  own solvers chosen by option, e.g. ``-ksp_type preonly -pc_type cholesky``): PETSc AIJ
  matrices of the rank's own rows (:class:`hpccell.petsc.OwnerMatrix`) on the structure
  of every candidate coupling, fixed between list rebuilds, with MUMPS' LDLᵀ by default.

Both fill their matrices from the problem's block-sparse tangent
(:meth:`hpccell.problem.Problem.prepare_tangent`) at each Jacobian.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hpccell import cellpc
from hpccell.coarse import MODES, CoarseLevel, rigid_modes
from hpccell.halo import GhostExchange
from hpccell.petsc import OwnerMatrix, PETSc, set_direct_solver


@dataclass
class CellView:
    """The cells a rank's local nodes belong to (its own cells, then its halo cells):
    their global ids, node ranges over the local nodes, owner ranks, the global id of
    every local node, and the cell pairs this rank computes (global ids)."""
    ids: np.ndarray
    node_ptr: np.ndarray
    owners: np.ndarray
    col_map: np.ndarray
    pairs: np.ndarray
    n_own_cells: int

    @classmethod
    def own(cls, ids, node_ptr, rank: int, start: int) -> "CellView":
        """The own cells alone (no halo, no pairs)."""
        n = int(node_ptr[-1]) if len(node_ptr) else 0
        return cls(np.asarray(ids, np.int64), np.asarray(node_ptr, np.int64), np.full(len(ids), rank, np.int64),
                   start + np.arange(n, dtype=np.int64), np.empty((0, 2), np.int64), len(ids))


class _Buffers:
    """Value arrays (nnz, 3, 3) kept between Jacobians while they are large enough (with
    headroom), so that a structure that changes by a few blocks allocates nothing."""

    HEADROOM = 1.2

    def __init__(self):
        self._bufs = {}

    def get(self, name: str, nnz: int) -> np.ndarray:
        b = self._bufs.get(name)
        if b is None or len(b) < nnz or len(b) > 2 * self.HEADROOM * nnz + 64:
            b = self._bufs[name] = np.empty((int(self.HEADROOM * nnz) + 16, 3, 3))
        return b[:nnz]

    def nbytes(self) -> int:
        return sum(b.nbytes for b in self._bufs.values())


def fill_tangents(solver, x: np.ndarray, vals, pvals) -> None:
    """The solver's Newton tangent into ``vals`` and its preconditioner's into ``pvals``
    (None: the same matrix), by their modes (exact or projected)."""
    pb = solver.problem
    if pvals is not None and solver.tangent_mode == "exact" and solver.pc_tangent == "projected":
        pb.tangents(x, vals, pvals)  # both in one pass
        return
    pb.tangent(x, vals, psd=solver.tangent_mode == "projected")
    if pvals is not None:
        pb.tangent(x, pvals, psd=solver.pc_tangent == "projected")


class TwoLevelSystem:
    """Collective (construction, :meth:`set_view`, :meth:`fill`). See the module."""

    kind = "two-level"

    def __init__(self, solver, node_ptr: np.ndarray, held: np.ndarray | None, view: CellView):
        self.solver = s = solver
        s.problem.active_structure = True
        self.cells = cellpc.CellLayout(node_ptr, held)
        n_own = s.layout.n_local
        self.A_op = cellpc.BlockOperator(n_own, s.exchange)
        self.P_op = cellpc.BlockOperator(n_own, s.exchange) if s.pc_tangent != s.tangent_mode else None
        self.J = cellpc.shell_matrix(s.layout, self.A_op)
        self.P = cellpc.shell_matrix(s.layout, self.P_op) if self.P_op is not None else self.J
        self.krylov = cellpc.TruncatedCG()
        self.krylov.products = self._products
        self.coarse = CoarseLevel(s.mpi, s.prefix, s.defaults)
        self.pc = cellpc.TwoLevelPC(self.cells, self.coarse, s.mpi)
        self.buffers = _Buffers()
        self._qex = None
        self.set_view(view)

    def configure(self, ksp) -> None:
        cellpc.configure_two_level(ksp, self.krylov, self.pc)

    def _products(self, M):
        if M.handle == self.J.handle:
            return self.A_op
        if M.handle == self.P.handle:
            return self.P_op or self.A_op
        return M

    def set_view(self, view: CellView) -> None:
        """Collective. The cells of the local nodes (at each list rebuild): the coarse
        structure, the node-to-cell map, the exchange of the ghost nodes' coarse rows."""
        s = self.solver
        self.view = view
        self.coarse.set_structure(view.ids[:view.n_own_cells], view.ids, view.pairs)
        n_ext = int(view.node_ptr[-1]) if len(view.node_ptr) else 0
        self.cell_of_ext = np.repeat(np.arange(len(view.ids)), np.diff(view.node_ptr)) if len(view.ids) else \
            np.empty(0, np.int64)
        if len(self.cell_of_ext) < n_ext:
            self.cell_of_ext = np.concatenate([self.cell_of_ext, np.full(n_ext - len(self.cell_of_ext), -1)])
        if self._qex is not None:
            self._qex.destroy()
        self._qex = GhostExchange(s.layout, view.col_map[s.layout.n_local:], width=3 * MODES) \
            if s.exchange is not None else None
        for op in (self.A_op, self.P_op):
            if op is not None:
                op.exchange = s.exchange

    def fill(self, x: np.ndarray, x_own: np.ndarray, lagged: bool) -> None:
        """Collective. The matrices at the local positions x; the preconditioner's data
        unless it is lagged."""
        s = self.solver
        pat = s.problem.prepare_tangent(x)
        vals = self.buffers.get("A", pat.nnz)
        pvals = self.buffers.get("P", pat.nnz) if self.P_op is not None else None
        fill_tangents(s, x, vals, pvals)
        self.A_op.set(pat, vals, s.exchange)
        if self.P_op is not None:
            self.P_op.set(pat, pvals, s.exchange)
        self.J.assemble()
        if self.P is not self.J:
            self.P.assemble()
        if not lagged:
            self._prepare_pc(pat, pvals if pvals is not None else vals, x_own)

    def _prepare_pc(self, pat, pvals, x_own) -> None:
        s, view = self.solver, self.view
        Q = rigid_modes(x_own, self.cells.node_ptr)
        if self._qex is not None:
            Q_ext = self._qex.forward(Q.reshape(len(Q), 3 * MODES)).reshape(-1, 3, MODES).copy()
        else:
            Q_ext = Q
        mpi, n_own = s.mpi, s.layout.n_local

        def extra():
            if mpi.size == 1:
                return None
            return cellpc.ghost_cell_blocks(mpi, pat, pvals, n_own, view.col_map, self.cell_of_ext, view.owners,
                                            s.layout.start)
        self.pc.prepare(pat, pvals, Q_ext, self.cell_of_ext, extra)

    def rebuild(self) -> None:
        """After the problem's terms changed (a list rebuild): nothing to make again (the
        structure follows the Jacobian); the cells' view comes with :meth:`set_view`."""

    def stats(self) -> dict:
        return {"krylov_exits": dict(self.krylov.exits), "blocks_clamped": self.pc.clamped,
                "coarse_unknowns": self.coarse.n}

    def nbytes(self) -> dict:
        return {"values": self.buffers.nbytes(), "cell_blocks": self.pc.fine.nbytes(),
                "coarse": self.coarse.nbytes()}

    def destroy(self) -> None:
        if self._qex is not None:
            self._qex.destroy()
        self.coarse.destroy()
        for M in {id(self.J): self.J, id(self.P): self.P}.values():
            M.destroy()
        self.krylov = self.pc = self.solver = None


class AssembledSystem:
    """Collective (construction, :meth:`rebuild`, :meth:`fill`). See the module."""

    kind = "assembled"

    def __init__(self, solver):
        self.solver = s = solver
        s.problem.active_structure = False
        self.A = self.Pm = None
        self._make()

    def _col_map(self) -> np.ndarray:
        s = self.solver
        own = s.layout.start + np.arange(s.layout.n_local, dtype=np.int64)
        ghosts = s.exchange.ghost_nodes if s.exchange is not None else np.empty(0, np.int64)
        return np.concatenate([own, ghosts])

    def _make(self) -> None:
        s = self.solver
        pat = s.problem.candidate_pattern()
        for M in (self.A, self.Pm):
            if M is not None:
                M.destroy()
        self.A = OwnerMatrix(s.layout, pat, self._col_map())
        self.Pm = OwnerMatrix(s.layout, pat, self._col_map()) if s.pc_tangent != s.tangent_mode else None
        self.vals = np.zeros((pat.nnz, 3, 3))
        self.pvals = np.zeros((pat.nnz, 3, 3)) if self.Pm is not None else None
        self.J = self.A.mat
        self.P = self.Pm.mat if self.Pm is not None else self.J

    def drop_preconditioner_matrix(self) -> None:
        """Another linear solver chosen by option solves with the preconditioner's matrix,
        which must then be the Newton matrix."""
        if self.Pm is not None:
            self.Pm.destroy()
        self.Pm, self.pvals, self.P = None, None, self.J

    def configure(self, ksp) -> None:
        s = self.solver
        set_direct_solver(ksp, s.defaults, s.mpi.size == 1)

    def fill(self, x: np.ndarray, x_own: np.ndarray, lagged: bool) -> None:
        s = self.solver
        pat = s.problem.prepare_tangent(x)
        if pat.nnz != len(self.vals):  # pragma: no cover - the structure is fixed between rebuilds
            raise RuntimeError("the assembled structure changed without a rebuild")
        fill_tangents(s, x, self.vals, self.pvals)
        self.A.fill(self.vals)
        if self.Pm is not None:
            self.Pm.fill(self.pvals)

    def rebuild(self) -> None:
        """Collective. New matrices for the problem's new candidate structure."""
        self._make()

    def stats(self) -> dict:
        return {}

    def nbytes(self) -> dict:
        return {"values": self.vals.nbytes + (self.pvals.nbytes if self.pvals is not None else 0)}

    def destroy(self) -> None:
        for M in (self.A, self.Pm):
            if M is not None:
                M.destroy()
        self.A = self.Pm = self.solver = None


def wants_assembled(prefix: str) -> bool:
    """Did the options choose one of PETSc's own KSPs or PCs for the Newton system?"""
    opts = PETSc.Options(prefix)
    return any(opts.hasName(k) and opts.getString(k) != "python" for k in ("ksp_type", "pc_type"))

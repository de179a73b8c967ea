"""The local mechanical problem: terms + Dirichlet constraints on one rank's nodes.

Pure numpy: it evaluates energy, residual and tangent of the terms on local arrays and
imposes the constraints; :mod:`hpccell.solver` wraps it with PETSc and MPI reductions.
"""
from __future__ import annotations

import numpy as np

from hpccell.physics.base import Term, TermContext
from hpccell.physics.dirichlet import Dirichlet
from hpccell.sparsity import Pattern


class Problem:
    """``n_nodes`` local nodes: the rank's ``n_own`` own nodes first, then its ghost nodes
    (surface nodes of halo cells; none on one rank). ``col_map`` (local → global node,
    default ``node_offset + i``) and ``extra`` (couplings other ranks add into own rows)
    go to the :class:`Pattern`. Constraints are on own nodes; ``set_ghost_fixed`` tells
    which ghost DOFs their owners prescribe, so the rows and columns this rank adds for
    them stay zero."""

    def __init__(self, n_nodes: int, terms: list[Term], constraints: list[Dirichlet] = (),
                 node_offset: int = 0, n_own: int | None = None, col_map: np.ndarray | None = None,
                 extra: np.ndarray | None = None):
        self.n_nodes = n_nodes
        self.n_own = n_nodes if n_own is None else int(n_own)
        self.terms = list(terms)
        self.node_offset = node_offset
        self.col_map = col_map
        self.extra = extra
        self.pattern_builds = 0
        self.ghost_fixed = np.empty(0, np.int64)
        self._constraints = list(constraints)
        self.rebuild_pattern()
        self.counts = {t.name: {"energy": 0, "residual": 0, "tangent": 0} for t in self.terms}

    def rebuild_pattern(self, col_map: np.ndarray | None = None, extra: np.ndarray | None = None,
                        n_nodes: int | None = None) -> None:
        """Sparsity pattern from the terms' current couplings; terms rebind their maps.

        Called at construction and whenever a term's candidate set changed (contact and
        adhesion pairs) or the ghost nodes did (new ``n_nodes``, ``col_map``, ``extra``);
        the solver then needs ``NonlinearSolver.reset_pattern``.
        """
        if n_nodes is not None:
            self.n_nodes = int(n_nodes)
        if col_map is not None:
            self.col_map = col_map
        if extra is not None:
            self.extra = extra
        pairs = [t.node_pairs() for t in self.terms]
        pairs = np.concatenate(pairs) if pairs else np.empty((0, 2), np.int64)
        self.pattern = Pattern(self.n_nodes, pairs, col_offset=self.node_offset, col_map=self.col_map,
                               extra=self.extra)
        for t in self.terms:
            t.bind(self.pattern)
        self._mask_key = None
        self.ghost_fixed = np.empty(0, np.int64)  # for the new ghosts: set again by the run
        self.set_constraints(self._constraints)
        self.pattern_builds += 1

    def ghost_row_pairs(self) -> np.ndarray:
        """(k, 2) global (row node, column node) couplings of the ghost rows: what the
        owners of the ghost nodes must add to their patterns."""
        pat = self.pattern
        a = np.arange(self.n_own, self.n_nodes)
        deg = pat.node_ptr[a + 1] - pat.node_ptr[a]
        rows = np.repeat(pat.col_map[a], deg)
        cols = pat.node_cols[pat.node_ptr[self.n_own]:pat.node_ptr[self.n_nodes]]
        return np.column_stack([rows, cols])

    # -- constraints ---------------------------------------------------------------
    def set_ghost_fixed(self, dofs: np.ndarray) -> None:
        """Local DOFs (3·ghost node + component) their owners prescribe."""
        dofs = np.asarray(dofs, dtype=np.int64)
        if not np.array_equal(dofs, self.ghost_fixed):
            self.ghost_fixed = dofs
            self._mask_key = None
            self.set_constraints(self._constraints)

    def set_constraints(self, constraints: list[Dirichlet]) -> None:
        """Prescribed values; the matrix masks are rebuilt only when the set of fixed DOFs
        (or the pattern) changed, so moving prescribed nodes each step is cheap."""
        self._constraints = list(constraints)
        dofs, self.fixed_values = Dirichlet.merge(constraints)
        if getattr(self, "_mask_key", None) == (id(self.pattern), dofs.tobytes()):
            self.fixed_dofs = dofs
            return
        self.fixed_dofs = dofs
        self._mask_key = (id(self.pattern), dofs.tobytes())
        pat = self.pattern
        every = np.concatenate([dofs, self.ghost_fixed])
        if len(every):
            rows = np.repeat(np.arange(3 * self.n_nodes), np.diff(pat.indptr))
            fixed_global = 3 * pat.col_map[every // 3] + every % 3
            in_row = np.isin(rows, every)
            in_col = np.isin(pat.indices, fixed_global)
            self._zero_pos = np.nonzero(in_row | in_col)[0]
            self._diag_pos = pat.dof_diagonal()[dofs]
        else:
            self._zero_pos = np.empty(0, np.int64)
            self._diag_pos = np.empty(0, np.int64)

    def apply_constraints(self, x: np.ndarray) -> None:
        """Set the constrained DOFs of x (n, 3) to their prescribed values."""
        x.reshape(-1)[self.fixed_dofs] = self.fixed_values

    # -- evaluation ----------------------------------------------------------------
    def update(self, ctx: TermContext) -> None:
        for t in self.terms:
            t.update(ctx)

    def energy(self, x: np.ndarray) -> float:
        e = 0.0
        for t in self.terms:
            self.counts[t.name]["energy"] += 1
            e += t.energy(x)
            if not np.isfinite(e):
                return np.inf
        return e

    def residual(self, x: np.ndarray, r: np.ndarray) -> bool:
        """Fill r (n, 3); False on a domain error (r then zero)."""
        r[:] = 0.0
        for t in self.terms:
            self.counts[t.name]["residual"] += 1
            if not t.add_residual(x, r):
                r[:] = 0.0
                return False
        flat = r.reshape(-1)
        flat[self.fixed_dofs] = x.reshape(-1)[self.fixed_dofs] - self.fixed_values
        flat[self.ghost_fixed] = 0.0  # the owner's row: x − x̄ there
        return True

    def tangent(self, x: np.ndarray, vals: np.ndarray, psd: bool = False) -> None:
        """The tangent's values on the pattern; ``psd``: each term's positive
        semi-definite version (Term.add_tangent_psd)."""
        vals[:] = 0.0
        for t in self.terms:
            self.counts[t.name]["tangent"] += 1
            if psd:
                t.add_tangent_psd(x, vals)
            else:
                t.add_tangent(x, vals)
        vals[self._zero_pos] = 0.0
        vals[self._diag_pos] = 1.0

    def tangents(self, x: np.ndarray, vals: np.ndarray, pvals: np.ndarray) -> None:
        """The exact tangent into ``vals`` and the positive semi-definite one into
        ``pvals`` (Term.add_tangents: one pass where a term can), as ``tangent`` twice."""
        vals[:] = 0.0
        pvals[:] = 0.0
        for t in self.terms:
            self.counts[t.name]["tangent"] += 2
            t.add_tangents(x, vals, pvals)
        for v in (vals, pvals):
            v[self._zero_pos] = 0.0
            v[self._diag_pos] = 1.0

    def term(self, name: str) -> Term | None:
        for t in self.terms:
            if t.name == name:
                return t
        return None

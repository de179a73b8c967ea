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
    def __init__(self, n_nodes: int, terms: list[Term], constraints: list[Dirichlet] = (),
                 node_offset: int = 0):
        self.n_nodes = n_nodes
        self.terms = list(terms)
        self.node_offset = node_offset
        self.pattern_builds = 0
        self._constraints = list(constraints)
        self.rebuild_pattern()
        self.counts = {t.name: {"energy": 0, "residual": 0, "tangent": 0} for t in self.terms}

    def rebuild_pattern(self) -> None:
        """Sparsity pattern from the terms' current couplings; terms rebind their maps.

        Called at construction and whenever a term's candidate set changed (contact and
        adhesion pairs); the solver then needs ``NonlinearSolver.reset_pattern``.
        """
        pairs = [t.node_pairs() for t in self.terms]
        pairs = np.concatenate(pairs) if pairs else np.empty((0, 2), np.int64)
        self.pattern = Pattern(self.n_nodes, pairs, col_offset=self.node_offset)
        for t in self.terms:
            t.bind(self.pattern)
        self.set_constraints(self._constraints)
        self.pattern_builds += 1

    # -- constraints ---------------------------------------------------------------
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
        if len(self.fixed_dofs):
            rows = np.repeat(np.arange(3 * self.n_nodes), np.diff(pat.indptr))
            fixed_global = self.fixed_dofs + 3 * self.node_offset
            in_row = np.isin(rows, self.fixed_dofs)
            in_col = np.isin(pat.indices, fixed_global)
            self._zero_pos = np.nonzero(in_row | in_col)[0]
            self._diag_pos = pat.dof_diagonal()[self.fixed_dofs]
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
        return True

    def tangent(self, x: np.ndarray, vals: np.ndarray) -> None:
        vals[:] = 0.0
        for t in self.terms:
            self.counts[t.name]["tangent"] += 1
            t.add_tangent(x, vals)
        vals[self._zero_pos] = 0.0
        vals[self._diag_pos] = 1.0

    def term(self, name: str) -> Term | None:
        for t in self.terms:
            if t.name == name:
                return t
        return None

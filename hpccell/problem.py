"""The local mechanical problem: terms + Dirichlet constraints on one rank's nodes.

Pure numpy (no PETSc, no MPI): it evaluates energy, residual and tangent of the terms on
local arrays and imposes the constraints; :mod:`hpccell.solver` wraps it with PETSc and
MPI reductions. The tangent is block-sparse (:mod:`hpccell.assembly`) over the local
nodes: the static terms' couplings (a structure made once per set of terms) and, at
each Jacobian, those of the dynamic terms (contact, adhesion): with
``active_structure`` the elements active at that state only (the two-level solver,
whose matrices hold no zero block of a contact that does not touch), else every
candidate element (a structure fixed between list rebuilds, for a factorisation).
"""
from __future__ import annotations

import numpy as np

from hpccell import assembly as asm
from hpccell.physics.base import Maps, Term, TermContext
from hpccell.physics.dirichlet import Dirichlet

_NO_REMAP = np.empty(0, np.int64)


class Problem:
    """``n_nodes`` local nodes: the rank's ``n_own`` own nodes first, then its ghost nodes
    (surface nodes of halo cells; none on one rank). Constraints are on own nodes;
    ``set_ghost_fixed`` tells which ghost DOFs their owners prescribe, so the rows and
    columns this rank adds for them stay zero."""

    def __init__(self, n_nodes: int, terms: list[Term], constraints: list[Dirichlet] = (), n_own: int | None = None):
        self.n_own = n_nodes if n_own is None else int(n_own)
        self.active_structure = False
        self.structure_builds = 0  # structures made (static ones and the candidates')
        self.ghost_fixed = np.empty(0, np.int64)
        self._constraints = list(constraints)
        self._static_key = None
        self.pattern = None
        self.counts = {}
        self.set_terms(terms, n_nodes)

    # -- the terms and their structures --------------------------------------------------------
    def set_terms(self, terms: list[Term], n_nodes: int | None = None) -> None:
        """The terms (and the local node count, when the ghosts changed): the static
        structure is rebuilt only when the static terms or the nodes changed."""
        self.terms = list(terms)
        if n_nodes is not None:
            self.n_nodes = int(n_nodes)
        static = [t for t in self.terms if not t.dynamic]
        key = (self.n_nodes, tuple(id(t) for t in static))
        if key != self._static_key:
            self._static_key = key
            self.static, _ = asm.union(self.n_nodes, [t.elements() for t in static])
            self._static_maps = {id(t): self.static.block_map(t.elements()) for t in static}
            self.structure_builds += 1
            self._fixed_mask = None
        self._candidates = None  # the dynamic terms' candidates' structure, made when asked
        self.pattern = self.static
        for t in self.terms:
            self.counts.setdefault(t.name, {"energy": 0, "residual": 0, "tangent": 0})
        self.ghost_fixed = np.empty(0, np.int64)  # for the new ghosts: set again by the run
        self.set_constraints(self._constraints)

    @property
    def dynamic_terms(self) -> list[Term]:
        return [t for t in self.terms if t.dynamic]

    def candidate_pattern(self) -> asm.BlockPattern:
        """The static structure plus every candidate element of the dynamic terms (made
        once per set of terms): the structure of an assembled matrix."""
        if self._candidates is None:
            dynamic = self.dynamic_terms
            self._candidates = asm.union(self.n_nodes, [t.elements() for t in dynamic], self.static) \
                if dynamic else (self.static, _NO_REMAP)
            self.structure_builds += 1
        return self._candidates[0]

    def prepare_tangent(self, x: np.ndarray) -> asm.BlockPattern:
        """Collective-free. The block structure of the tangent at x (``self.pattern``) and
        every term's maps into it: the static structure plus the dynamic terms' active
        elements (``active_structure``) or their candidates (a structure made once per
        set of terms). The values must be on this structure."""
        dynamic = self.dynamic_terms
        active = {id(t): t.active_elements(x) for t in dynamic}
        if self.active_structure:
            pat, pos = asm.union(self.n_nodes, list(active.values()), self.static) if dynamic \
                else (self.static, _NO_REMAP)
        else:
            self.candidate_pattern()
            pat, pos = self._candidates
        self._maps = {}
        for t in self.terms:
            if t.dynamic:
                self._maps[id(t)] = Maps(pat.block_map(active[id(t)]), _NO_REMAP)
            else:
                self._maps[id(t)] = Maps(self._static_maps[id(t)], pos)
        if pat is not self.pattern:
            self.pattern = pat
            self._fixed_mask = None
        return pat

    # -- constraints ---------------------------------------------------------------
    def set_ghost_fixed(self, dofs: np.ndarray) -> None:
        """Local DOFs (3·ghost node + component) their owners prescribe."""
        dofs = np.asarray(dofs, dtype=np.int64)
        if not np.array_equal(dofs, self.ghost_fixed):
            self.ghost_fixed = dofs
            self._fixed_mask = None

    def set_constraints(self, constraints: list[Dirichlet]) -> None:
        """Prescribed values (moving prescribed nodes each step is cheap: the mask of fixed
        DOFs is made again only when the set changes)."""
        self._constraints = list(constraints)
        dofs, self.fixed_values = Dirichlet.merge(constraints)
        if not np.array_equal(dofs, getattr(self, "fixed_dofs", None)):
            self._fixed_mask = None
        self.fixed_dofs = dofs

    def fixed_mask(self) -> np.ndarray | None:
        """(n_nodes, 3) bool: the own fixed DOFs and the ghost DOFs their owners fix; None
        when there are none."""
        if self._fixed_mask is None:
            every = np.concatenate([self.fixed_dofs, self.ghost_fixed])
            if len(every):
                m = np.zeros(3 * self.n_nodes, bool)
                m[every] = True
                self._fixed_mask = m.reshape(-1, 3)
            else:
                self._fixed_mask = False
        return None if self._fixed_mask is False else self._fixed_mask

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
        """The tangent's blocks ``vals`` (nnz, 3, 3) on ``self.pattern`` (made by
        :meth:`prepare_tangent` at x); ``psd``: each term's positive semi-definite
        version (Term.add_tangent_psd)."""
        vals[:] = 0.0
        for t in self.terms:
            self.counts[t.name]["tangent"] += 1
            if psd:
                t.add_tangent_psd(x, vals, self._maps[id(t)])
            else:
                t.add_tangent(x, vals, self._maps[id(t)])
        self._fix(vals)

    def tangents(self, x: np.ndarray, vals: np.ndarray, pvals: np.ndarray) -> None:
        """The exact tangent into ``vals`` and the positive semi-definite one into
        ``pvals`` (Term.add_tangents: one pass where a term can), as ``tangent`` twice."""
        vals[:] = 0.0
        pvals[:] = 0.0
        for t in self.terms:
            self.counts[t.name]["tangent"] += 2
            t.add_tangents(x, vals, pvals, self._maps[id(t)])
        self._fix(vals)
        self._fix(pvals)

    def _fix(self, vals: np.ndarray) -> None:
        mask = self.fixed_mask()
        if mask is not None:
            asm.apply_fixed(self.pattern.ptr, self.pattern.cols, vals, mask, self.n_own)

    def term(self, name: str) -> Term | None:
        for t in self.terms:
            if t.name == name:
                return t
        return None

"""The interface every physical term implements, and the state it reads."""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np


class DomainError(ArithmeticError):
    """A state outside the energy's domain (J <= 0): energy +inf, not a NaN."""


@dataclass
class TermContext:
    """What changes from step to step and is shared by the terms (local arrays).

    ``time`` and ``dt`` in hours; ``x_prev`` (n, 3) node positions at the start of the
    step (µm), the anchor of the drag term.
    """

    time: float = 0.0
    dt: float = 1.0
    x_prev: np.ndarray | None = None


class Maps(NamedTuple):
    """Where a term's element blocks go in the values (nnz, 3, 3) of the tangent's block
    structure (:mod:`hpccell.assembly`): ``bmap`` (m, k²) the positions of the node
    blocks of each of the term's elements (those of :meth:`Term.elements`, or of
    :meth:`Term.active_elements` for a dynamic term) and ``remap`` the position of each
    of those in the structure the values are on (empty: the positions as they are)."""
    bmap: np.ndarray
    remap: np.ndarray


class Term(ABC):
    """One contribution to the total potential.

    Subclasses set ``name`` and implement ``energy``, ``add_residual`` and
    ``add_tangent``. The tangent is a block-sparse matrix of 3x3 node blocks
    (:mod:`hpccell.assembly`): ``elements`` declares the term's elements, (m, k) local
    nodes each of whose node blocks the tangent may fill. A *static* term's elements
    never change while it lives (a cell's tets, the nodes of a diagonal term); a
    *dynamic* one (``dynamic = True``: contact, adhesion) declares every element it may
    couple (its candidates) and, at each Jacobian, those that have a tangent at x
    (``active_elements``), in the order its kernels take them. The tangent methods get
    the :class:`Maps` of those elements into the values.
    """

    name = "term"
    #: whether the couplings follow the state (``active_elements`` at each Jacobian)
    dynamic = False

    def elements(self) -> np.ndarray:
        """(m, k) local nodes of the elements whose node blocks the tangent fills (a
        dynamic term: every element it may couple)."""
        return np.empty((0, 1), dtype=np.int64)

    def active_elements(self, x: np.ndarray) -> np.ndarray:
        """(m, k) the elements with a tangent at x (a dynamic term; a static one: all)."""
        return self.elements()

    def update(self, ctx: TermContext) -> None:
        """Take the step's time, Δt and anchor; default: nothing depends on them."""

    @abstractmethod
    def energy(self, x: np.ndarray) -> float:
        """The term's energy at x (nN·µm); +inf outside its domain."""

    @abstractmethod
    def add_residual(self, x: np.ndarray, r: np.ndarray) -> bool:
        """Add the gradient into r (n, 3); return False on a domain error."""

    @abstractmethod
    def add_tangent(self, x: np.ndarray, vals: np.ndarray, maps: Maps) -> None:
        """Add the Hessian into the block values ``vals`` (nnz, 3, 3) through ``maps``."""

    def add_tangent_psd(self, x: np.ndarray, vals: np.ndarray, maps: Maps) -> None:
        """Add a positive semi-definite version of the Hessian (for the preconditioner or
        a projected Newton step); default: the Hessian itself (a term that is convex)."""
        self.add_tangent(x, vals, maps)

    def add_tangents(self, x: np.ndarray, vals: np.ndarray, pvals: np.ndarray, maps: Maps) -> None:
        """Add the Hessian into ``vals`` and its positive semi-definite version into
        ``pvals``; a term that computes both from the same pass overrides this."""
        self.add_tangent(x, vals, maps)
        self.add_tangent_psd(x, pvals, maps)

"""The interface every physical term implements, and the state it reads."""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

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


class Term(ABC):
    """One contribution to the total potential.

    Subclasses set ``name`` and implement ``energy``, ``add_residual`` and
    ``add_tangent``; ``node_pairs`` declares the off-diagonal node couplings the tangent
    needs (the diagonal 3x3 blocks are always in the pattern); ``bind`` receives the
    assembled pattern once so the term can build its scatter map into the CSR values.
    """

    name = "term"

    def node_pairs(self) -> np.ndarray:
        """(k, 2) local node pairs (i, j) whose 3x3 blocks the tangent fills."""
        return np.empty((0, 2), dtype=np.int64)

    def bind(self, pattern) -> None:
        """Receive the assembled pattern (terms with off-diagonal blocks build maps here)."""
        self.pattern = pattern

    def update(self, ctx: TermContext) -> None:
        """Take the step's time, Δt and anchor; default: nothing depends on them."""

    @abstractmethod
    def energy(self, x: np.ndarray) -> float:
        """The term's energy at x (nN·µm); +inf outside its domain."""

    @abstractmethod
    def add_residual(self, x: np.ndarray, r: np.ndarray) -> bool:
        """Add the gradient into r (n, 3); return False on a domain error."""

    @abstractmethod
    def add_tangent(self, x: np.ndarray, vals: np.ndarray) -> None:
        """Add the Hessian into the CSR values array of ``self.pattern``."""

    def add_tangent_psd(self, x: np.ndarray, vals: np.ndarray) -> None:
        """Add a positive semi-definite version of the Hessian (for the preconditioner or
        a projected Newton step); default: the Hessian itself (a term that is convex)."""
        self.add_tangent(x, vals)

    def add_tangents(self, x: np.ndarray, vals: np.ndarray, pvals: np.ndarray) -> None:
        """Add the Hessian into ``vals`` and its positive semi-definite version into
        ``pvals``; a term that computes both from the same pass overrides this."""
        self.add_tangent(x, vals)
        self.add_tangent_psd(x, pvals)

"""Dirichlet constraints on named node sets: the constrained DOFs keep prescribed values.

Not an energy term: the solver imposes x_i = x̄_i by replacing the constrained residual
rows with x_i − x̄_i and the matching matrix rows and columns with the identity. The
initial guess of every solve already satisfies the constraint, so dropping the columns is
exact.
"""
from __future__ import annotations

import numpy as np


class Dirichlet:
    def __init__(self, nodes: np.ndarray, values: np.ndarray, components=(0, 1, 2)):
        nodes = np.asarray(nodes, dtype=np.int64)
        comps = np.asarray(components, dtype=np.int64)
        self.dofs = (3 * nodes[:, None] + comps[None, :]).ravel()
        self.values = np.asarray(values, dtype=float).reshape(len(nodes), 3)[:, comps].ravel()

    @staticmethod
    def merge(constraints: list["Dirichlet"]) -> tuple[np.ndarray, np.ndarray]:
        if not constraints:
            return np.empty(0, dtype=np.int64), np.empty(0)
        dofs = np.concatenate([c.dofs for c in constraints])
        vals = np.concatenate([c.values for c in constraints])
        dofs, idx = np.unique(dofs, return_index=True)
        return dofs, vals[idx]

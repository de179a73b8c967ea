"""Rigid frictionless plates as penalty half-spaces with a prescribed motion.

A plate is a plane through ``point`` with unit ``normal`` pointing into the body. The
gap of surface node a is d_a = n·(x_a − p); its penetration π_a = ⟨−d_a⟩. The energy is
the nodal quadrature of κ/2 ∫ π² dS over the reference surface:

    E = κ/2 Σ_a A_a π_a²,   r_a = −κ A_a π_a n,   K_aa = κ A_a H(π_a) n ⊗ n,

A_a the node's reference tributary area (µm²), κ in kPa/µm (nN/µm³). The reaction
force on a plate is Σ_a κ A_a π_a (nN), pushing it along −n.
"""
from __future__ import annotations

import numpy as np

from hpccell.physics.base import Maps, Term
from hpccell.assembly import add_node_blocks


class Plates(Term):
    name = "plates"

    def __init__(self, nodes: np.ndarray, areas: np.ndarray, normals, points, penalty: float):
        self.nodes = np.asarray(nodes, dtype=np.int64)
        self.areas = np.asarray(areas, dtype=float)
        self.normals = np.asarray(normals, dtype=float).reshape(-1, 3)
        self.normals = self.normals / np.linalg.norm(self.normals, axis=1, keepdims=True)
        self.points = np.asarray(points, dtype=float).reshape(-1, 3).copy()
        if penalty <= 0:
            raise ValueError("plate penalty must be > 0")
        self.kappa = float(penalty)
        self._nn = np.einsum("pi,pj->pij", self.normals, self.normals).reshape(-1, 9)

    def set_points(self, points) -> None:
        self.points[:] = np.asarray(points, dtype=float).reshape(-1, 3)

    def elements(self):
        return self.nodes[:, None]

    def penetration(self, x) -> np.ndarray:
        """(n_plates, n_nodes) penetration ⟨−d⟩ (µm)."""
        xs = x[self.nodes]
        d = np.einsum("pk,npk->pn", self.normals, xs[:, None, :] - self.points[None, :, :])
        return np.maximum(-d, 0.0)

    def forces(self, x) -> np.ndarray:
        """Reaction force magnitude on each plate (nN)."""
        return self.kappa * self.penetration(x) @ self.areas

    def energy(self, x):
        pen = self.penetration(x)
        return 0.5 * self.kappa * float((pen**2 @ self.areas).sum())

    def add_residual(self, x, r):
        pen = self.penetration(x)
        f = -self.kappa * (pen * self.areas).T @ self.normals  # (n_nodes, 3)
        np.add.at(r, self.nodes, f)
        return True

    def add_tangent(self, x, vals, maps: Maps):
        active = (self.penetration(x) > 0).astype(float)  # (p, n)
        blocks = self.kappa * (active * self.areas).T @ self._nn  # (n, 9)
        add_node_blocks(vals, maps.bmap, maps.remap, blocks.reshape(-1, 3, 3))

"""A rigid spherical shell around the cells (confinement), as a penalty on the surface
nodes that leave it: centre c, radius R_s; node a penetrates by π_a = ⟨|x_a − c| − R_s⟩,

    E = κ/2 Σ_a A_a π_a²,   r_a = κ A_a π_a ê_a,
    K_aa = κ A_a (ê ⊗ ê + π_a / |x_a − c| (I − ê ⊗ ê))   (π_a > 0),

ê_a = (x_a − c)/|x_a − c|, A_a reference tributary areas, κ in kPa/µm. The pressure the
cells exert on the shell is Σ κ A π / (4π R_s²) (:meth:`pressure`).
"""
from __future__ import annotations

import numpy as np

from hpccell.physics.base import Maps, Term
from hpccell.assembly import add_node_blocks


class Shell(Term):
    name = "shell"

    def __init__(self, nodes: np.ndarray, areas: np.ndarray, centre, radius: float, penalty: float):
        if radius <= 0 or penalty <= 0:
            raise ValueError("shell radius and penalty must be > 0")
        self.nodes = np.asarray(nodes, dtype=np.int64)
        self.areas = np.asarray(areas, dtype=float)
        self.centre = np.asarray(centre, dtype=float).reshape(3)
        self.radius = float(radius)
        self.kappa = float(penalty)

    def elements(self):
        return self.nodes[:, None]

    def _geometry(self, x):
        d = x[self.nodes] - self.centre
        dist = np.linalg.norm(d, axis=1)
        pen = np.maximum(dist - self.radius, 0.0)
        e = d / np.maximum(dist, 1e-300)[:, None]
        return pen, e, dist

    def penetration(self, x) -> np.ndarray:
        return self._geometry(x)[0]

    def force(self, x) -> float:
        """Total outward force on the shell (nN)."""
        return float(self.kappa * (self.areas * self.penetration(x)).sum())

    def pressure(self, x) -> float:
        """That force over the shell's area (kPa)."""
        return self.force(x) / (4.0 * np.pi * self.radius**2)

    def moments(self, x) -> tuple[float, float]:
        """(F, Σ_a f_a d_a): the outward force on the shell and its moment about the
        centre, over this term's nodes (the growing run sums them over the ranks; F / (Σ
        f d / F)² / 4π is the radial stress on the sphere the cells touch it on)."""
        pen, _, dist = self._geometry(x)
        f = self.kappa * self.areas * pen
        return float(f.sum()), float((f * dist).sum())

    def energy(self, x):
        pen = self.penetration(x)
        return 0.5 * self.kappa * float((self.areas * pen * pen).sum())

    def add_residual(self, x, r):
        pen, e, _ = self._geometry(x)
        np.add.at(r, self.nodes, (self.kappa * self.areas * pen)[:, None] * e)
        return True

    def add_tangent(self, x, vals, maps: Maps):
        pen, e, dist = self._geometry(x)
        on = pen > 0
        ee = np.einsum("ni,nj->nij", e, e)
        frac = np.where(on, pen / np.maximum(dist, 1e-300), 0.0)
        blocks = (self.kappa * self.areas * on)[:, None, None] * ee \
            + (self.kappa * self.areas * frac)[:, None, None] * (np.eye(3)[None] - ee)
        add_node_blocks(vals, maps.bmap, maps.remap, np.ascontiguousarray(blocks))

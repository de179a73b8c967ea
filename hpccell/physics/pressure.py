"""An external pressure p on the exposed surface of the cluster (an osmotic or
confining load, MODEL.md §5's pressure study), as a dead load per step:

    E = −Σ_a f_a · x_a,   f_a = −p Σ_{t ∋ a} s_t / 3   (exposed nodes a),

s_t = ½ (x₁ − x₀) × (x₂ − x₀) the outward vector area of surface triangle t at the start
of the step, and a node is exposed when no other cell's surface (its nodes and triangle
centres) lies within the exposure distance. The forces are fixed within a step (residual
−f, no tangent) and recomputed from the state at the start of the next one. On a closed
surface with every node exposed they sum to zero: a lone cell is squeezed, not pushed.
"""
from __future__ import annotations

import numpy as np

from hpccell.physics.base import Term


class ExternalPressure(Term):
    name = "pressure"

    def __init__(self, n_nodes: int, tris: np.ndarray, pressure: float):
        """``tris`` (k, 3): the surface triangles whose nodes are loaded (local indices,
        outward orientation), ``n_nodes`` the nodes they index into (own nodes)."""
        self.tris = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
        self.p = float(pressure)
        self.f = np.zeros((n_nodes, 3))

    def nodal_vector_areas(self, x: np.ndarray) -> np.ndarray:
        """Σ_{t ∋ a} s_t / 3 per node (µm²)."""
        p = x[self.tris]
        s = 0.5 * np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        out = np.zeros_like(self.f)
        for k in range(3):
            np.add.at(out, self.tris[:, k], s / 3.0)
        return out

    def set_load(self, x: np.ndarray, exposed: np.ndarray) -> None:
        """Forces from the surface at x on the nodes where ``exposed`` (bool, per node)."""
        self.f = -self.p * self.nodal_vector_areas(x) * np.asarray(exposed, bool)[:, None]

    def energy(self, x):
        n = len(self.f)
        return -float((self.f * x[:n]).sum())

    def add_residual(self, x, r):
        r[:len(self.f)] -= self.f
        return True

    def add_tangent(self, x, vals):  # a dead load: no stiffness
        return None

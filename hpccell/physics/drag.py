"""Drag against the surrounding medium (docs/model.md §4), backward-Euler overdamped motion.

    E = η/(2Δt) Σ_a w_a |x_a − x_aⁿ|²

w_a is the node's tributary volume (µm³), xⁿ the positions at the start of the step,
η in nN·h/µm⁴ (= kPa·h/µm²), Δt in hours. It removes the six rigid-body modes of a
free cell and keeps a step with tangent plates well posed.
"""
from __future__ import annotations

import numpy as np

from hpccell.physics.base import Maps, Term
from hpccell.assembly import add_node_blocks


class Drag(Term):
    name = "drag"

    def __init__(self, weights: np.ndarray, eta: float):
        if eta < 0:
            raise ValueError("drag.eta must be >= 0")
        self.w = np.asarray(weights, dtype=float)
        self.eta = float(eta)
        self.dt = 1.0
        self.x_prev = None
        self._set_c()

    def update(self, ctx):
        self.dt = ctx.dt
        self.x_prev = None if ctx.x_prev is None else np.array(ctx.x_prev, copy=True)
        self._set_c()

    def elements(self):
        return np.arange(len(self.w), dtype=np.int64)[:, None]  # own nodes come first

    def _set_c(self):
        self.c = self.eta / self.dt * self.w  # per node
        self.blocks = self.c[:, None, None] * np.eye(3)  # per node, for the tangent

    def energy(self, x):
        d = x[:len(self.w)] - self.x_prev
        return 0.5 * float(np.dot(self.c, np.einsum("ij,ij->i", d, d)))

    def add_residual(self, x, r):
        n = len(self.w)
        r[:n] += self.c[:, None] * (x[:n] - self.x_prev)
        return True

    def add_tangent(self, x, vals, maps: Maps):
        add_node_blocks(vals, maps.bmap, maps.remap, self.blocks)

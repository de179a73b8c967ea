"""Sphere-sphere Hertz check: two equal spheres stacked on the z axis between two rigid
frictionless plates, pressed lightly.

Holding the cells' centre nodes (the two-cell test's loading) is a point load inside each
cell: its local compliance grows as the mesh is refined and makes the pair look softer
than Hertz's. Here the load is distributed instead: the plates press the stack, and the
sphere-sphere approach δ is the decrease of the distance between the two cells'
centroids (volume-weighted node means, the "distant points" of Hertz theory). By
symmetry the interface of two equal frictionless spheres stays flat, so the pair obeys

    F = (4/3) E* √R* δ^{3/2},   R* = R/2,   E* = E / (2 (1 − ν²)),

with F the contact force between the cells (equal to each plate's reaction at
equilibrium, which the run reports as a check).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from mpi4py import MPI

from hpccell import mesh as meshmod
from hpccell.analytic import young_poisson
from hpccell.physics.base import TermContext
from hpccell.physics.plates import Plates
from hpccell.scene import Scene
from hpccell.twocells import TwoCellRun


def hertz_sphere_sphere(delta, R: float, E: float, nu: float):
    """Force (nN) between two equal spheres of radius R (µm) at approach δ (µm)."""
    e_star = E / (2.0 * (1.0 - nu * nu))
    return 4.0 / 3.0 * e_star * np.sqrt(0.5 * R) * np.maximum(np.asarray(delta, float), 0.0) ** 1.5


@dataclass
class HertzRecord:
    plate_travel: float  # total decrease of the plate gap (µm)
    approach: float  # decrease of the centroid distance (µm)
    contact_force: float  # cell-cell contact force on cell 2 (nN)
    plate_forces: tuple  # reactions of the top and bottom plates (nN)
    hertz_force: float
    newton_its: int

    @property
    def ratio(self) -> float:
        return self.contact_force / self.hertz_force if self.hertz_force > 0 else float("nan")


class PlateStackRun(TwoCellRun):
    """Collective. The stack: cell 1 centred at the origin, cell 2 its mirror image
    through z = R (touching at the pole); plates at z = −R and 3R close by
    ``max_travel`` in total, linearly over ``loading.duration``."""

    def __init__(self, scene: Scene, comm, max_travel: float, prefix: str = "", log=None):
        axes = scene.semi_axes()
        R = axes[2]
        first = scene.cell_mesh(axes)
        super().__init__(scene, comm, prefix=prefix, log=log, meshes=[first, meshmod.mirrored(first, 2, R)])
        self.R = R
        self.max_travel = float(max_travel)
        st = self.store
        E, nu = young_poisson(scene.material.lam, scene.material.mu)
        self.E, self.nu = E, nu
        surf = st.node_sets["surface"] if st.n_cells else np.empty(0, np.int64)
        self.plates = Plates(surf, self._areas[surf], [(0, 0, -1), (0, 0, 1)], self._plate_points(0.0),
                             self.kappa_p)
        self.base_terms.append(self.plates)
        self.problem.set_terms(self.base_terms + self.adhesions)
        self.solver.reset_pattern()
        self._weights = st.reference_nodal_volumes()

    def travel_at(self, t: float) -> float:
        return self.max_travel * min(t / self.scene.loading.duration, 1.0)

    def _plate_points(self, t: float):
        half = 0.5 * self.travel_at(t)
        return [(0.0, 0.0, 3.0 * self.R - half), (0.0, 0.0, -self.R + half)]

    def _set_state(self, t: float, dt: float, x_prev: np.ndarray) -> None:
        self.plates.set_points(self._plate_points(t))
        super()._set_state(t, dt, x_prev)

    def centroid_distance(self) -> float:
        """Collective. Distance between the cells' volume-weighted centroids (µm)."""
        st = self.store
        d = 0.0
        if st.n_cells == 2:
            c = [np.average(st.x[st.node_ptr[i]:st.node_ptr[i + 1]], axis=0,
                            weights=self._weights[st.node_ptr[i]:st.node_ptr[i + 1]]) for i in (0, 1)]
            d = float(np.linalg.norm(c[1] - c[0]))
        return float(self.comm.allreduce(d, op=MPI.MAX))

    def run_stack(self, steps: int) -> list[HertzRecord]:
        """Collective. ``steps`` equal load steps to ``max_travel``; a record per step."""
        d0 = self.centroid_distance()
        L = self.scene.loading
        out, t = [], 0.0
        self.problem.update(TermContext(time=0.0, dt=L.duration / steps, x_prev=self.store.x.copy()))
        for k in range(1, steps + 1):
            t, its, _, _ = self.advance(k, t, k * L.duration / steps, L.max_cuts,
                                        lambda t1: f"plate travel {self.travel_at(t1):.4g} µm")
            fc, _, _, _ = self.forces()
            fp = self.plates.forces(self.store.x) if self.store.n_cells else np.zeros(2)
            fp = self.comm.allreduce(np.asarray(fp, float), op=MPI.SUM)
            delta = d0 - self.centroid_distance()
            out.append(HertzRecord(self.travel_at(t), delta, fc, (float(fp[0]), float(fp[1])),
                                   float(hertz_sphere_sphere(delta, self.R, self.E, self.nu)), its))
        return out

"""The two-cell test (chapter 1.4.3), scene kind ``two_cells``.

Two equal spheres on the z axis, centres held ``pulling.distance`` apart (centre nodes
prescribed), grow by their growth law and press on each other; from ``pulling.start``
the centre distance grows at ``pulling.speed`` until the cells separate. Contact acts in
both directions between the cells; adhesion (if ``adhesion.kappa`` > 0) between their
triangle pairs. On two or more ranks the cells live on different ranks (METIS), so the
pair is a cross-rank pair: computed by the owner of cell 0 with cell 1 as a halo cell.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mpi4py import MPI

from hpccell import mesh as meshmod
from hpccell.cluster import ClusterRun, initial_parts
from hpccell.parallel import Log
from hpccell.physics.dirichlet import Dirichlet
from hpccell.scene import Scene

TWO_CELL_COLUMNS = ("time", "centre_distance", "contact_force_nN", "adhesion_force_nN", "net_force_nN",
                    "max_pressure_kPa", "contact_area_um2", "newton_its")


@dataclass
class TwoCellRecord:
    step: int
    time: float
    distance: float
    contact: float
    adhesion: float
    net: float
    max_pressure: float
    area: float
    newton_its: int
    cuts: int
    wall: float

    def row(self):
        return (self.time, self.distance, self.contact, self.adhesion, self.net, self.max_pressure, self.area,
                self.newton_its)


def distribute(comm, meshes: list, reach: float) -> list:
    """Collective. This rank's (id, mesh) pairs of a list every rank holds, by METIS."""
    if comm.size == 1:
        return list(enumerate(meshes))
    centres = np.array([m.nodes[m.node_sets["surface"]].mean(axis=0) for m in meshes])
    radii = np.array([np.linalg.norm(m.nodes[m.node_sets["surface"]] - c, axis=1).max()
                      for m, c in zip(meshes, centres)])
    parts = initial_parts(comm, centres, radii, [3 * m.n_nodes for m in meshes], reach)
    return [(i, m) for i, m in enumerate(meshes) if parts[i] == comm.rank]


class TwoCellRun(ClusterRun):
    """Collective. Cells in contact: the two-cell test, or any given list of meshes
    (``meshes``; e.g. the contact benchmark's lattices), distributed over the ranks.
    With ``meshes`` given, the prescribed pulling applies to no cell; the scene's
    constraints still apply to every cell's named node sets."""

    def __init__(self, scene: Scene, comm, out_dir: str | Path | None = None, prefix: str = "",
                 log: Log | None = None, meshes: list | None = None):
        sc = scene
        d0 = sc.pulling.distance
        self.pulled = 1 if meshes is None else None
        if meshes is None:
            first = sc.cell_mesh()
            # the second cell is the mirror image of the first through the mid-plane z = d/2,
            # so the set-up (meshes included) is exactly mirror-symmetric
            meshes = [first, meshmod.mirrored(first, axis=2, at=0.5 * d0)]
        reach = sc.interaction_reach
        super().__init__(scene, comm, distribute(comm, meshes, reach), out_dir=out_dir, prefix=prefix, log=log)
        self.records: list[TwoCellRecord] = []

    # -- loading protocol -------------------------------------------------------------
    def distance_at(self, t: float) -> float:
        p = self.scene.pulling
        return p.distance + p.speed * max(0.0, t - p.start)

    def _constraints(self, t: float) -> list[Dirichlet]:
        st, sc = self.store, self.scene
        if st.n_cells == 0:
            return []
        shift = np.zeros((st.n_nodes, 3))
        if self.pulled is not None:
            for c in np.flatnonzero(st.ids == self.pulled):
                shift[st.node_ptr[c]:st.node_ptr[c + 1], 2] = self.distance_at(t) - sc.pulling.distance
        # rigid placement of the prescribed nodes; growth scales about the centre
        return self._scene_constraints(st.X + shift)

    # -- measurements ------------------------------------------------------------------
    def forces(self) -> tuple[float, float, float, float]:
        """Collective. (contact force on cell 2 along the centre line, positive pushing
        apart; adhesion force on cell 2, positive pulling together; max contact pressure
        κ_p π (kPa); contact area of cell 2 (µm²))."""
        st = self.store
        centres = np.zeros((2, 3))
        for c, i in enumerate(st.ids):
            if i < 2:
                centres[i] = st.x[st.node_sets["centre"][c]]
        centres = self.comm.allreduce(centres, op=MPI.SUM)
        if self.n_cells_total != 2:
            return 0.0, 0.0, 0.0, 0.0
        e = (centres[1] - centres[0]) / np.linalg.norm(centres[1] - centres[0])
        fc, fa = self.interaction_forces(1)
        pmax = area = 0.0
        xe = self.ext_positions(st.x)
        if self.contact_term is not None:
            t = self.contact_term
            pen = t.penetration(xe)
            if pen.size:
                pmax = float(self.kappa_p * pen.max())
                two = self.ext.ids[t.slave_cell] == 1  # points of cell 2 against cell 1
                area = float(t.areas[two & (pen > 0)].sum())
        area = self.comm.allreduce(area, op=MPI.SUM)
        pmax = self.comm.allreduce(pmax, op=MPI.MAX)
        return tuple(float(v) + 0.0 for v in (float(fc @ e), float(-(fa @ e)), pmax, area))  # + 0.0: no "-0"

    # -- the run ------------------------------------------------------------------------
    # -- the loading protocol's parts (QuasiStaticRun.run) ------------------------------------
    def open_outputs(self, writers: bool):
        return self.open_series(writers, ("two_cells.csv", TWO_CELL_COLUMNS))

    def header(self) -> str:
        sc, L, A = self.scene, self.scene.loading, self.scene.adhesion
        adhesion = f"κ_a = {A.kappa:g} nN/µm⁴, δ₀ = {A.delta0:g} µm, w = {A.smoothing:g} µm" if self.with_adhesion \
            else "off"
        return (f"{sc.scene.name}: 2 cells of {self.quality}; κ_p = {self.kappa_p:.4g} kPa/µm, adhesion {adhesion}; "
                f"{L.steps} steps over {L.duration:g} h")

    def where(self, t: float) -> str:
        return f"centre distance {self.distance_at(t):.4f} µm"

    def record(self, k, t, its, lits, cuts, before, wall) -> TwoCellRecord:
        fc, fa, pmax, area = self.forces()
        return TwoCellRecord(k, t, self.distance_at(t), fc, fa, fc - fa, pmax, area, its, cuts, wall)

    def step_line(self, rec: TwoCellRecord) -> str:
        return (f"step {rec.step:4d}/{self.scene.loading.steps}  t = {rec.time:6.2f} h  d = {rec.distance:6.3f} µm  "
                f"contact {rec.contact:9.4f} nN  adhesion {rec.adhesion:8.4f} nN  p_max {rec.max_pressure:7.3f} kPa  "
                f"its {rec.newton_its:2d}  wall {rec.wall:6.1f} s")

    def summary(self) -> dict:
        return {"scene": self.scene.scene.name, "ranks": self.comm.size, "nodes_per_cell": self.quality.n_nodes,
                "penalty_kPa_per_um": self.kappa_p, "steps": len(self.records),
                "newton_its": int(sum(r.newton_its for r in self.records)),
                "step_cuts": int(sum(r.cuts for r in self.records)),
                "neighbour_list_builds": self.list_builds,
                "structure_builds": self.problem.structure_builds, "search_s": self.search_time,
                "skin_resolves": self.skin_resolves,
                "wall_s": self.records[-1].wall if self.records else 0.0}

"""The two-cell test (chapter 1.4.3), scene kind ``two_cells``.

Two equal spheres on the z axis, centres held ``pulling.distance`` apart (centre nodes
prescribed), grow by their growth law and press on each other; from ``pulling.start``
the centre distance grows at ``pulling.speed`` until the cells separate. Contact acts in
both directions between the cells; adhesion (if ``adhesion.kappa`` > 0) between their
triangle pairs. Candidates come from the Verlet neighbour list (rebuilt when a node has
moved more than half the skin; a converged step whose nodes moved farther is solved
again with fresh candidates).

Both cells live on rank 0 until the halo exchange (cross-rank contact) lands; the other
ranks own nothing and take part in every collective.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mpi4py import MPI

from hpccell import mesh as meshmod
from hpccell.analytic import young_poisson
from hpccell.cells import CellStore
from hpccell.io.series import CSVSeries
from hpccell.neighbours import VerletList, cluster_node_triangle_candidates, triangle_pair_candidates
from hpccell.parallel import Log
from hpccell.petsc import Layout, event
from hpccell.physics.adhesion import Adhesion
from hpccell.physics.base import TermContext
from hpccell.physics.contact import NodeSurfaceContact, edge_topology
from hpccell.physics.dirichlet import Dirichlet
from hpccell.physics.drag import Drag
from hpccell.physics.elastic import NeoHookeanGrowth
from hpccell.problem import Problem
from hpccell.scene import Scene
from hpccell.simulation import QuasiStaticRun
from hpccell.solver import NonlinearSolver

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


class TwoCellRun(QuasiStaticRun):
    """Collective. Cells in contact: the two-cell test, or any given list of meshes
    (``meshes``; e.g. the contact benchmark's lattices), all on rank 0 for now. With
    ``meshes`` given, the prescribed pulling applies to no cell; the scene's constraints
    still apply to every cell's named node sets."""

    def __init__(self, scene: Scene, comm, out_dir: str | Path | None = None, prefix: str = "",
                 log: Log | None = None, meshes: list | None = None):
        self.scene = sc = scene
        self.comm = comm
        self.out = Path(out_dir) if out_dir is not None else None
        self.log = log or Log(comm, quiet=True)
        axes = sc.semi_axes()
        d0 = sc.pulling.distance
        first = meshmod.ellipsoid_mesh(axes, sc.mesh.surface_level, sc.mesh.layers,
                                       pole_refinement=sc.mesh.pole_refinement)
        # the second cell is the mirror image of the first through the mid-plane z = d/2,
        # so the set-up (meshes included) is exactly mirror-symmetric
        self.pulled = 1 if meshes is None else None
        if meshes is None:
            meshes = [first, meshmod.mirrored(first, axis=2, at=0.5 * d0)]
        mine = list(range(len(meshes))) if comm.rank == 0 else []
        self.store = st = CellStore.from_meshes(mine, [meshes[i] for i in mine], sc.material.lam, sc.material.mu)
        self.layout = Layout(comm, st.n_nodes)
        E, _ = young_poisson(sc.material.lam, sc.material.mu)
        self.h = meshmod.mean_surface_edge(meshes[0].nodes, meshes[0].tris)
        self.kappa_p = sc.contact.penalty if sc.contact.penalty > 0 else sc.contact.penalty_factor * E / self.h
        self.elastic = NeoHookeanGrowth(st.X, st.tets, st.per_tet(st.lam), st.per_tet(st.mu))
        self.base_terms = [self.elastic]
        if sc.drag.eta > 0:
            self.base_terms.append(Drag(st.reference_nodal_volumes(), sc.drag.eta))
        self.with_adhesion = sc.adhesion.kappa > 0
        reach = sc.adhesion.delta0 if self.with_adhesion else 0.0
        self.verlet = VerletList(interaction_range=reach, skin=sc.contact.skin) if st.n_cells >= 2 else None
        self.contacts: list[NodeSurfaceContact] = []
        self.freeze_margin = sc.contact.freeze_margin if sc.contact.freeze_margin >= 0 else None
        self.adhesions: list[Adhesion] = []
        self._areas = st.reference_nodal_areas()
        self._topology: dict[int, tuple] = {}
        self.problem = Problem(st.n_nodes, self.base_terms, self._constraints(0.0), node_offset=self.layout.start)
        self.solver = NonlinearSolver(self.problem, self.layout, prefix=prefix)
        self.records: list[TwoCellRecord] = []
        self.quality = meshmod.quality(meshes[0].nodes, meshes[0].tets)
        self.search_time = 0.0
        self.active_set_resolves = 0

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
            c = self.pulled
            shift[st.node_ptr[c]:st.node_ptr[c + 1], 2] = self.distance_at(t) - sc.pulling.distance
        # rigid placement of the prescribed nodes; growth scales about the centre
        return self._scene_constraints(st.X + shift)

    def _set_state(self, t: float, dt: float, x_prev: np.ndarray) -> None:
        self._apply_growth(t)
        self.problem.set_constraints(self._constraints(t))
        self.problem.update(TermContext(time=t, dt=dt, x_prev=x_prev))

    # -- candidates ---------------------------------------------------------------------
    def _refresh(self, x: np.ndarray, force: bool = False) -> bool:
        """Collective. Rebuild contact/adhesion candidates if the Verlet list says so."""
        t0 = time.perf_counter()
        ev = event("ContactSearch")
        ev.begin()
        rebuilt = self.verlet.update(x, self.store.tris, self.store.tri_ptr, force) if self.verlet else False
        rebuilt = bool(self.comm.allreduce(int(rebuilt), op=MPI.MAX))
        if rebuilt:
            self._build_terms(x)
            self.problem.terms = self.base_terms + self.contacts + self.adhesions
            for t in self.problem.terms:
                self.problem.counts.setdefault(t.name, {"energy": 0, "residual": 0, "tangent": 0})
        ev.end()
        if rebuilt:
            ev = event("PatternRebuild")
            ev.begin()
            self.problem.rebuild_pattern()
            self.solver.reset_pattern()
            ev.end()
        self.search_time += time.perf_counter() - t0
        return rebuilt

    def _build_terms(self, x: np.ndarray) -> None:
        st, sc = self.store, self.scene
        skin = sc.contact.skin
        self.contacts, self.adhesions = [], []
        # node-triangle candidates of the whole cluster in one pass, then one contact
        # term per directed cell pair (nodes of a against the full surface of b)
        cand_nodes, cand_tris = cluster_node_triangle_candidates(x, st.tris, st.tri_ptr, skin)
        cell_n = np.searchsorted(st.node_ptr, cand_nodes, side="right") - 1
        cell_t = np.searchsorted(st.tri_ptr, cand_tris, side="right") - 1
        key = cell_n * st.n_cells + cell_t
        order = np.argsort(key, kind="stable")  # keeps the (node, triangle) order within a pair
        key, cand_nodes, cand_tris = key[order], cand_nodes[order], cand_tris[order]
        starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]]) if len(key) else np.empty(0, np.int64)
        for s0, s1 in zip(starts, np.r_[starts[1:], len(key)].astype(np.int64)):
            a, b = divmod(int(key[s0]), st.n_cells)
            nodes, ni = np.unique(cand_nodes[s0:s1], return_inverse=True)
            ti = cand_tris[s0:s1] - st.tri_ptr[b]
            ptr = np.zeros(len(nodes) + 1, dtype=np.int64)
            np.cumsum(np.bincount(ni, minlength=len(nodes)), out=ptr[1:])
            tris_b = st.tris[st.tri_ptr[b]:st.tri_ptr[b + 1]]
            if b not in self._topology:  # a cell's surface connectivity never changes
                self._topology[b] = edge_topology(tris_b)
            self.contacts.append(NodeSurfaceContact(nodes, self._areas[nodes], tris_b, ptr, ti, self.kappa_p,
                                                    topology=self._topology[b]))
        for i, j in (self.verlet.pairs if self.verlet and self.with_adhesion else []):
            tri = [st.tris[st.tri_ptr[c]:st.tri_ptr[c + 1]] for c in (i, j)]
            if self.with_adhesion:
                pairs = triangle_pair_candidates(x, tri[0], tri[1], sc.adhesion.delta0 + skin)
                if len(pairs):
                    self.adhesions.append(Adhesion(tri[0][pairs[:, 0]], tri[1][pairs[:, 1]], sc.adhesion.kappa,
                                                   sc.adhesion.delta0, sc.adhesion.smoothing))

    def _before_solve(self, x: np.ndarray) -> None:
        self._refresh(x)
        for t in self.contacts:
            t.freeze(x, self.freeze_margin)

    def _after_solve(self, x_new: np.ndarray) -> bool:
        """A converged solve counts when its nodes stayed within the skin and its active
        contact set is the one it was solved with; otherwise refresh at x_new and re-solve."""
        moved = self.verlet.needs_rebuild(x_new) if self.verlet else False
        if self.comm.allreduce(int(moved), op=MPI.MAX):
            self._refresh(x_new, force=True)
            for t in self.contacts:
                t.freeze(x_new, self.freeze_margin)
            return False
        changed = any([t.active_set_changed(x_new) for t in self.contacts])
        if self.comm.allreduce(int(changed), op=MPI.MAX):
            self.active_set_resolves += 1
            for t in self.contacts:
                t.freeze(x_new, self.freeze_margin)
            return False
        return True

    # -- measurements ------------------------------------------------------------------
    def forces(self) -> tuple[float, float, float, float]:
        """Collective. (contact force on cell 2 along the centre line, positive pushing
        apart; adhesion force on cell 2, positive pulling together; max contact pressure
        κ_p π (kPa); contact area of cell 2 (µm²))."""
        st = self.store
        fc = fa = pmax = area = 0.0
        if st.n_cells == 2:
            x = st.x
            c1 = x[st.node_sets["centre"][0]]
            c2 = x[st.node_sets["centre"][1]]
            e = (c2 - c1) / np.linalg.norm(c2 - c1)
            second = slice(st.node_ptr[1], st.node_ptr[2])
            rc = np.zeros_like(x)
            for t in self.contacts:
                t.add_residual(x, rc)
                pen = t.penetration(x)
                if pen.size:
                    pmax = max(pmax, float(self.kappa_p * pen.max()))
                    if t.nodes[0] >= st.node_ptr[1]:  # nodes of cell 2 against cell 1
                        area += float(t.areas[pen > 0].sum())
            fc = float(-(rc[second] @ e).sum())
            ra = np.zeros_like(x)
            for t in self.adhesions:
                t.add_residual(x, ra)
            fa = float((ra[second] @ e).sum())
        fc, fa, area = self.comm.allreduce(np.array([fc, fa, area]), op=MPI.SUM)
        pmax = self.comm.allreduce(pmax, op=MPI.MAX)
        return tuple(float(v) + 0.0 for v in (fc, fa, pmax, area))  # + 0.0: no "-0" in the CSV

    # -- the run ------------------------------------------------------------------------
    def run(self, writers: bool = True) -> list[TwoCellRecord]:
        sc = self.scene
        L = sc.loading
        series = surfaces = None
        if writers and self.out is not None:
            series = CSVSeries(self.comm, self.out / "two_cells.csv", TWO_CELL_COLUMNS)
            if sc.output.every > 0:
                surfaces = self.open_surfaces()
        self.log(f"{sc.scene.name}: 2 cells of {self.quality}; κ_p = {self.kappa_p:.4g} kPa/µm, adhesion "
                 f"{'κ_a = %g nN/µm⁴, δ₀ = %g µm, w = %g µm' % (sc.adhesion.kappa, sc.adhesion.delta0, sc.adhesion.smoothing) if self.with_adhesion else 'off'}; "
                 f"{L.steps} steps over {L.duration:g} h")
        wall0 = time.perf_counter()
        t = 0.0
        dt = L.duration / L.steps
        try:
            for k in range(1, L.steps + 1):
                t, its, _, cuts = self.advance(k, t, k * dt, L.max_cuts,
                                               lambda t1: f"centre distance {self.distance_at(t1):.4f} µm")
                fc, fa, pmax, area = self.forces()
                rec = TwoCellRecord(k, t, self.distance_at(t), fc, fa, fc - fa, pmax, area, its, cuts,
                                    time.perf_counter() - wall0)
                self.records.append(rec)
                if series is not None:
                    series.append(rec.row())
                if surfaces is not None and (k % sc.output.every == 0 or k == L.steps):
                    self.write_surfaces(surfaces, t)
                if k == 1 or k == L.steps or k % max(1, L.steps // 10) == 0:
                    self.log(f"step {k:4d}/{L.steps}  t = {t:6.2f} h  d = {rec.distance:6.3f} µm  "
                             f"contact {fc:9.4f} nN  adhesion {fa:8.4f} nN  p_max {pmax:7.3f} kPa  "
                             f"its {its:2d}  wall {rec.wall:6.1f} s")
        finally:
            if series is not None:
                series.close()
        return self.records

    def summary(self) -> dict:
        return {"scene": self.scene.scene.name, "ranks": self.comm.size, "nodes_per_cell": self.quality.n_nodes,
                "penalty_kPa_per_um": self.kappa_p, "steps": len(self.records),
                "newton_its": int(sum(r.newton_its for r in self.records)),
                "step_cuts": int(sum(r.cuts for r in self.records)),
                "neighbour_list_builds": self.verlet.builds if self.verlet else 0,
                "pattern_builds": self.problem.pattern_builds, "search_s": self.search_time,
                "active_set_resolves": self.active_set_resolves,
                "wall_s": self.records[-1].wall if self.records else 0.0}

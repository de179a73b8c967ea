"""Cells in contact and adhesion, distributed over the ranks (scene kinds ``two_cells``
and ``lattice``).

Every cell is owned by one rank (METIS on the cell graph at the start, and again when
the load imbalance passes ``balance.threshold`` or every ``balance.every`` steps; whole
cells migrate with their state). A rank's local arrays are its own nodes followed by the
ghost nodes: the surface nodes of its halo cells (:mod:`hpccell.halo`). A pair of cells
is computed once, by the owner of the lower id: its contact terms (both directions) and
its adhesion term live there, read the ghost positions, and add their rows for the
ghost nodes into the owners' rows (the residual through the ghost exchange, the tangent
through PETSc's assembly). Candidates come from a Verlet list (rebuilt when a node has
moved more than half the skin, on every rank at once); a converged step whose nodes
moved farther, or whose contact set changed, is solved again with fresh candidates.
"""
from __future__ import annotations

import hashlib
import time
from pathlib import Path

import numpy as np
from mpi4py import MPI

from decomposition import cell_graph, partition
from hpccell import mesh as meshmod
from hpccell.analytic import young_poisson
from hpccell.cells import CellStore
from hpccell.halo import GhostExchange, HaloCells, exchange_spheres, owner_pattern_extra, request_halo
from hpccell.neighbours import (BoundingSpheres, bounding_spheres, candidate_pairs,
                                cluster_point_triangle_candidates, cluster_triangle_pair_candidates)
from hpccell.parallel import Log
from hpccell.petsc import Layout, event
from hpccell.physics.adhesion import Adhesion
from hpccell.physics.base import TermContext
from hpccell.physics.contact import ContactBatch, NodeSurfaceContact, SmoothContact, edge_topology
from hpccell.physics.dirichlet import Dirichlet
from hpccell.physics.drag import Drag
from hpccell.physics.elastic import NeoHookeanGrowth
from hpccell.problem import Problem
from hpccell.scene import Scene
from hpccell.simulation import QuasiStaticRun
from hpccell.solver import NonlinearSolver


def initial_parts(comm, centres: np.ndarray, radii: np.ndarray, weights: np.ndarray, reach: float) -> np.ndarray:
    """Collective. Owner rank of every cell (ids 0..n-1) from METIS on the graph of
    candidate pairs (their bounding spheres within ``reach``), computed on rank 0."""
    parts = None
    if comm.rank == 0:
        pairs = candidate_pairs(BoundingSpheres(np.asarray(centres, float), np.asarray(radii, float)), reach)
        graph = cell_graph(len(centres), pairs, vertex_weights=np.asarray(weights, np.int64))
        parts = partition(graph, comm.size)
    return comm.bcast(parts, root=0)


def place_cells(comm, template: meshmod.Mesh, centres: np.ndarray, reach: float) -> list:
    """Collective. Copies of the ``template`` cell at ``centres`` (cell i at centres[i]),
    distributed by METIS on their candidate-pair graph (their bounding spheres within
    ``reach``): this rank's (global id, mesh) pairs, as ClusterRun takes them."""
    centres = np.asarray(centres, float)
    n = len(centres)
    radius = float(np.linalg.norm(template.nodes, axis=1).max())
    parts = initial_parts(comm, centres, np.full(n, radius), np.full(n, 3 * template.n_nodes), reach) \
        if comm.size > 1 else np.zeros(n, np.int64)
    return [(int(i), meshmod.Mesh(template.nodes + centres[i], template.tets, template.tris, template.node_sets))
            for i in np.flatnonzero(parts == comm.rank)]


class ClusterRun(QuasiStaticRun):
    """Collective. ``cells``: this rank's own cells as (global id, mesh) pairs. The
    scene's constraints apply to every cell's named node sets; subclasses add loads
    (``_constraints``) and measurements."""

    def __init__(self, scene: Scene, comm, cells: list | None, out_dir: str | Path | None = None, prefix: str = "",
                 log: Log | None = None, template: meshmod.Mesh | None = None, store: CellStore | None = None,
                 history: tuple | None = None, extra_resolves: int = 0):
        """``template``: the mesh that sets the mesh size h (κ_p = factor · E / h) and the
        quality report; default the first cell. ``store`` (instead of ``cells``): the own
        cells as they are (a restart's, with ``template`` given), and ``history`` their
        predictor's (last positions, Δt). ``extra_resolves``: re-solves per step a
        subclass's control may ask for besides the contact's (the servo shell's)."""
        self.scene = sc = scene
        self.comm = comm
        self.out = Path(out_dir) if out_dir is not None else None
        self.log = log or Log(comm, quiet=True)
        self.prefix = prefix
        if store is None:
            cells = sorted(cells, key=lambda c: c[0])
            store = CellStore.from_meshes([c[0] for c in cells], [c[1] for c in cells], sc.material.lam,
                                          sc.material.mu)
        self.n_cells_total = int(comm.allreduce(store.n_cells))
        first = template if template is not None else (cells[0][1] if cells else None)
        h = meshmod.mean_surface_edge(first.nodes, first.tris) if first is not None else 0.0
        self.h = float(comm.allreduce(h, op=MPI.MAX))
        E, _ = young_poisson(sc.material.lam, sc.material.mu)
        self.kappa_p = sc.contact.stiffness(E, self.h)
        self.with_adhesion = sc.adhesion.kappa > 0
        self.reach = sc.interaction_reach
        self.freeze_margin = sc.contact.freeze_margin if sc.contact.freeze_margin >= 0 else None
        # contact.formulation: "smooth" evaluates the closest points afresh (one C¹ energy
        # per solve, no frozen sets); "frozen" freezes them per solve and re-solves
        self.smooth = sc.contact.formulation == "smooth"
        self.skin_resolves = 0  # solves repeated because a node left the neighbour-list skin
        self.search_time = 0.0
        # re-solves per step: the contact's, plus a subclass's (the servo shell's)
        self.max_resolves = sc.contact.max_resolves + extra_resolves
        self.active_set_resolves = 0
        self.active_set_accepted = 0  # solutions whose changed set moved no force by more than the tolerance
        # of those, the ones accepted only because the sets cycle (or the re-solves ran
        # out) within contact.cycle_rtol: not equilibria to the set tolerance; the largest
        # force gap so accepted (nN)
        self.cycle_accepted = 0
        self.cycle_gap_max = 0.0
        self.list_builds = 0
        self.migrations = 0
        self.cells_moved = 0
        self.halo_bytes = 0  # received per forward exchange, this rank
        self._topology: dict[int, tuple] = {}
        qm = first if first is not None else meshmod.ellipsoid_mesh((1.0, 1.0, 1.0), 0, 1)
        self.quality = meshmod.quality(qm.nodes, qm.tets)
        self.exchange = None
        self.solver = None
        self._last = (None, history[1]) if history is not None else None
        self._build(store, history[0] if history is not None else None)

    # -- set-up on the current ownership ------------------------------------------------
    def _build(self, store: CellStore, x_last: np.ndarray | None = None) -> None:
        """Collective. Layout, terms, problem and solver for the cells in ``store``."""
        sc = self.scene
        self.store = st = store
        self.layout = Layout(self.comm, st.n_nodes)
        self.elastic = NeoHookeanGrowth(st.X, st.tets, st.per_tet(st.lam), st.per_tet(st.mu))
        self.elastic.set_growth(st.per_tet(st.g))
        self.base_terms = [self.elastic]
        if sc.drag.eta > 0:
            self.base_terms.append(Drag(st.reference_nodal_volumes(), sc.drag.eta))
        self.base_terms += self._extra_terms(st)
        self.contacts: list[NodeSurfaceContact] = []
        self.contact_term = None
        self.adhesions: list[Adhesion] = []
        self._areas = st.reference_nodal_areas()
        self._topology = {}
        self.halo = HaloCells.empty()
        self._x_built = None
        if self.exchange is not None:
            self.exchange.destroy()
        self.exchange = GhostExchange(self.layout, np.empty(0, np.int64)) if self.comm.size > 1 else None
        self.problem = Problem(st.n_nodes, self.base_terms, self._constraints(0.0), node_offset=self.layout.start)
        if self.solver is not None:
            self.solver.destroy()
        # Newton steps longer than contact.max_step are shortened (a Levenberg-Marquardt
        # shift, see NonlinearSolver._precheck): free cells roll and slide along weakly
        # dragged modes, and unbounded steps there cost cuts and make the path depend on
        # round-off (docs/parallel.md); -newton_max_step overrides
        self.solver = NonlinearSolver(self.problem, self.layout, prefix=self.prefix, exchange=self.exchange,
                                      max_step=sc.contact.max_step, cells=st.node_ptr)
        self._last = None if x_last is None else (x_last, self._last[1])

    def _extra_terms(self, store: CellStore) -> list:
        """Hook: more terms on the own cells (rebuilt with them, e.g. after a migration)."""
        return []

    def _constraints(self, t: float) -> list[Dirichlet]:
        st = self.store
        return self._scene_constraints(st.X) if st.n_cells else []

    def _set_state(self, t: float, dt: float, x_prev: np.ndarray) -> None:
        self._apply_growth(t)
        self.problem.set_constraints(self._constraints(t))
        self.problem.update(TermContext(time=t, dt=dt, x_prev=x_prev))

    # -- halo and candidates ------------------------------------------------------------
    def _surface_of(self, cell_id: int):
        """(global surface node ids, triangles over them, reference areas) of an own cell."""
        st = self.store
        c = int(np.searchsorted(st.ids, cell_id))
        tris = st.tris[st.tri_ptr[c]:st.tri_ptr[c + 1]]
        nodes, inv = np.unique(tris, return_inverse=True)
        return nodes + self.layout.start, inv.reshape(-1, 3), self._areas[nodes]

    def _needs_rebuild(self, x: np.ndarray) -> bool:
        """Collective. Have the lists gone stale: has some node moved more than skin/2
        since they were built, once the displacement's part that cannot bring two
        surfaces closer is taken out? That part is a translation t and a dilation ε ≥ 0
        about the centroid c of the nodes at the build, u ≈ t + ε (x₀ − c), fitted by least
        squares over all nodes of all ranks. Under it every distance grows by the factor
        1 + ε, so a pair farther than the skin at the build is still farther than the
        skin less twice the largest remainder |u − t − ε (x₀ − c)| (the Verlet-list
        argument, whose remainder is u itself). A growing cluster expands about its
        centre: its outer nodes move 0.1-0.2 µm per 0.5 h step at a few hundred cells,
        while its cells move against their neighbours far less, and the lists, with the
        pattern and the solver built on them, last several steps instead of less than
        one."""
        mpi = self.layout.mpi
        x0 = self._x_built
        stale = x0 is None or x0.shape != x.shape
        if stale:
            x0 = u = np.empty((0, 3))
        else:
            u = x - x0
        s = mpi.allreduce(np.concatenate([[len(u)], x0.sum(axis=0), u.sum(axis=0)]))
        n = max(s[0], 1.0)
        c, t = s[1:4] / n, s[4:7] / n
        d0 = x0 - c
        a = mpi.allreduce(np.array([np.einsum("ij,ij->", u, d0), np.einsum("ij,ij->", d0, d0)]))
        eps = max(a[0] / a[1], 0.0) if a[1] > 0.0 else 0.0
        r = u - t - eps * d0
        moved = np.einsum("ij,ij->i", r, r)
        return bool(stale or (moved.size and moved.max() > (0.5 * self.scene.contact.skin) ** 2))

    def ext_positions(self, x_own: np.ndarray) -> np.ndarray:
        """Collective. Own positions followed by the ghost positions."""
        return x_own if self.exchange is None else self.exchange.forward(x_own).copy()

    def _refresh(self, x: np.ndarray, force: bool = False) -> bool:
        """Collective. Rebuild halo, candidates and terms if some node moved > skin/2."""
        t0 = time.perf_counter()
        mpi = self.layout.mpi
        rebuilt = bool(mpi.allreduce(int(force or self._needs_rebuild(x)), op=MPI.MAX))
        if self.n_cells_total < 2:  # one cell: no neighbour search at all
            rebuilt = False
        if rebuilt:
            ev = event("ContactSearch")
            ev.begin()
            self._build_halo_and_terms(x)
            ev.end()
            ev = event("PatternRebuild")
            ev.begin()
            self._rebuild_pattern()
            ev.end()
            self._x_built = x.copy()
            self.list_builds += 1
        self.search_time += time.perf_counter() - t0
        return rebuilt

    def _build_halo_and_terms(self, x: np.ndarray) -> None:
        st = self.store
        mpi = self.layout.mpi
        spheres = bounding_spheres(x, st.tris, st.tri_ptr) if st.n_cells else BoundingSpheres(
            np.empty((0, 3)), np.empty(0))
        table = exchange_spheres(mpi, st.ids, spheres, self.reach)
        pairs = table.pairs(self.reach)
        owner = dict(zip(table.ids.tolist(), table.owners.tolist()))
        me = mpi.rank
        mine = pairs[[owner[int(i)] == me for i in pairs[:, 0]]] if len(pairs) else pairs
        self.pairs = mine
        foreign = np.unique(mine[:, 1][[owner[int(j)] != me for j in mine[:, 1]]]) if len(mine) else \
            np.empty(0, np.int64)
        self.halo = halo = request_halo(mpi, foreign, np.array([owner[int(j)] for j in foreign], np.int64),
                                        self._surface_of)
        n_own = st.n_nodes
        # extended (own + ghost) arrays
        self.n_ext = n_own + halo.n_nodes
        self.col_map = np.concatenate([self.layout.start + np.arange(n_own, dtype=np.int64), halo.nodes])
        self.ext_ids = np.concatenate([st.ids, halo.ids])
        self.ext_node_ptr = np.concatenate([st.node_ptr, n_own + halo.node_ptr[1:]])
        self.ext_tri_ptr = np.concatenate([st.tri_ptr, st.tri_ptr[-1] + halo.tri_ptr[1:]])
        self.ext_tris = np.concatenate([st.tris, halo.tris + n_own]) if len(halo.tris) else st.tris
        self.ext_areas = np.concatenate([self._areas, halo.areas])
        if self.exchange is not None:
            self.exchange.destroy()
            self.exchange = GhostExchange(self.layout, halo.nodes)
            self.halo_bytes = self.exchange.bytes_forward
        xe = self.ext_positions(x)
        self._build_terms(xe, mine)
        # the contact terms evaluated as one (SmoothContact or ContactBatch); the list
        # stays the handles
        if not self.smooth:
            self.contact_term = ContactBatch(self.contacts) if self.contacts else None
        batch = [self.contact_term] if self.contact_term is not None else []
        self.problem.terms = self.base_terms + batch + self.adhesions
        for t in self.problem.terms:
            self.problem.counts.setdefault(t.name, {"energy": 0, "residual": 0, "tangent": 0})

    def _build_terms(self, xe: np.ndarray, mine: np.ndarray) -> None:
        sc = self.scene
        skin = sc.contact.skin
        self.contacts, self.adhesions = [], []
        self.contact_term = None
        if len(mine) == 0:
            return
        n_cells = len(self.ext_ids)
        pos = {int(i): k for k, i in enumerate(self.ext_ids)}
        # the pairs this rank computes, as lower * n + upper over extended cell indices
        wanted = np.array([min(pos[int(i)], pos[int(j)]) * n_cells + max(pos[int(i)], pos[int(j)]) for i, j in mine],
                          dtype=np.int64)
        # slave-point/triangle candidates over own + halo cells in one pass, kept for the
        # pairs this rank computes; one contact term per directed pair (slave points of a
        # against the surface of b)
        sp = self._slave_points()
        px = sp["w0"][:, None] * xe[sp["i0"]] + sp["w1"][:, None] * xe[sp["i1"]]
        cand_pts, cand_tris = cluster_point_triangle_candidates(px, sp["cell"], xe, self.ext_tris, self.ext_tri_ptr,
                                                                skin)
        cell_n = sp["cell"][cand_pts]
        cell_t = np.searchsorted(self.ext_tri_ptr, cand_tris, side="right") - 1
        lo, hi = np.minimum(cell_n, cell_t), np.maximum(cell_n, cell_t)
        keep = np.isin(lo * n_cells + hi, wanted)
        cand_pts, cand_tris, cell_n, cell_t = cand_pts[keep], cand_tris[keep], cell_n[keep], cell_t[keep]
        # order by (global id of a, global id of b): the same term order on any rank count
        key = self.ext_ids[cell_n] * (int(self.ext_ids.max()) + 1) + self.ext_ids[cell_t]
        order = np.lexsort((cand_tris, cand_pts, key))
        key, cand_pts, cand_tris, cell_n, cell_t = key[order], cand_pts[order], cand_tris[order], cell_n[order], \
            cell_t[order]
        if self.smooth:
            self._build_smooth(sp, key, cand_pts, cand_tris, cell_n)
            starts = np.empty(0, np.int64)  # no per-pair terms
        else:
            starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]]) if len(key) else np.empty(0, np.int64)
        for s0, s1 in zip(starts, np.r_[starts[1:], len(key)].astype(np.int64)):
            b = int(cell_t[s0])
            pts, ni = np.unique(cand_pts[s0:s1], return_inverse=True)
            ti = cand_tris[s0:s1] - self.ext_tri_ptr[b]
            ptr = np.zeros(len(pts) + 1, dtype=np.int64)
            np.cumsum(np.bincount(ni, minlength=len(pts)), out=ptr[1:])
            tris_b = self.ext_tris[self.ext_tri_ptr[b]:self.ext_tri_ptr[b + 1]]
            cid = int(self.ext_ids[b])
            if cid not in self._topology:  # a cell's surface connectivity never changes
                self._topology[cid] = edge_topology(tris_b)
            term = NodeSurfaceContact(np.column_stack([sp["i0"][pts], sp["i1"][pts]]), sp["area"][pts], tris_b, ptr,
                                      ti, self.kappa_p, topology=self._topology[cid],
                                      weights=np.column_stack([sp["w0"][pts], sp["w1"][pts]]))
            # global names of its set entries (cell ids, slave point in its cell,
            # triangle-in-cell): the same across list rebuilds (see _set_key)
            a = int(cell_n[s0])
            term.pair_ids = np.array([self.ext_ids[a], cid], np.int64)
            term.slave_names = sp["name"][pts]
            self.contacts.append(term)
        if self.with_adhesion:
            # one term over every candidate triangle pair, cell pair after cell pair in
            # the order of ``mine`` (the same values, added in the same order, as one
            # term per cell pair, without a Python call per pair)
            cells = np.array([[pos[int(i)], pos[int(j)]] for i, j in mine], dtype=np.int64)
            ta, tb = cluster_triangle_pair_candidates(xe, self.ext_tris, self.ext_tri_ptr, cells,
                                                      sc.adhesion.delta0 + skin)
            if len(ta):
                self.adhesions.append(Adhesion(self.ext_tris[ta], self.ext_tris[tb], sc.adhesion.kappa,
                                               sc.adhesion.delta0, sc.adhesion.smoothing))

    def _build_smooth(self, sp: dict, key, cand_pts, cand_tris, cell_n) -> None:
        """The smooth contact term of every candidate at once (ordered by directed pair in
        global ids, then slave point, then triangle: the order of the frozen formulation's
        terms): the slave points, their candidates as triangles of ``ext_tris`` (every own
        and ghost surface, with its cached connectivity)."""
        if not len(key):
            return
        new = np.r_[True, (key[1:] != key[:-1]) | (cand_pts[1:] != cand_pts[:-1])]
        first = np.flatnonzero(new)
        P = cand_pts[first]
        cand_ptr = np.r_[first, len(key)].astype(np.int64)
        edge_of, local = [], []
        n_edges = n_verts = 0
        for c in range(len(self.ext_ids)):
            cid = int(self.ext_ids[c])
            if cid not in self._topology:  # a cell's surface connectivity never changes
                self._topology[cid] = edge_topology(self.ext_tris[self.ext_tri_ptr[c]:self.ext_tri_ptr[c + 1]])
            ne, eo, verts, lo = self._topology[cid]
            edge_of.append(eo + n_edges)
            local.append(lo + n_verts)
            n_edges += ne
            n_verts += len(verts)
        topology = (n_edges, np.concatenate(edge_of), np.arange(n_verts), np.concatenate(local))
        self.contact_term = SmoothContact(np.column_stack([sp["i0"][P], sp["i1"][P]]),
                                          np.column_stack([sp["w0"][P], sp["w1"][P]]), sp["area"][P], cand_ptr,
                                          cand_tris, self.ext_tris, topology, self.kappa_p, slave_cell=cell_n[first])

    def _slave_points(self) -> dict:
        """The contact slave points of every own and halo cell, in extended numbering:
        ``contact.quadrature = "nodes"``: the surface nodes with their tributary areas;
        ``"edges"``: the nodes with a quarter of it and every edge midpoint with
        (3/4)(A_i/deg_i + A_j/deg_j) (once-refined nodal quadrature; the areas add up to
        the surface's). Arrays i0, i1, w0, w1 (a node is (i, i) with weights (1, 0)), area,
        cell, name (number among its cell's surface nodes ≥ 0; −1 − edge number for a
        midpoint): global names, the same on every rank count."""
        nodes = np.unique(self.ext_tris.ravel())
        cell = np.searchsorted(self.ext_node_ptr, nodes, side="right") - 1
        # a node's name is its number among its cell's surface nodes: the same for an own
        # cell (whose nodes include the interior ones) and for a ghost (surface only)
        name = np.arange(len(nodes)) - np.searchsorted(cell, cell)
        if self.scene.contact.quadrature == "nodes":
            return dict(i0=nodes, i1=nodes, w0=np.ones(len(nodes)), w1=np.zeros(len(nodes)), area=self.ext_areas[nodes],
                        cell=cell, name=name)
        e = np.sort(self.ext_tris[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        edges = np.unique(e, axis=0)  # sorted by first node: grouped by cell
        deg = np.bincount(edges.ravel(), minlength=self.n_ext)
        ecell = np.searchsorted(self.ext_node_ptr, edges[:, 0], side="right") - 1
        first = np.searchsorted(ecell, np.arange(len(self.ext_ids)))
        ename = -1 - (np.arange(len(edges)) - first[ecell])
        a = self.ext_areas
        e_area = 0.75 * (a[edges[:, 0]] / deg[edges[:, 0]] + a[edges[:, 1]] / deg[edges[:, 1]])
        # per cell: its nodes, then its edge midpoints
        cells = np.concatenate([cell, ecell])
        kind = np.concatenate([np.zeros(len(nodes), np.int64), np.ones(len(edges), np.int64)])
        order = np.lexsort((np.arange(len(cells)), kind, cells))
        return dict(i0=np.concatenate([nodes, edges[:, 0]])[order], i1=np.concatenate([nodes, edges[:, 1]])[order],
                    w0=np.concatenate([np.ones(len(nodes)), np.full(len(edges), 0.5)])[order],
                    w1=np.concatenate([np.zeros(len(nodes)), np.full(len(edges), 0.5)])[order],
                    area=np.concatenate([0.25 * a[nodes], e_area])[order], cell=cells[order],
                    name=np.concatenate([name, ename])[order])

    def _rebuild_pattern(self) -> None:
        """Collective. The pattern over own + ghost nodes, with the couplings other ranks
        add into own rows; the ghost DOFs their owners prescribe; a new Jacobian."""
        pb = self.problem
        n_own = self.store.n_nodes
        pairs = [t.node_pairs() for t in pb.terms]
        pairs = np.concatenate(pairs) if pairs else np.empty((0, 2), np.int64)
        extra = None
        if self.comm.size > 1:
            g = np.arange(n_own, self.n_ext)
            rows = np.concatenate([pairs[:, 0], pairs[:, 1], g])
            cols = np.concatenate([pairs[:, 1], pairs[:, 0], g])
            ghost = rows >= n_own
            if ghost.any():  # the distinct (row, column) pairs, as one integer key each
                gr, gc = self.col_map[rows[ghost]], self.col_map[cols[ghost]]
                width = int(gc.max()) + 1
                key = np.unique(gr * width + gc)
                gp = np.column_stack([key // width, key % width])
            else:
                gp = np.empty((0, 2), np.int64)
            extra = owner_pattern_extra(self.layout.mpi, self.layout, gp)
        pb.n_own = n_own
        pb.rebuild_pattern(n_nodes=self.n_ext, col_map=self.col_map, extra=extra)
        if self.exchange is not None:  # which ghost DOFs their owners prescribe
            mask = np.zeros((n_own, 3))
            mask.reshape(-1)[pb.fixed_dofs] = 1.0
            me = self.exchange.forward(mask)
            ghost_dofs = np.flatnonzero(me[n_own:].reshape(-1) > 0.5) + 3 * n_own
            pb.set_ghost_fixed(ghost_dofs)
        self.solver.reset_pattern(self.exchange)

    def _before_solve(self, x: np.ndarray, guess: np.ndarray) -> None:
        """Collective. The neighbour lists and the contact set for a solve from ``guess``
        (the step's predicted positions) of the step that starts at x. Smooth contact
        searches around the guess, which the solution is nearer to than x (the growing
        cluster's nodes move farther than skin/2 in a step); the frozen formulation
        freezes the set at x."""
        self._sets_seen = set()
        self._contact_checks = 0  # solutions checked this step
        if self.smooth:
            self._refresh(guess)
            return
        self._refresh(x)
        xe = self.ext_positions(x)
        for t in self.contacts:
            t.freeze(xe, self.freeze_margin)

    def _set_key(self, xe: np.ndarray) -> bytes:
        """Collective. A digest of the contact set found at xe over all ranks, in global
        names (cell ids, node and triangle numbers within their cells, feature), so that
        a set seen before in a step is recognised after list rebuilds too; every rank's
        digest in rank order (a rank whose own part did not change must not report a
        repeat)."""
        h = hashlib.sha1()
        for t in self.contacts:
            an, at, af = t._find(xe)[:3]
            if len(an):
                h.update(t.pair_ids.tobytes())
                h.update(np.ascontiguousarray(t.slave_names[an]).tobytes())
                h.update(np.ascontiguousarray(at).tobytes())
                h.update(np.ascontiguousarray(af).tobytes())
        return hashlib.sha1(b"".join(self.layout.mpi.allgather(h.digest()))).digest()

    def _after_solve(self, x_new: np.ndarray) -> bool:
        """A converged solve counts when its nodes stayed within the skin and its active
        contact set is the one it was solved with; otherwise refresh at x_new and re-solve.
        A set seen before in this step (the re-solves cycle, e.g. a node flipping between
        two features of a coarse surface: no set is consistent at this resolution) is
        accepted when the forces of the fresh and the frozen set differ by at most
        ``contact.cycle_rtol`` of the largest, also when a node left the skin (the next
        step's search then starts from the accepted positions); so is the solution of the
        step's last allowed re-solve (``max_resolves``) within the same bound: the set
        does not settle at this resolution, and cutting the step would not change that."""
        mpi = self.layout.mpi
        c = self.scene.contact
        if self.smooth:  # the closest points are fresh: only a node beyond the skin asks for more
            moved = mpi.allreduce(int(self._needs_rebuild(x_new)) if self.n_cells_total > 1 else 0, op=MPI.MAX)
            if moved:
                self.skin_resolves += 1
                self._refresh(x_new, force=True)
            return not moved
        # the step's contact re-solves are spent: no set settles at this resolution
        last = self._contact_checks >= c.max_resolves
        self._contact_checks += 1
        if mpi.allreduce(int(self._needs_rebuild(x_new)) if self.n_cells_total > 1 else 0, op=MPI.MAX):
            xe = self.ext_positions(x_new)
            if mpi.allreduce(int(any([t.active_set_changed(xe) for t in self.contacts])), op=MPI.MAX):
                key = self._set_key(xe)
                if key in self._sets_seen or last:
                    gap, f_max = self.active_set_residual(xe)
                    if gap <= c.cycle_rtol * f_max:
                        self._count_accepted(gap, cycling=True)
                        return True
                self._sets_seen.add(key)
            elif last:  # the same set, only a node beyond the skin: the next step searches
                return True
            self._refresh(x_new, force=True)
            xe = self.ext_positions(x_new)
            for t in self.contacts:
                t.freeze(xe, self.freeze_margin)
            return False
        xe = self.ext_positions(x_new)
        changed = any([t.active_set_changed(xe) for t in self.contacts])
        if mpi.allreduce(int(changed), op=MPI.MAX):
            gap, f_max = self.active_set_residual(xe)
            key = self._set_key(xe)
            cycling = key in self._sets_seen or last
            self._sets_seen.add(key)
            within = gap <= max(c.set_tolerance, c.set_rtol * f_max)
            if within or (cycling and gap <= c.cycle_rtol * f_max):
                self._count_accepted(gap, cycling=not within)
                return True
            self.active_set_resolves += 1
            for t in self.contacts:
                t.freeze(xe, self.freeze_margin)
            return False
        return True

    def _count_accepted(self, gap: float, cycling: bool) -> None:
        self.active_set_accepted += 1
        if cycling:
            self.cycle_accepted += 1
            self.cycle_gap_max = max(self.cycle_gap_max, gap)

    def active_set_residual(self, xe: np.ndarray) -> tuple[float, float]:
        """Collective. (largest nodal force by which the contact forces on the active set
        found afresh at xe differ from those of the frozen set the solve used, i.e. the
        residual of the unfrozen problem at a solution of the frozen one; largest nodal
        contact force on the fresh set), both in nN."""
        r = np.zeros_like(xe)
        r_new = np.zeros_like(xe)
        for t in self.contacts:
            t.add_residual(xe, r)  # frozen set
            t.frozen = False
            try:
                t.add_residual(xe, r_new)
            finally:
                t.frozen = True
        n_own = self.store.n_nodes
        out = []
        for v in (r - r_new, r_new):
            if self.exchange is not None:
                own = np.empty(3 * n_own)
                self.exchange.reverse(v, own)
                own = own.reshape(-1, 3)
            else:
                own = v[:n_own].copy()
            own.reshape(-1)[self.problem.fixed_dofs] = 0.0
            out.append(float(np.linalg.norm(own, axis=1).max()) if own.size else 0.0)
        mpi = self.layout.mpi
        return float(mpi.allreduce(out[0], op=MPI.MAX)), float(mpi.allreduce(out[1], op=MPI.MAX))

    # -- measurements ---------------------------------------------------------------------
    def cell_rows(self, cell_id: int) -> np.ndarray:
        """Local (own or ghost) node rows of a cell on this rank (ghost: surface only)."""
        k = np.flatnonzero(self.ext_ids == cell_id) if hasattr(self, "ext_ids") else np.flatnonzero(
            self.store.ids == cell_id)
        if len(k) == 0:
            return np.empty(0, np.int64)
        ptr = self.ext_node_ptr if hasattr(self, "ext_ids") else self.store.node_ptr
        return np.arange(ptr[k[0]], ptr[k[0] + 1])

    def interaction_forces(self, cell_id: int) -> tuple[np.ndarray, np.ndarray]:
        """Collective. Total contact and adhesion force vectors on a cell (nN)."""
        xe = self.ext_positions(self.store.x)
        rows = self.cell_rows(cell_id)
        out = []
        for terms in ([self.contact_term] if self.contact_term is not None else [], self.adhesions):
            r = np.zeros_like(xe)
            for t in terms:
                t.add_residual(xe, r)
            out.append(-r[rows].sum(axis=0) if len(rows) else np.zeros(3))
        fc, fa = self.comm.allreduce(np.array(out), op=MPI.SUM)
        return fc, fa

    def owned_positions(self) -> dict[int, np.ndarray]:
        """This rank's cells' current positions by id."""
        st = self.store
        return {int(i): st.x[st.node_ptr[c]:st.node_ptr[c + 1]] for c, i in enumerate(st.ids)}

    def gather_positions(self) -> dict[int, np.ndarray] | None:
        """Collective. Every cell's positions by id, on rank 0 (None elsewhere)."""
        parts = self.comm.gather(self.owned_positions(), root=0)
        if self.comm.rank != 0:
            return None
        out = {}
        for p in parts:
            out.update(p)
        return out

    # -- load balance --------------------------------------------------------------------
    def cell_weights(self) -> np.ndarray:
        """DOFs of each own cell (the graph's vertex weights)."""
        return 3 * np.diff(self.store.node_ptr)

    def load_imbalance(self) -> float:
        """Collective. max rank DOFs / mean rank DOFs."""
        w = np.array(self.layout.mpi.allgather(int(self.cell_weights().sum())), float)
        return float(w.max() / w.mean()) if w.mean() > 0 else 1.0

    def repartition(self, force: bool = False) -> int:
        """Collective. METIS on the current cell graph; migrate the cells whose part
        changed (relabelled to keep moves few). Returns the number of cells moved."""
        mpi = self.layout.mpi
        st = self.store
        x = st.x
        spheres = bounding_spheres(x, st.tris, st.tri_ptr) if st.n_cells else BoundingSpheres(np.empty((0, 3)),
                                                                                            np.empty(0))
        table = exchange_spheres(mpi, st.ids, spheres, self.reach)
        pairs = table.pairs(self.reach)
        owner = dict(zip(table.ids.tolist(), table.owners.tolist()))
        own_pairs = pairs[[owner[int(i)] == mpi.rank for i in pairs[:, 0]]] if len(pairs) else pairs
        everything = mpi.gather((st.ids, self.cell_weights(), own_pairs), root=0)
        new_parts = None
        if mpi.rank == 0:
            ids = np.concatenate([e[0] for e in everything])
            w = np.concatenate([e[1] for e in everything])
            old = np.concatenate([np.full(len(e[0]), q, np.int64) for q, e in enumerate(everything)])
            pr = np.concatenate([e[2] for e in everything]) if everything else np.empty((0, 2), np.int64)
            order = np.argsort(ids)
            ids, w, old = ids[order], w[order], old[order]
            idx = np.searchsorted(ids, pr) if len(pr) else np.empty((0, 2), np.int64)
            graph = cell_graph(len(ids), idx.reshape(-1, 2), vertex_weights=w.astype(np.int64))
            from decomposition import repartition as metis_repartition
            new, _ = metis_repartition(graph, old, mpi.size, threshold=1.0 if force else None)
            new_parts = dict(zip(ids.tolist(), np.asarray(new).tolist()))
        new_parts = mpi.bcast(new_parts, root=0)
        dest = np.array([new_parts[int(i)] for i in st.ids], np.int64)
        return self.migrate(dest)

    def migrate(self, dest: np.ndarray) -> int:
        """Collective. Send own cell c to rank ``dest[c]`` with its whole state (reference
        and current nodes, predictor history, tets, surface, node sets, age, g, phase,
        material); rebuild layout, terms and solver. Returns the cells moved (all ranks)."""
        mpi = self.layout.mpi
        st = self.store
        dest = np.asarray(dest, np.int64)
        moved = int(mpi.allreduce(int((dest != mpi.rank).sum())))
        if moved == 0:
            return 0
        ev = event("Migration")
        ev.begin()
        x_last = self._last[0] if self._last is not None else None
        packs = [[] for _ in range(mpi.size)]
        keep = []
        fresh = self._fresh
        for c in range(st.n_cells):
            pack = self._pack(c, x_last)
            if fresh is not None and fresh[c]:
                pack["x_last"] = None  # a daughter without a history yet (Simulation._fresh)
            (keep if dest[c] == mpi.rank else packs[dest[c]]).append(pack)
        got = mpi.alltoall(packs)
        cells = keep + [p for q in got for p in q]
        cells.sort(key=lambda p: p["id"])
        store = _store_from_packs(cells, self.scene)
        xl, self._fresh = pack_history(cells, self._last is not None)
        self._build(store, xl)
        self.migrations += 1
        self.cells_moved += moved
        ev.end()
        return moved

    def _pack(self, c: int, x_last: np.ndarray | None) -> dict:
        st = self.store
        n0, n1 = st.node_ptr[c], st.node_ptr[c + 1]
        sl = slice(n0, n1)
        sets = {k: v[(v >= n0) & (v < n1)] - n0 for k, v in st.node_sets.items()}
        return {"id": int(st.ids[c]), "X": st.X[sl].copy(), "x": st.x[sl].copy(),
                "x_last": None if x_last is None else x_last[sl].copy(),
                "tets": st.tets[st.tet_ptr[c]:st.tet_ptr[c + 1]] - n0,
                "tris": st.tris[st.tri_ptr[c]:st.tri_ptr[c + 1]] - n0,
                "sets": sets, "age": float(st.age[c]), "g": float(st.g[c]), "phase": int(st.phase[c]),
                "lam": float(st.lam[c]), "mu": float(st.mu[c])}

    # -- the run ------------------------------------------------------------------------
    def maybe_rebalance(self, k: int) -> None:
        """Collective. Repartition after step k when the scene asks for it."""
        b = self.scene.balance
        if self.comm.size == 1:
            return
        if (b.every > 0 and k % b.every == 0) or self.load_imbalance() > b.threshold:
            self.repartition(force=b.every > 0 and k % b.every == 0)

    def destroy(self) -> None:
        if self.exchange is not None:
            self.exchange.destroy()
        super().destroy()


def pack_history(cells: list[dict], has_history: bool) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The predictor's last positions of packed cells in their order (a pack without
    ``x_last``, a daughter that has none yet, at rest: its positions) and which cells
    those are (None when none is), for a run that has a history (``has_history``);
    (None, None) otherwise."""
    if not has_history:
        return None, None
    xl = np.concatenate([p["x"] if p["x_last"] is None else p["x_last"] for p in cells]) if cells else \
        np.empty((0, 3))
    fresh = np.array([p["x_last"] is None for p in cells], dtype=bool)
    return xl, (fresh if fresh.any() else None)


def _store_from_packs(cells: list[dict], scene: Scene) -> CellStore:
    meshes = [meshmod.Mesh(p["X"], p["tets"], p["tris"], p["sets"]) for p in cells]
    st = CellStore.from_meshes([p["id"] for p in cells], meshes, scene.material.lam, scene.material.mu)
    if cells:
        st.x[:] = np.concatenate([p["x"] for p in cells])
        st.age[:] = [p["age"] for p in cells]
        st.g[:] = [p["g"] for p in cells]
        st.phase[:] = [p["phase"] for p in cells]
        st.lam[:] = [p["lam"] for p in cells]
        st.mu[:] = [p["mu"] for p in cells]
    return st

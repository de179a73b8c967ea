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
moved farther is solved again with fresh candidates.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from mpi4py import MPI

from decomposition import cell_graph, partition
from hpccell import mesh as meshmod
from hpccell.analytic import young_poisson
from hpccell.balance import Balancer
from hpccell.cells import CellStore
from hpccell.halo import ExtendedCells, GhostExchange, HaloCells, exchange_spheres, request_halo
from hpccell.linsys import CellView
from hpccell.interactions import build_interactions
from hpccell.localsolve import RTOL as LOCAL_RTOL
from hpccell.localsolve import hot_cells, region_state, solve_region
from hpccell.neighbours import BoundingSpheres, bounding_spheres, candidate_pairs
from hpccell.parallel import Log
from hpccell.petsc import Layout, event
from hpccell.physics.adhesion import Adhesion
from hpccell.physics.base import TermContext
from hpccell.physics.dirichlet import Dirichlet
from hpccell.physics.drag import Drag
from hpccell.physics.elastic import NeoHookeanGrowth
from hpccell.problem import Problem
from hpccell.scene import Scene
from hpccell.simulation import QuasiStaticRun
from hpccell.solver import ATOL, NonlinearSolver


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

    #: the solver's stops (contact.watch_stops, contact.local_solves) apply to this run
    #: (not to a local solve's own run)
    nested_stops = True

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
        self.skin_resolves = 0  # solves repeated because a node left the neighbour-list skin
        # a solve stops this many times at most when a node leaves the skin on the way,
        # and goes on from there with fresh lists (NonlinearSolver.watch)
        self.stale_stops = sc.contact.watch_stops if self.nested_stops else 0
        # ... once the solve's residual norm is below this (contact.watch_below; 0: always)
        self.watch_below = sc.contact.watch_below
        self.watch_stops = 0  # those stops
        # a solve stops this many times at most to solve the few cells its residual
        # gathered in alone (hpccell/localsolve.py), and goes on from there
        self.max_local_solves = sc.contact.local_solves if self.nested_stops else 0
        self.local_solves = 0  # those local solves
        self.local_its = 0  # and their Newton iterations
        self.max_watch_stops = self.stale_stops + self.max_local_solves
        self._budget = [0, 0]  # (stale, local) stops left in the current solve
        self._pending = None  # the hot cells of a stop for a local solve
        self._step_span = (0.0, 0.0)  # (t, Δt) of the step being tried
        # the mesh that sets the mesh size h (κ_p) on every rank: a local solve's run gets it
        # (the growing cluster passes one; a run without it never stops for a local solve)
        self.template = template
        self.search_time = 0.0
        # re-solves per step: the contact's (a node left the skin), plus a subclass's (the
        # servo shell's)
        self.max_resolves = sc.contact.max_resolves + extra_resolves
        self.balancer = Balancer(self)  # repartition and migration of the cells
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
        self.elastic = self._elastic_term(st)
        self.base_terms = [self.elastic]
        if sc.drag.eta > 0:
            self.base_terms.append(Drag(st.reference_nodal_volumes(), sc.drag.eta))
        self.base_terms += self._extra_terms(st)
        self.contact_term = None
        self.adhesions: list[Adhesion] = []
        self._areas = st.reference_nodal_areas()
        self._topology = {}
        self.halo = HaloCells.empty()
        self.ext: ExtendedCells | None = None  # the own + halo view, made by each list build
        self._x_built = None
        if self.exchange is not None:
            self.exchange.destroy()
        self.exchange = GhostExchange(self.layout, np.empty(0, np.int64)) if self.comm.size > 1 else None
        self.problem = Problem(st.n_nodes, self.base_terms, self._constraints(0.0))
        if self.solver is not None:
            self.solver.destroy()
        # Newton steps longer than contact.max_step are shortened (a Levenberg-Marquardt
        # shift, see NonlinearSolver._precheck): free cells roll and slide along weakly
        # dragged modes, and unbounded steps there cost cuts and make the path depend on
        # round-off (docs/parallel.md)
        self.solver = NonlinearSolver(self.problem, self.layout, prefix=self.prefix, exchange=self.exchange,
                                      max_step=sc.contact.max_step, cells=st.node_ptr,
                                      held_cells=self._held_cells(st),
                                      view=CellView.own(st.ids, st.node_ptr, self.comm.rank, self.layout.start))
        if self.max_watch_stops > 0:
            self.solver.watch(self._watch)
        self._last = None if x_last is None else (x_last, self._last[1])

    def _elastic_term(self, st: CellStore) -> NeoHookeanGrowth:
        """The cells' neo-Hookean growth term, at their growth stretches."""
        term = NeoHookeanGrowth(st.X, st.tets, st.per_tet(st.lam), st.per_tet(st.mu))
        term.set_growth(st.per_tet(st.g))
        return term

    def _held_cells(self, st: CellStore) -> np.ndarray | None:
        """Hook: a mask of the own cells whose nodes are all prescribed (none)."""
        return None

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

    def _lists_stale(self, x: np.ndarray) -> bool:
        """Collective. Have the lists gone stale at the own positions x (on any rank)?
        Asked at a solution and by the solver's watch during a solve
        (contact.watch_stops)."""
        if self.n_cells_total < 2:
            return False
        return bool(self.layout.mpi.allreduce(int(self._needs_rebuild(x)), op=MPI.MAX))

    def _watch(self, x: np.ndarray) -> bool:
        """Collective. The solver's watch after a Newton iteration: stop when the lists
        went stale (contact.watch_stops; checked once the residual norm is below
        contact.watch_below, where that is set), or when the residual gathered in a few cells
        while the solve crawls (contact.local_solves; their ids kept for the local solve),
        each while the solve has stops of that kind left. The same answer on every rank."""
        if self._budget[0] > 0 and (self.watch_below <= 0.0 or self.solver.fnorms[-1] < self.watch_below) \
                and self._lists_stale(x):
            self._pending = None
            return True
        if self._budget[1] > 0 and self.template is not None:
            hot = hot_cells(self.layout.mpi, self.store, self.solver.residual_array(), self.solver.fnorms,
                            self.n_cells_total)
            if hot is not None:
                self._pending = hot
                return True
        return False

    def _solve(self, guess: np.ndarray):
        self._budget = [self.stale_stops, self.max_local_solves]
        return super()._solve(guess)

    def _after_stale(self, x_iter: np.ndarray) -> None:
        """The solve stopped at its iterate x_iter, which it goes on from. The lists went
        stale: rebuilt there (cheaper than converging on the stale lists and re-solving).
        Or its residual gathered in a few cells: those solved alone, against their
        neighbours held at x_iter (:func:`hpccell.localsolve.solve_region`), and the lists
        rebuilt if that moved a node beyond the skin."""
        if self._pending is None:
            self._budget[0] -= 1
            self.watch_stops += 1
            self._refresh(x_iter, force=True)
            return
        hot, self._pending = self._pending, None
        self._budget[1] -= 1
        self.local_solves += 1
        self.local_its += solve_region(self, x_iter, hot, max(ATOL, LOCAL_RTOL * self.solver.fnorms[-1]))
        self._refresh(x_iter)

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
        pairs = self._select_pairs(table.pairs(self.reach))
        owner = dict(zip(table.ids.tolist(), table.owners.tolist()))
        me = mpi.rank
        mine = pairs[[owner[int(i)] == me for i in pairs[:, 0]]] if len(pairs) else pairs
        self.pairs = mine
        foreign = np.unique(mine[:, 1][[owner[int(j)] != me for j in mine[:, 1]]]) if len(mine) else \
            np.empty(0, np.int64)
        self.halo = halo = request_halo(mpi, foreign, np.array([owner[int(j)] for j in foreign], np.int64),
                                        self._surface_of)
        self.ext = ExtendedCells.of(st, halo, self.layout.start, self._areas)  # own + ghost
        if self.exchange is not None:
            self.exchange.destroy()
            self.exchange = GhostExchange(self.layout, halo.nodes)
            self.halo_bytes = self.exchange.bytes_forward
        xe = self.ext_positions(x)
        built = build_interactions(self.scene, self.ext, xe, mine, self.kappa_p, self._topology)
        self.contact_term, self.adhesions = built.contact_term, built.adhesions
        self._terms = self.base_terms + ([self.contact_term] if self.contact_term is not None else []) + self.adhesions

    def _select_pairs(self, pairs: np.ndarray) -> np.ndarray:
        """Hook: the candidate pairs (global ids) that get terms; all of them."""
        return pairs

    def _rebuild_pattern(self) -> None:
        """Collective. The problem's terms over own + ghost nodes, the ghost DOFs their
        owners prescribe, and the solver told (the cells' view for the two-level one)."""
        pb = self.problem
        n_own = self.store.n_nodes
        pb.n_own = n_own
        pb.set_terms(self._terms, n_nodes=self.ext.n_nodes)
        if self.exchange is not None:  # which ghost DOFs their owners prescribe
            mask = np.zeros((n_own, 3))
            mask.reshape(-1)[pb.fixed_dofs] = 1.0
            me = self.exchange.forward(mask)
            ghost_dofs = np.flatnonzero(me[n_own:].reshape(-1) > 0.5) + 3 * n_own
            pb.set_ghost_fixed(ghost_dofs)
        ext = self.ext
        owners = np.concatenate([np.full(self.store.n_cells, self.comm.rank, np.int64), self.halo.owners])
        view = CellView(ext.ids, ext.node_ptr, owners, ext.col_map, self.pairs, self.store.n_cells)
        self.solver.reset_pattern(self.exchange, view)

    def _before_solve(self, x: np.ndarray, guess: np.ndarray) -> None:
        """Collective. The neighbour lists for a solve from ``guess`` (the step's predicted
        positions) of the step that starts at x: built around the guess, which the
        solution is nearer to than x (the growing cluster's nodes move farther than
        skin/2 in a step)."""
        self._refresh(guess)

    def _after_solve(self, x_new: np.ndarray) -> bool:
        """A converged solve counts when its nodes stayed within the skin (the closest
        points are measured afresh at every evaluation); otherwise the lists are
        refreshed at x_new and the solve repeated."""
        moved = self._lists_stale(x_new)
        if moved:
            self.skin_resolves += 1
            self._refresh(x_new, force=True)
        return not moved

    # -- measurements ---------------------------------------------------------------------
    def cell_rows(self, cell_id: int) -> np.ndarray:
        """Local (own or ghost) node rows of a cell on this rank (ghost: surface only)."""
        view = self.ext if self.ext is not None else self.store
        k = np.flatnonzero(view.ids == cell_id)
        if len(k) == 0:
            return np.empty(0, np.int64)
        ptr = view.node_ptr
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
    # -- load balance: self.balancer (hpccell/balance.py) ---------------------------------
    def maybe_rebalance(self, k: int) -> None:
        """Collective. Repartition after step k when the scene asks for it."""
        self.balancer.maybe(k)

    # -- the run ------------------------------------------------------------------------
    def destroy(self) -> None:
        if self.exchange is not None:
            self.exchange.destroy()
        super().destroy()


class LocalRegionRun(ClusterRun):
    """The subproblem of a local solve (:mod:`hpccell.localsolve`) on ``MPI.COMM_SELF``:
    the packed cells (hot ones and their neighbours, in id order), the neighbours
    (``ring``) held where they are, at the parent's step (t, Δt) with its step-start
    positions and trial growth; the parent's scene, mesh size and prefix (+ ``local_``),
    the absolute tolerance ``atol``."""

    nested_stops = False

    def __init__(self, parent: ClusterRun, packs: list[dict], ring: np.ndarray, t: float, dt: float,
                 atol: float):
        self._held, self._ring = None, np.asarray(ring, np.int64)
        super().__init__(parent.scene, MPI.COMM_SELF, None, prefix=parent.prefix + "local_",
                         template=parent.template, store=CellStore.from_packs(packs))
        self.solver.snes.setTolerances(atol=atol)
        if self.solver.ew is not None:
            # inexact Newton as in the global solve: exact linear steps below EW_FINISH
            # times ATOL; times atol (up to a tenth of the global ‖F‖) they were exact from
            # the first iteration on
            self.solver.ew.finish *= ATOL / atol
        x_prev, self._held = region_state(self.store, packs, ring)
        self.problem.set_constraints(self._constraints(t))
        self.problem.update(TermContext(time=t, dt=dt, x_prev=x_prev))

    def _constraints(self, t: float) -> list[Dirichlet]:
        held = [self._held] if self._held is not None else []
        return super()._constraints(t) + held

    def _elastic_term(self, st: CellStore) -> NeoHookeanGrowth:
        """The free cells' tets only: a held cell's elastic energy is a constant."""
        free = ~np.isin(st.ids, self._ring)
        tets = np.concatenate([np.arange(st.tet_ptr[c], st.tet_ptr[c + 1]) for c in np.flatnonzero(free)]) \
            if free.any() else np.empty(0, np.int64)
        term = NeoHookeanGrowth(st.X, st.tets[tets], st.per_tet(st.lam)[tets], st.per_tet(st.mu)[tets])
        term.set_growth(st.per_tet(st.g)[tets])
        return term

    def _held_cells(self, st: CellStore) -> np.ndarray:
        return np.isin(st.ids, self._ring)

    def _select_pairs(self, pairs: np.ndarray) -> np.ndarray:
        """The pairs with a free (hot) cell: two held cells' terms are a constant."""
        if not len(pairs):
            return pairs
        return pairs[~(np.isin(pairs[:, 0], self._ring) & np.isin(pairs[:, 1], self._ring))]

    def solve(self) -> tuple[int, bool, np.ndarray]:
        """(Newton iterations, converged, positions): from the packed positions, with the
        lists' re-solves of a step."""
        guess = self.store.x.copy()
        self._before_solve(guess, guess)
        res = self._solve_settled(guess)
        return res.newton_its, res.converged, guess

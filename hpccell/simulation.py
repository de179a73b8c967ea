"""A run: cells on ranks, the scene's terms, the solver, the step loop and its outputs.

Scene kind ``compression`` (the chapter's test and any plate-loading run): one cell
between two rigid plates whose gap closes linearly in time from the cell's diameter to
(1 − loading.max_strain) of it, while the cell grows by its growth law (none in the
compression test). Each step solves the quasi-static equilibrium with drag; a step the
solver cannot take is halved and retried (loading.max_cuts times) and leaves no trace.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mpi4py import MPI

from decomposition import contiguous_partition
from hpccell import mesh as meshmod
from hpccell.analytic import young_poisson
from hpccell.cells import CellStore
from hpccell.io.series import CSVSeries
from hpccell.io.xdmf import SurfaceSeries
from hpccell.parallel import Log, agreed_write, is_agreed, on_root
from hpccell.petsc import Layout
from hpccell.physics.base import TermContext
from hpccell.physics.dirichlet import Dirichlet
from hpccell.physics.drag import Drag
from hpccell.physics.elastic import NeoHookeanGrowth, min_jacobian
from hpccell.physics.growth import growth_factor
from hpccell.physics.plates import Plates
from hpccell.problem import Problem
from hpccell.scene import Scene
from hpccell.solver import NonlinearSolver
from hpccell.stepper import Clock, LoadingSurfaces, Rebalance, StepLine, StepReport, WriteRows
from hpccell.testhooks import injected_fault

COMPRESSION_COLUMNS = ("relative_diameter_change", "force_nN", "newton_its")
STEP_COLUMNS = ("step", "time_h", "relative_diameter_change", "force_nN", "force_bottom_nN",
                "max_penetration_um", "g", "volume_um3", "min_J", "newton_its", "linear_its",
                "step_cuts", "shifted_directions", "wall_s")


class StepFailure(RuntimeError):
    """The step control ran out of cuts: names the step, the time and the reason. Raised
    on every rank alike (the solver's convergence is collective)."""

    hpccell_agreed = True


def failure_reason(res) -> str:
    """Why a solve failed, for a StepFailure's message: the solver's reason, and whether
    a tet inverted."""
    return res.reason + (", a tet inverted (J <= 0)" if res.domain_error else "")


@dataclass
class StepRecord:
    step: int
    time: float
    strain: float
    force: float
    force_bottom: float
    penetration: float
    g: float
    volume: float
    min_J: float
    newton_its: int
    linear_its: int
    cuts: int
    shifted: int
    wall: float


class QuasiStaticRun:
    """The step machinery every run kind shares (subclasses build store, terms, solver).

    Subclasses set ``scene, comm, out, log, store, elastic, problem, solver`` and
    implement ``_set_state(t, dt, x_prev)`` (time-dependent loads, growth, the drag
    anchor). ``_before_solve`` / ``_after_solve`` are hooks for terms whose candidate
    sets depend on the positions (contact, adhesion).
    """

    _last = None  # (positions before, Δt) of the last accepted step: the predictor
    max_resolves = 6  # re-solves of a step whose candidates changed at the solution

    def _scene_constraints(self, target: np.ndarray) -> list[Dirichlet]:
        """The scene's Dirichlet constraints: named node sets held at ``target`` (n, 3),
        ``constraints.fixed`` in all components, ``constraints.fixed_xy`` in x and y."""
        st, sc = self.store, self.scene
        cons = [Dirichlet(st.node_sets[name], target[st.node_sets[name]]) for name in sc.constraints.fixed]
        cons += [Dirichlet(st.node_sets[name], target[st.node_sets[name]], components=(0, 1))
                 for name in sc.constraints.fixed_xy]
        return cons

    def _apply_growth(self, t: float) -> None:
        """Every cell at age t: its growth stretch g(t) from the scene's law, into the store
        and the elastic term."""
        sc = self.scene
        g = growth_factor(sc.growth.law, np.full(self.store.n_cells, t), sc.growth.final, sc.growth.duration)
        self.store.age[:] = t
        self.store.g[:] = g
        self.elastic.set_growth(self.store.per_tet(g))

    def _before_solve(self, x: np.ndarray, guess: np.ndarray) -> None:
        """Hook: refresh position-dependent candidates before a solve from x."""

    def _after_solve(self, x_new: np.ndarray) -> bool:
        """Hook: True if the converged x_new is valid for the candidates it was solved
        with; False asks for one more solve from x_new (candidates were refreshed)."""
        return True

    #: stops of one solve by the solver's watch (:meth:`NonlinearSolver.watch`) after
    #: which it runs to its end unwatched
    max_watch_stops = 0

    def _after_stale(self, x_iter: np.ndarray) -> None:
        """Hook: the solve stopped at x_iter because what it watches went stale; refresh
        it there (the solve goes on from x_iter). A run that watches nothing
        (``max_watch_stops`` = 0, the loading protocols) never stops there."""

    def _solve(self, guess: np.ndarray):
        """Collective. One solve from ``guess`` as the step control sees it: with the
        solver's watch, the pieces between its stops (each followed by
        :meth:`_after_stale` at the iterate) make one solve, their iterations summed."""
        res = self.solver.solve(guess, watch=self.max_watch_stops > 0)
        its, lits, stops = res.newton_its, res.linear_its, 0
        while res.stale:
            stops += 1
            self._after_stale(guess)
            res = self.solver.solve(guess, watch=stops < self.max_watch_stops)
            its += res.newton_its
            lits += res.linear_its
        res.newton_its, res.linear_its = its, lits
        return res

    def try_step(self, t0: float, t1: float):
        """Collective. Attempt one step; on failure nothing changes (returns None).

        The initial guess extrapolates the last accepted step linearly in time (about a
        third fewer Newton iterations than starting from the previous state).
        """
        x0 = self.store.x
        g0 = self.store.g.copy()
        self._step_span = (t1, t1 - t0)
        self._set_state(t1, t1 - t0, x0)
        if self._last is not None:
            x_before, dt_before = self._last
            guess = x0 + (x0 - x_before) * ((t1 - t0) / dt_before)
        else:
            guess = x0.copy()
        self._grow_guess(guess, g0)
        self._before_solve(x0, guess)
        res = self._solve_settled(guess)
        if not res.converged:
            return res, None
        return res, guess

    def _solve_settled(self, guess: np.ndarray):
        """Collective. Solve from ``guess`` (updated in place), and again while
        :meth:`_after_solve` finds the solution's candidates changed, up to
        ``max_resolves`` times; the iterations summed over the solves. Not converged when
        a solve failed or the candidates never settled."""
        res = self._solve(guess)
        its, lits = res.newton_its, res.linear_its
        most = first = its
        solves = 1
        valid = False
        for _ in range(self.max_resolves + 1):
            if not res.converged:
                break
            if self._after_solve(guess):
                valid = True
                break
            res = self._solve(guess)
            solves += 1
            its += res.newton_its
            lits += res.linear_its
            most = max(most, res.newton_its)
        res.newton_its, res.linear_its = its, lits
        # the hardest single solve: the adaptive Δt judges a step by it, since re-solves
        # come from nodes on feature boundaries, not from the step length
        res.max_solve_its = most
        res.solves, res.first_solve_its = solves, first
        if res.converged and not valid:  # the candidates never settled: cut the step
            res.converged, res.reason = False, f"candidates still changing after {self.max_resolves} re-solves"
        return res

    def _trial_growth(self) -> np.ndarray:
        """Every own cell's growth stretch g for the step being tried."""
        return self.store.g

    #: own cells (store order) whose predictor history is their current position (the
    #: daughters of the last division), or None: _grow_guess grows their guess
    _fresh: np.ndarray | None = None

    def _grow_guess(self, guess: np.ndarray, g0: np.ndarray) -> None:
        """A growth-consistent first guess where the motion predictor has no history (the
        first step, after a division or a restart without it): each cell scaled about its
        node centroid by its growth ratio over the step (g_new / g_old), so that F_d ≈ I
        where the cell was stress-free. Positions that lag the growth put every element
        into compression, out of equilibrium, and make the tangent indefinite (the
        geometric stiffness of its rotations turns negative; docs/solvers.md#two-level).
        With a history the predictor already carries the growth as the cells took it
        (confined cells grow less than g), and scaling it again would overlap them."""
        st = self.store
        ratio = self._trial_growth() / g0
        if st.n_cells == 0 or np.all(ratio == 1.0):
            return
        if self._last is not None:  # only the cells without a history of their own
            if self._fresh is None or not self._fresh.any():
                return
            ratio = np.where(self._fresh, ratio, 1.0)
        ptr = st.node_ptr
        counts = np.diff(ptr)
        cell = np.repeat(np.arange(st.n_cells), counts)
        c = np.add.reduceat(guess, ptr[:-1], axis=0) / counts[:, None]
        guess[:] = c[cell] + ratio[cell, None] * (guess - c[cell])

    def advance(self, k: int, t: float, t_target: float, max_cuts: int, where) -> tuple[float, int, int, int]:
        """Collective. Take the time from t to t_target, halving the step on failure.

        Returns (t, Newton its, linear its, cuts); raises StepFailure after ``max_cuts``
        halvings, with ``where(t1)`` describing the state in the message. A rejected
        attempt leaves the state untouched.
        """
        cuts = its = lits = 0
        dt = t_target - t
        tol = 1e-12 * max(abs(t_target), 1.0)
        while t < t_target - tol:
            t1 = min(t + dt, t_target)
            res, x_new = self.try_step(t, t1)
            its += res.newton_its
            lits += res.linear_its
            if x_new is None:
                cuts += 1
                if cuts > max_cuts:
                    raise StepFailure(
                        f"step {k} (t = {t1:.6g} h, {where(t1)}): the solver failed {cuts} times "
                        f"({failure_reason(res)}), down to Δt = {dt:.3g} h; "
                        f"loading.max_cuts = {max_cuts} reached")
                dt *= 0.5
                continue
            if not np.isfinite(x_new).all():  # pragma: no cover - guarded by the solver
                raise StepFailure(f"step {k}: non-finite positions after a converged solve")
            self._last = (self.store.x.copy(), t1 - t)
            self.store.x[:] = x_new
            t = t1
        return t, its, lits, cuts

    # -- the loading protocol's step loop (compression, two cells, lattice) ------------------
    #: the step line of every step (else of the first, the last and every tenth of them)
    log_every_step = False
    #: repartition after a step when [balance] asks for it
    rebalances = False

    def run(self, writers: bool = True, **start) -> list:
        """Collective. The step loop of every kind: ``start(writers, **start)``, then
        ``step()`` after ``step()`` until ``done``, each followed by the triggers
        (hpccell.stepper), then ``finish()`` (best effort on the way out of an error, so
        that a second failure does not hide the first). Raises StepFailure when a step
        cannot be taken. Returns ``result()``: a loading run's ``loading.steps`` records."""
        self.start(writers, **start)
        try:
            while not self.done:
                report = self.step()
                injected_fault(self.comm.rank, report.step)
                for trigger in self.triggers:
                    trigger(self, report)
        except BaseException as exc:
            # collective clean-up only after an error every rank raised alike: one rank's
            # own error goes straight to the CLI's safety net, which aborts the job (the
            # other ranks may be waiting in a collective that this rank will not join)
            if is_agreed(exc, self.comm):
                self.finish(best_effort=True)
            raise
        self.finish()
        return self.result()

    def result(self) -> list:
        return self.records

    def start(self, writers: bool = True) -> None:
        """Collective. Open the outputs, log the header and set the clock."""
        L = self.scene.loading
        self.series, self.surfaces = self.open_outputs(writers)
        self.log(self.header())
        self._wall0 = time.perf_counter()
        self.clock = Clock(0.0, L.duration / L.steps, 0, 0)
        self.triggers = [WriteRows(), LoadingSurfaces(), StepLine()] + ([Rebalance()] if self.rebalances else [])

    def wall(self) -> float:
        return time.perf_counter() - self._wall0

    @property
    def done(self) -> bool:
        return self.clock.step >= self.scene.loading.steps

    def step(self) -> StepReport:
        """Collective. One loading step: from the clock's time to the next of the
        ``loading.steps`` equal targets, halving on failure (``advance``); its record."""
        L, c = self.scene.loading, self.clock
        k = c.step + 1
        before = self.before_step()
        t, its, lits, cuts = self.advance(k, c.t, k * c.dt, L.max_cuts, self.where)
        c.t, c.step = t, k
        rec = self.record(k, t, its, lits, cuts, before, self.wall())
        self.records.append(rec)
        return StepReport(k, t, c.dt, its, cuts + 1, False, rec)

    def finish(self, best_effort: bool = False) -> None:
        for s in self.series:
            s.close()

    def log_step(self, report: StepReport) -> None:
        k, n = report.step, self.scene.loading.steps
        if self.log_every_step or k == 1 or k == n or k % max(1, n // 10) == 0:
            self.log(self.step_line(report.row))

    def write_rows(self, rec) -> None:
        """The record's rows into the run's CSV series (the first series by default)."""
        self.series[0].append(rec.row())

    # the loading protocol's parts each kind fills in
    def open_outputs(self, writers: bool) -> tuple[list, SurfaceSeries | None]:
        """Collective. (the CSV series, the ParaView series or None)."""
        raise NotImplementedError

    def header(self) -> str:
        raise NotImplementedError

    def before_step(self):
        """What ``record`` needs from before the step (e.g. counters); None by default."""
        return None

    def where(self, t: float) -> str:
        """The state at time t, for a StepFailure's message."""
        return f"t = {t:.4g} h"

    def record(self, k, t, its, lits, cuts, before, wall):
        raise NotImplementedError

    def step_line(self, rec) -> str:
        raise NotImplementedError

    def pressures(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean pressure p = −tr σ / 3 (kPa) per node (volume-weighted over its tets) and
        per cell (volume-weighted over the cell)."""
        st = self.store
        if st.n_cells == 0:
            return np.zeros(0), np.zeros(0)
        sigma = self.elastic.cauchy_stress(st.x)
        p = -np.trace(sigma, axis1=1, axis2=2) / 3.0
        v = meshmod.tet_volumes(st.x, st.tets)
        node_w = np.zeros(st.n_nodes)
        node_p = np.zeros(st.n_nodes)
        np.add.at(node_w, st.tets.ravel(), np.repeat(v, 4))
        np.add.at(node_p, st.tets.ravel(), np.repeat(p * v, 4))
        cell = st.cell_of_tet()
        cell_p = np.bincount(cell, weights=p * v, minlength=st.n_cells) / np.bincount(cell, weights=v,
                                                                                       minlength=st.n_cells)
        return node_p / np.maximum(node_w, 1e-300), cell_p

    def open_writers(self, writers: bool, csv_name: str, columns) -> tuple:
        """Collective. (the run's CSV series, its ParaView series or None), both None when
        ``writers`` is off or the run has no output folder."""
        if not writers or self.out is None:
            return None, None
        series = CSVSeries(self.comm, self.out / csv_name, columns)
        return series, (self.open_surfaces() if self.scene.output.every > 0 else None)

    def open_series(self, writers: bool, *files) -> tuple[list, SurfaceSeries | None]:
        """Collective. CSV series for each (file name, columns) and the ParaView series
        (None when output.every is 0); nothing when ``writers`` is off or the run has no
        output folder."""
        if not writers or self.out is None:
            return [], None
        series = [CSVSeries(self.comm, self.out / name, columns) for name, columns in files]
        return series, (self.open_surfaces() if self.scene.output.every > 0 else None)

    def open_surfaces(self, steps: list | None = None) -> SurfaceSeries:
        """Collective. The ParaView series in OUT/paraview/: with the initial state, or
        continuing the collection's ``steps`` (a restart's)."""
        on_root(self.comm, lambda: (self.out / "paraview").mkdir(exist_ok=True))
        surfaces = SurfaceSeries(self.comm, self.out / "paraview", "cells")
        if steps is None:
            self.write_surfaces(surfaces, 0.0)
        else:
            surfaces.steps = list(steps)
        return surfaces

    def write_surfaces(self, surfaces: SurfaceSeries, t: float) -> None:
        """Collective. Cell surfaces with per-node displacement and pressure, and per-cell
        id, pressure and owner rank (and what ``surface_cell_fields`` adds)."""
        st = self.store
        node_p, cell_p = self.pressures()
        cell_of_tri = np.repeat(np.arange(st.n_cells), np.diff(st.tri_ptr))
        surfaces.write(t, st.x, st.tris, {"displacement_um": st.x - st.X, "pressure_kPa": node_p}, cell_of_tri,
                       {"cell_id": st.ids.astype(np.int64), "pressure_kPa": cell_p,
                        "owner_rank": np.full(st.n_cells, self.comm.rank, dtype=np.int64),
                        **self.surface_cell_fields()})

    def surface_cell_fields(self) -> dict:
        """Per-cell fields (own cells) the ParaView output adds for this kind of run."""
        return {}

    def write_summary(self) -> None:
        """Collective. summary.json in the output folder (rank 0 writes)."""
        if self.out is None:
            return
        s = self.summary()
        path = self.out / "summary.json"
        agreed_write(self.comm, lambda: path.write_text(json.dumps(s, indent=2) + "\n"), path, "summary")

    def destroy(self) -> None:
        self.solver.destroy()


class CompressionRun(QuasiStaticRun):
    """Collective. One cell between two rigid plates (scene kind ``compression``)."""

    def __init__(self, scene: Scene, comm, out_dir: str | Path | None = None, prefix: str = "",
                 log: Log | None = None):
        self.scene = scene
        self.comm = comm
        self.out = Path(out_dir) if out_dir is not None else None
        self.log = log or Log(comm, quiet=True)
        sc = scene
        self.R = sc.radius
        axes = sc.semi_axes()
        self.half_height = axes[2]
        self.mesh = sc.cell_mesh(axes)
        part = contiguous_partition([3 * self.mesh.n_nodes], comm.size)
        mine = [c for c in range(1) if part[c] == comm.rank]
        self.store = CellStore.from_meshes(mine, [self.mesh for _ in mine], sc.material.lam, sc.material.mu)
        st = self.store
        self.layout = Layout(comm, st.n_nodes)
        E, _ = young_poisson(sc.material.lam, sc.material.mu)
        self.h = meshmod.mean_surface_edge(self.mesh.nodes, self.mesh.tris)
        self.kappa = sc.plates.stiffness(E, self.h)
        self.elastic = NeoHookeanGrowth(st.X, st.tets, st.per_tet(st.lam), st.per_tet(st.mu))
        terms = [self.elastic]
        if sc.drag.eta > 0:
            terms.append(Drag(st.reference_nodal_volumes(), sc.drag.eta))
        surf = st.node_sets["surface"]
        areas = st.reference_nodal_areas()[surf]
        self.plates = Plates(surf, areas, [(0, 0, -1), (0, 0, 1)], self._plate_points(0.0), self.kappa)
        terms.append(self.plates)
        self.problem = Problem(st.n_nodes, terms, self._scene_constraints(st.X))
        self.solver = NonlinearSolver(self.problem, self.layout, prefix=prefix)
        self.records: list[StepRecord] = []
        self.quality = meshmod.quality(self.mesh.nodes, self.mesh.tets)

    def reset(self, lam: float | None = None, mu: float | None = None) -> None:
        """Back to the undeformed start, optionally with new material constants."""
        self.store.x[:] = self.store.X
        self.records = []
        self._last = None
        if lam is not None:
            self.store.lam[:] = lam
            self.elastic.lam[:] = lam
        if mu is not None:
            self.store.mu[:] = mu
            self.elastic.mu[:] = mu
        if self.scene.plates.penalty == 0 and (lam is not None or mu is not None):
            E, _ = young_poisson(float(self.store.lam[0]) if self.store.n_cells else self.scene.material.lam,
                                 float(self.store.mu[0]) if self.store.n_cells else self.scene.material.mu)
            E = self.comm.allreduce(E if self.store.n_cells else 0.0, op=MPI.MAX) if self.comm.size > 1 else E
            self.kappa = self.scene.plates.stiffness(E, self.h)
            self.plates.kappa = self.kappa

    # -- loading protocol ---------------------------------------------------------------
    def strain_at(self, t: float) -> float:
        L = self.scene.loading
        return L.max_strain * min(t / L.duration, 1.0)

    def _plate_points(self, t: float):
        z = self.half_height * (1.0 - self.strain_at(t))
        return [(0.0, 0.0, z), (0.0, 0.0, -z)]

    def _set_state(self, t: float, dt: float, x_prev: np.ndarray) -> None:
        self.plates.set_points(self._plate_points(t))
        self._apply_growth(t)
        self.problem.update(TermContext(time=t, dt=dt, x_prev=x_prev))

    # -- the loading protocol's parts --------------------------------------------------------
    def open_outputs(self, writers: bool):
        return self.open_series(writers, ("compression.csv", COMPRESSION_COLUMNS), ("steps.csv", STEP_COLUMNS))

    def header(self) -> str:
        return (f"{self.scene.scene.name}: {self.quality}; κ = {self.kappa:.4g} kPa/µm, "
                f"{self.comm.size} rank(s), {self.scene.loading.steps} steps")

    def where(self, t: float) -> str:
        return f"relative diameter change {self.strain_at(t):.4f}"

    def before_step(self) -> int:
        return self.solver.n_shifted

    def record(self, k, t, its, lits, cuts, before, wall) -> StepRecord:
        return self._record(k, t, its, lits, cuts, self.solver.n_shifted - before, wall)

    def write_rows(self, rec: StepRecord) -> None:
        self.series[0].append((rec.strain, rec.force, rec.newton_its))
        self.series[1].append((rec.step, rec.time, rec.strain, rec.force, rec.force_bottom, rec.penetration, rec.g,
                               rec.volume, rec.min_J, rec.newton_its, rec.linear_its, rec.cuts, rec.shifted,
                               rec.wall))

    def step_line(self, rec: StepRecord) -> str:
        n = self.scene.loading.steps
        eta = rec.wall / rec.step * (n - rec.step)
        return (f"step {rec.step:4d}/{n}  ε = {rec.strain:.3f}  F = {rec.force:10.4f} nN  "
                f"its = {rec.newton_its:2d}  cuts = {rec.cuts}  min J = {rec.min_J:.3f}  "
                f"wall {rec.wall:7.1f} s  ETA {eta:6.1f} s")

    def _record(self, k, t, its, lits, cuts, shifted, wall) -> StepRecord:
        x = self.store.x
        have = self.store.n_cells > 0
        f = self.plates.forces(x) if have else np.zeros(2)
        pen = float(self.plates.penetration(x).max()) if have and len(self.plates.nodes) else 0.0
        vol = meshmod.mesh_volume(x, self.store.tets) if have else 0.0
        mj = min_jacobian(x, self.elastic.tets, self.elastic.G, self.elastic.g) if have else math.inf
        mpi = self.comm
        f = np.array(mpi.allreduce(f))
        pen = mpi.allreduce(pen, op=MPI.MAX)
        vol = mpi.allreduce(vol)
        mj = mpi.allreduce(mj, op=MPI.MIN)
        g = float(self.store.g[0]) if have else 0.0
        g = mpi.allreduce(g, op=MPI.MAX)
        return StepRecord(k, t, self.strain_at(t), float(f[0]), float(f[1]), pen, g, vol, mj, its, lits, cuts,
                          shifted, wall)

    def summary(self) -> dict:
        return {
            "scene": self.scene.scene.name,
            "ranks": self.comm.size,
            "mesh": {"surface_level": self.scene.mesh.surface_level, "layers": self.scene.mesh.layers,
                     "nodes": self.quality.n_nodes, "tets": self.quality.n_tets,
                     "min_dihedral_deg": self.quality.min_dihedral_deg,
                     "max_dihedral_deg": self.quality.max_dihedral_deg,
                     "volume_ratio": self.quality.volume_ratio},
            "penalty_kPa_per_um": self.kappa,
            "surface_edge_um": self.h,
            "steps": len(self.records),
            "newton_its": int(sum(r.newton_its for r in self.records)),
            "step_cuts": int(sum(r.cuts for r in self.records)),
            "max_penetration_um": max((r.penetration for r in self.records), default=0.0),
            "wall_s": self.records[-1].wall if self.records else 0.0,
        }



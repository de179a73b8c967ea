"""The growing cluster (scene kind ``cluster``): cells that grow, divide and die by the
life-cycle rules (:mod:`hpccell.lifecycle`), in contact and adhesion, distributed over
the ranks, with adaptive time steps.

Decisions are taken on a fixed clock (every ``lifecycle.interval`` hours; steps end on
its ticks), keyed by the tick. A step: every cell's age advances by Δt if it is growing (g follows the growth law of
its own age), the mechanics is solved; a step the solver cannot take is halved (a
rejected step changes nothing: state, ages, decisions and outputs come after acceptance)
and at ``time.dt_min`` the run stops cleanly with a message naming the step, the cells
under the highest pressure and the reason. After an accepted step every cell's decision
is taken at each tick (counter-based random numbers: independent of ranks and of the
step sizes), the divisions and deaths
are made known to every rank (ids only), daughters get ids in order of their mothers'
ids, and the cells are rebuilt. Δt grows by ``time.grow`` after an easy step.

Outputs: ``series.csv``, ``lineage.csv``, ``growth.png``, ParaView surfaces with
per-cell id, age, pressure, phase and owner rank, ``summary.json``.
"""
from __future__ import annotations

import csv
import time
from pathlib import Path

import numpy as np

from hpccell import lifecycle as lc
from hpccell import mesh as meshmod
from hpccell.cluster import ClusterRun, _store_from_packs, initial_parts
from hpccell.parallel import Log, on_root
from hpccell.physics.base import TermContext
from hpccell.physics.growth import growth_factor
from hpccell.scene import Scene
from hpccell.simulation import StepFailure

SERIES_COLUMNS = ("time", "n_cells", "n_divisions", "n_deaths", "n_quiescent", "radius_um", "mean_pressure_kPa",
                  "max_pressure_kPa", "newton_its", "wall_s")


class GrowingClusterRun(ClusterRun):
    def __init__(self, scene: Scene, comm, out_dir: str | Path | None = None, prefix: str = "",
                 log: Log | None = None):
        sc = scene
        self.rates = lc.Rates.from_scene(sc.lifecycle)
        n0 = sc.cluster.initial_cells
        R = sc.radius
        centres = np.column_stack([np.arange(n0) * 2.0 * R, np.zeros(n0), np.zeros(n0)])
        template = meshmod.ellipsoid_mesh(sc.semi_axes(), sc.mesh.surface_level, sc.mesh.layers)
        reach = (sc.adhesion.delta0 if sc.adhesion.kappa > 0 else 0.0) + sc.contact.skin
        parts = initial_parts(comm, centres, np.full(n0, R), np.full(n0, 3 * template.n_nodes), reach) \
            if comm.size > 1 else np.zeros(n0, np.int64)
        cells = [(i, meshmod.Mesh(template.nodes + centres[i], template.tets, template.tris, template.node_sets))
                 for i in np.flatnonzero(parts == comm.rank)]
        super().__init__(scene, comm, cells, out_dir=out_dir, prefix=prefix, log=log)
        # the fraction of an ellipsoid's volume its mesh holds: daughters are sized by it,
        # so that a division conserves the mesh volume
        self.fill = meshmod.mesh_volume(template.nodes, template.tets) / (4.0 / 3.0 * np.pi * np.prod(sc.semi_axes()))
        # initial cells start at staggered ages (a deterministic spread over a cycle) so
        # that the first divisions are not synchronous
        self.store.age[:] = [self._initial_age(int(i)) for i in self.store.ids]
        self.next_id = n0
        self.lineage = {i: [i, -1, 0.0, ""] for i in range(n0)}  # id -> [id, parent, birth, death]
        self.n_divisions = self.n_deaths = 0
        self.events: list[tuple] = []  # (step, time, kind, cell id, daughters)
        self.series_rows: list[tuple] = []

    def _extra_terms(self, store) -> list:
        """The confining shell (``confinement.shell_radius`` > 0) on every own surface node."""
        sc = self.scene
        if sc.confinement.shell_radius <= 0:
            self.shell = None
            return []
        from hpccell.physics.shell import Shell
        surf = store.node_sets["surface"]
        n0 = sc.cluster.initial_cells
        self.shell = Shell(surf, store.reference_nodal_areas()[surf], ((n0 - 1) * sc.radius, 0.0, 0.0),
                           sc.confinement.shell_radius, self.kappa_p)
        return [self.shell]

    def shell_pressure(self) -> float:
        """Collective. Pressure of the cells on the confining shell (kPa; 0 without one)."""
        f = self.shell.force(self.store.x) if getattr(self, "shell", None) is not None else 0.0
        f = self.comm.allreduce(f)
        R = self.scene.confinement.shell_radius
        return f / (4.0 * np.pi * R * R) if R > 0 else 0.0

    def _initial_age(self, cell_id: int) -> float:
        return float(lc.uniform(self.rates.seed, [cell_id], 0, "initial_age")[0]) * self.rates.min_age

    # -- growth by each cell's own age ------------------------------------------------
    def _ages_at(self, dt: float) -> np.ndarray:
        st = self.store
        return st.age + np.where(st.phase == lc.GROWING, dt, 0.0)

    def _set_state(self, t: float, dt: float, x_prev: np.ndarray) -> None:
        sc, st = self.scene, self.store
        g = growth_factor(sc.growth.law, self._ages_at(dt), sc.growth.final, sc.growth.duration)
        self._g_trial = g
        self.elastic.set_growth(st.per_tet(g))
        self.problem.set_constraints(self._constraints(t))
        self.problem.update(TermContext(time=t, dt=dt, x_prev=x_prev))

    def _apply_growth(self, t: float) -> None:  # ages are per cell here, see _set_state
        pass

    # -- one accepted step's life-cycle events ----------------------------------------------
    def _events(self, k: int, t: float, dt: float, cell_p: np.ndarray) -> int:
        """Collective. The decisions of tick k (over the interval dt ending at t), made
        known to every rank; the cells rebuilt. Returns the number of events. Ages are
        rounded to 1e-9 h first: sums of different step sequences must not flip a ≥ a_min."""
        st = self.store
        d = lc.decide(self.rates, st.ids, np.round(st.age, 9), cell_p, st.phase, k, dt)
        st.phase[:] = d.phase
        divide = st.ids[d.divide].tolist()
        die = st.ids[d.die].tolist()
        everything = self.comm.allgather((divide, die))
        all_div = sorted(i for a, _ in everything for i in a)
        all_die = sorted(i for _, b in everything for i in b)
        if not all_div and not all_die:
            return 0
        daughters, self.next_id = lc.assign_ids(self.next_id, all_div)
        for m in all_div:
            for c in daughters[m]:
                self.lineage[c] = [c, m, t, ""]
            self.events.append((k, t, "division", m, daughters[m]))
        for i in all_die:
            self.lineage[i][3] = t
            self.events.append((k, t, "death", i, ()))
        self.n_divisions += len(all_div)
        self.n_deaths += len(all_die)
        packs = []
        sc = self.scene
        for c in range(st.n_cells):
            cid = int(st.ids[c])
            if cid in all_die:
                continue
            if cid in daughters:
                n0, n1 = st.node_ptr[c], st.node_ptr[c + 1]
                tets = st.tets[st.tet_ptr[c]:st.tet_ptr[c + 1]] - n0
                xm = st.x[n0:n1]
                halves, _ = lc.daughter_ellipsoids(xm, tets, self.fill)
                for did, (axes, centre, rot) in zip(daughters[cid], halves):
                    m = meshmod.ellipsoid_mesh(axes, sc.mesh.surface_level, sc.mesh.layers, centre=centre,
                                               rotation=rot)
                    packs.append({"id": did, "X": m.nodes, "x": m.nodes.copy(), "x_last": None, "tets": m.tets,
                                  "tris": m.tris, "sets": m.node_sets, "age": 0.0, "g": 1.0,
                                  "phase": lc.GROWING, "lam": float(st.lam[c]), "mu": float(st.mu[c])})
                continue
            packs.append(self._pack(c, None))
        packs.sort(key=lambda p: p["id"])
        self._last = None  # the predictor's history does not survive a change of cells
        self._build(_store_from_packs(packs, sc))
        self.n_cells_total = int(self.comm.allreduce(self.store.n_cells))
        return len(all_div) + len(all_die)

    # -- measurements ---------------------------------------------------------------------
    def cluster_stats(self, cell_p: np.ndarray):
        """Collective. (mean, max pressure, cluster radius, quiescent count, all cell
        pressures and centre distances on rank 0)."""
        st = self.store
        cen = np.array([st.x[st.node_ptr[c]:st.node_ptr[c + 1]].mean(axis=0) for c in range(st.n_cells)]) \
            if st.n_cells else np.empty((0, 3))
        rad = np.array([np.linalg.norm(st.x[st.node_ptr[c]:st.node_ptr[c + 1]] - cen[c], axis=1).max()
                        for c in range(st.n_cells)]) if st.n_cells else np.empty(0)
        parts = self.comm.gather((cen, rad, cell_p, int((st.phase == lc.QUIESCENT).sum())), root=0)
        out = None
        if self.comm.rank == 0:
            C = np.concatenate([p[0] for p in parts])
            r = np.concatenate([p[1] for p in parts])
            P = np.concatenate([p[2] for p in parts])
            mid = C.mean(axis=0)
            dist = np.linalg.norm(C - mid, axis=1)
            out = (float(P.mean()), float(P.max()), float((dist + r).max()), sum(p[3] for p in parts), P, dist)
        return self.comm.bcast(out, root=0)

    def write_surfaces(self, surfaces, t: float) -> None:
        """Collective. Cell surfaces with per-node displacement and pressure and per-cell
        id, age, pressure, phase and owner rank."""
        st = self.store
        node_p, cell_p = self.pressures()
        cell_of_tri = np.repeat(np.arange(st.n_cells), np.diff(st.tri_ptr))
        surfaces.write(t, st.x, st.tris, {"displacement_um": st.x - st.X, "pressure_kPa": node_p}, cell_of_tri,
                       {"cell_id": st.ids.astype(np.int64), "age_h": st.age.copy(), "pressure_kPa": cell_p,
                        "phase": st.phase.astype(np.int64),
                        "owner_rank": np.full(st.n_cells, self.comm.rank, dtype=np.int64)})

    # -- the run ------------------------------------------------------------------------
    def run(self, writers: bool = True, stop_cells: int | None = None) -> list[tuple]:
        """Collective. From t = 0 to ``time.end`` (or until ``stop_cells`` cells); raises
        StepFailure at Δt_min."""
        sc = self.scene
        T = sc.time
        series, surfaces = self.open_writers(writers, "series.csv", SERIES_COLUMNS)
        self.log(f"{sc.scene.name}: {self.n_cells_total} cell(s) of {self.quality}; division hazard above "
                 f"a_min = {self.rates.min_age:g} h ({self.rates.cycle}), implied doubling time "
                 f"{np.log(2) / self.rates.growth_rate():.1f} h; {self.comm.size} rank(s); to t = {T.end:g} h")
        wall0 = time.perf_counter()
        t, dt, k = 0.0, T.dt, 0
        interval = sc.lifecycle.interval
        m = 0  # decisions taken so far; the next one is at (m + 1) * interval
        try:
            while t < T.end - 1e-12:
                t_decide = (m + 1) * interval
                # the step to take: the adaptive Δt, cut short at the next tick or the end
                # (a cut-short step does not shrink the adaptive Δt that follows)
                dt = min(dt, T.dt_max)
                step = min(dt, t_decide - t, T.end - t)
                res, x_new = self.try_step(t, t + step)
                its = res.newton_its
                if x_new is None:
                    if step * 0.5 < T.dt_min:
                        _, cell_p = self.pressures()
                        ids = self.comm.allgather(list(zip(cell_p.tolist(), self.store.ids.tolist())))
                        worst = sorted((p for q in ids for p in q), reverse=True)[:3]
                        raise StepFailure(
                            f"step {k + 1} (t = {t:.6g} h): the solver failed ({res.reason}"
                            f"{', a tet inverted (J <= 0)' if res.domain_error else ''}) at Δt = {step:.3g} h "
                            f"< 2 time.dt_min; highest pressures: "
                            + ", ".join(f"cell {i} {p:.3g} kPa" for p, i in worst))
                    dt = step * 0.5
                    continue
                k += 1
                self._last = (self.store.x.copy(), step)
                self.store.x[:] = x_new
                self.store.age[:] = self._ages_at(step)
                self.store.g[:] = self._g_trial
                t += step
                _, cell_p = self.pressures()
                mean_p, max_p, radius, n_q, _, _ = self.cluster_stats(cell_p)
                if abs(t - t_decide) <= 1e-9 * max(1.0, t_decide):
                    # decisions on a fixed clock, keyed by its tick: the event history does
                    # not depend on the step sizes the solver needed (nor on the ranks)
                    t = t_decide
                    m += 1
                    self._events(m, t, interval, cell_p)
                wall = time.perf_counter() - wall0
                row = (t, self.n_cells_total, self.n_divisions, self.n_deaths, n_q, radius, mean_p, max_p, its, wall)
                self.series_rows.append(row)
                if series is not None:
                    series.append(row)
                if surfaces is not None and k % sc.output.every == 0:
                    self.write_surfaces(surfaces, t)
                eta = wall / t * (T.end - t)
                shell = f"  shell {self.shell_pressure():6.3f} kPa" if sc.confinement.shell_radius > 0 else ""
                self.log(f"step {k:5d}  cells {self.n_cells_total:5d}  t = {t:7.2f} h  Δt = {step:.3g} h  "
                         f"its {its:3d}  p max {max_p:6.2f} kPa{shell}  quiescent {n_q:4d}  wall {wall:7.1f} s  "
                         f"ETA {eta:6.0f} s")
                if its <= T.easy_its:
                    dt *= T.grow
                self.maybe_rebalance(k)
                if stop_cells is not None and self.n_cells_total >= stop_cells:
                    break
        finally:
            if series is not None:
                series.close()
            if writers and self.out is not None:
                self.write_lineage()
        return self.events

    def write_lineage(self) -> None:
        def write():
            with (self.out / "lineage.csv").open("w", newline="") as f:
                w = csv.writer(f)
                w.writerow(("id", "parent", "birth_time", "death_time"))
                for i in sorted(self.lineage):
                    w.writerow(self.lineage[i])
        on_root(self.comm, write)

    def summary(self) -> dict:
        rows = self.series_rows
        return {"scene": self.scene.scene.name, "ranks": self.comm.size, "cells": self.n_cells_total,
                "divisions": self.n_divisions, "deaths": self.n_deaths, "steps": len(rows),
                "newton_its": int(sum(r[8] for r in rows)), "time_h": rows[-1][0] if rows else 0.0,
                "implied_doubling_time_h": float(np.log(2) / self.rates.growth_rate()),
                "wall_s": rows[-1][-1] if rows else 0.0, "migrations": self.migrations,
                "shell_pressure_kPa": self.shell_pressure()}

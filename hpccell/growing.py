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

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from hpccell import lifecycle as lc
from hpccell import mesh as meshmod
from hpccell.cells import CellStore, pack_history
from hpccell.cluster import ClusterRun, place_cells
from hpccell.confinement import MAX_SHELL_CORRECTIONS, ServoShell, shell_pressure
from hpccell.parallel import Log
from hpccell.physics.base import TermContext
from hpccell.physics.growth import growth_factor
from hpccell.growth_outputs import GrowthOutputs
from hpccell.population import Population, cluster_stats, daughter_packs
from hpccell.runstate import Resume
from hpccell.scene import Scene
from hpccell.simulation import StepFailure
from hpccell.stepper import (AdaptiveControl, CheckpointAndStop, Clock, Rebalance, StepLine, StepReport,
                             StopRequests, SurfacesEvery)


class GrowingClusterRun(ClusterRun):
    def __init__(self, scene: Scene, comm, out_dir: str | Path | None = None, prefix: str = "",
                 log: Log | None = None, resume: Resume | None = None):
        """Collective. A fresh run of the scene from its initial cells; ``resume`` (see
        :meth:`from_checkpoint`): continue a checkpoint's cells and state instead."""
        sc = scene
        self.rates = lc.Rates.from_scene(sc.lifecycle)
        template = sc.cell_mesh()
        self._resume = resume
        state = resume.state if resume is not None else None
        # the external pressure's servo-controlled shell (confinement.pressure), with its
        # own checkpointed state; None without one
        self.servo = ServoShell(sc.confinement, comm, sc.contact.max_step, state.shell if state else None) \
            if sc.confinement.pressure > 0 else None
        extra = MAX_SHELL_CORRECTIONS if self.servo is not None else 0
        if resume is None:
            n0, R = sc.cluster.initial_cells, sc.radius
            centres = np.column_stack([np.arange(n0) * 2.0 * R, np.zeros(n0), np.zeros(n0)])
            super().__init__(scene, comm, place_cells(comm, template, centres, sc.interaction_reach),
                             out_dir=out_dir, prefix=prefix, log=log, template=template, extra_resolves=extra)
        else:
            xl, fresh = pack_history(resume.packs, state.dt_last is not None)
            super().__init__(scene, comm, None, out_dir=out_dir, prefix=prefix, log=log, template=template,
                             store=CellStore.from_packs(resume.packs),
                             history=(xl, state.dt_last) if state.dt_last is not None else None,
                             extra_resolves=extra)
            self._fresh = fresh
        # the fraction of an ellipsoid's volume its mesh holds: daughters are sized by it,
        # so that a division conserves the mesh volume
        self.fill = meshmod.mesh_volume(template.nodes, template.tets) / (4.0 / 3.0 * np.pi * np.prod(sc.semi_axes()))
        self.step_stats: list[tuple] = []  # per attempted step, this sitting (not checkpointed)
        self.stops = StopRequests()  # signals and stop requests
        self.outputs = GrowthOutputs(self)  # series, ParaView, lineage, confinement rows, checkpoints, summary
        if state is None:
            # initial cells start at staggered ages (a deterministic spread over a cycle)
            # so that the first divisions are not synchronous
            self.store.age[:] = [self._initial_age(int(i)) for i in self.store.ids]
            self.pop = Population.founders(sc.cluster.initial_cells)  # ids, lineage, counts, events
            self.series_rows: list[tuple] = []
        else:
            self.pop = Population.from_state(state)
            self.series_rows = state.series_rows
            self.migrations = state.migrations

    @classmethod
    def from_checkpoint(cls, scene: Scene, comm, path: str | Path, out_dir: str | Path | None = None,
                        prefix: str = "", log: Log | None = None) -> GrowingClusterRun:
        """Collective. The run continuing the checkpoint at ``path``: its cells on the
        ranks that owned them when the rank count is the same (bit for bit), else
        repartitioned by METIS; its clock, population and outputs' state."""
        return cls(scene, comm, out_dir=out_dir, prefix=prefix, log=log,
                   resume=Resume.read(path, comm, scene.interaction_reach))

    def _extra_terms(self, store) -> list:
        """The confining shell on every own surface node: rigid (``confinement.shell_radius``
        > 0: the contact penalty) or the external pressure's soft, servo-controlled one
        (``confinement.pressure`` > 0: the servo shell's, :class:`hpccell.confinement.ServoShell`)."""
        sc, c = self.scene, self.scene.confinement
        if c.shell_radius <= 0 and c.pressure <= 0:
            self.shell = None
            return []
        from hpccell.physics.shell import Shell
        surf = store.node_sets["surface"]
        areas = store.reference_nodal_areas()[surf]
        if c.pressure > 0:
            self.shell = self.servo.attach(surf, areas)
        else:
            n0 = sc.cluster.initial_cells
            self.shell = Shell(surf, areas, ((n0 - 1) * sc.radius, 0.0, 0.0), c.shell_radius, self.kappa_p)
        return [self.shell]

    def shell_pressure(self, x: np.ndarray | None = None) -> float:
        """Collective. The shell's mean radial stress on the cells at x (default the
        current positions; kPa, 0 without a shell): :func:`hpccell.confinement.shell_pressure`."""
        return shell_pressure(self.comm, getattr(self, "shell", None), self.store.x if x is None else x)

    def _grown_volume(self, g: np.ndarray) -> float:
        """Collective. Σ g³ V_ref over the cells: the stress-free volume at growth g."""
        return float(self.comm.allreduce(float((g ** 3 * self._ref_volumes).sum())))

    def try_step(self, t0: float, t1: float):
        """Collective. As :meth:`QuasiStaticRun.try_step`; a rejected step also puts the
        servo shell back where it was."""
        saved = self.servo.save() if self.servo is not None else None
        res, x_new = super().try_step(t0, t1)
        if x_new is None and self.servo is not None:
            self.servo.restore(saved)
        return res, x_new

    def _after_solve(self, x_new: np.ndarray) -> bool:
        if not super()._after_solve(x_new):
            return False
        if self.servo is not None:
            return self.servo.correct(x_new, self.store.node_sets["surface"])
        return True

    def _build(self, store, x_last=None) -> None:
        super()._build(store, x_last)
        st = self.store
        cell = st.cell_of_tet()
        self._ref_volumes = np.bincount(cell, weights=meshmod.tet_volumes(st.X, st.tets), minlength=st.n_cells)

    def _initial_age(self, cell_id: int) -> float:
        return float(lc.uniform(self.rates.seed, [cell_id], 0, "initial_age")[0]) * self.rates.min_age

    # -- growth by each cell's own age ------------------------------------------------
    def _ages_at(self, dt: float) -> np.ndarray:
        """Ages after a step of dt: growing cells age; an apoptotic body's age is the time
        since it died; quiescent cells' clocks stand still."""
        st = self.store
        return st.age + np.where((st.phase == lc.GROWING) | (st.phase == lc.DEAD), dt, 0.0)

    def _set_state(self, t: float, dt: float, x_prev: np.ndarray) -> None:
        sc, st = self.scene, self.store
        g = growth_factor(sc.growth.law, self._ages_at(dt), sc.growth.final, sc.growth.duration)
        dying = st.phase == lc.DEAD
        if dying.any():  # apoptotic bodies shrink geometrically: v^(1/3) over the duration
            L = sc.lifecycle
            g = np.where(dying, st.g * L.apoptosis_volume ** (dt / (3.0 * L.apoptosis_duration)), g)
        self._g_trial = g
        self.elastic.set_growth(st.per_tet(g))
        if self.servo is not None:
            def grown_ratio():
                return self._grown_volume(g) / self._grown_volume(st.g)
            self.servo.predict(t, st.x, st.node_sets["surface"], grown_ratio)
        self.problem.set_constraints(self._constraints(t))
        self.problem.update(TermContext(time=t, dt=dt, x_prev=x_prev))

    def _apply_growth(self, t: float) -> None:  # ages are per cell here, see _set_state
        pass

    def _trial_growth(self) -> np.ndarray:
        return self._g_trial

    # -- one accepted step's life-cycle events ----------------------------------------------
    def _events(self, k: int, t: float, dt: float, cell_p: np.ndarray) -> int:
        """Collective. The decisions of tick k (over the interval dt ending at t), made
        known to every rank; the cells rebuilt. Returns the number of events. Ages are
        rounded to 1e-9 h first: sums of different step sequences must not flip a ≥ a_min."""
        st = self.store
        L = self.scene.lifecycle
        d = lc.decide(self.rates, st.ids, np.round(st.age, 9), cell_p, st.phase, k, dt)
        # apoptotic bodies whose shrinking is over (decided on the rounded age, as above)
        ended = (st.phase == lc.DEAD) & (np.round(st.age, 9) >= L.apoptosis_duration - 1e-9)
        st.phase[:] = d.phase
        divide = st.ids[d.divide].tolist()
        die = st.ids[d.die].tolist()
        if L.apoptosis_duration > 0:  # the dying cells stay, as shrinking apoptotic bodies
            st.phase[d.die] = lc.DEAD
            st.age[d.die] = 0.0
            removed = st.ids[ended].tolist()
        else:
            removed = die
        everything = self.comm.allgather((divide, die, removed))
        all_div = sorted(i for a, _, _ in everything for i in a)
        all_die = sorted(i for _, b, _ in everything for i in b)
        all_gone = set(i for _, _, c in everything for i in c)
        if not all_div and not all_die and not all_gone:
            return 0
        daughters = self.pop.record(k, t, all_div, all_die, all_gone, L.apoptosis_duration > 0)
        if not all_div and not all_gone:  # deaths into apoptosis only: the cells stay
            return len(all_die)
        packs = []
        sc = self.scene
        x_last = self._last[0] if self._last is not None else None
        for c in range(st.n_cells):
            cid = int(st.ids[c])
            if cid in all_gone:
                continue
            if cid in daughters:
                packs += daughter_packs(sc, st, c, daughters[cid], self.fill, (self.rates.seed, cid, k),
                                        L.axis_tolerance)
                continue
            packs.append(st.pack(c, x_last))
        packs.sort(key=lambda p: p["id"])
        # the predictor's history survives for the cells that stay; a daughter starts at
        # rest (its positions as the last ones) and its first guess is grown instead
        # (_grow_guess; docs/incidents.md#predictor-history)
        xl, fresh = pack_history(packs, self._last is not None)
        self._build(CellStore.from_packs(packs), xl)
        self._fresh = fresh
        self.n_cells_total = int(self.comm.allreduce(self.store.n_cells))
        return len(all_div) + len(all_die)

    # -- measurements ---------------------------------------------------------------------
    def surface_cell_fields(self) -> dict:
        """The ParaView output's per-cell age and phase (index into cells.PHASES)."""
        return {"age_h": self.store.age.copy(), "phase": self.store.phase.astype(np.int64)}

    def _doubling_time(self) -> float | None:
        """The doubling time (h) the hazards imply, None when the cells never divide."""
        r = self.rates.growth_rate()
        return float(np.log(2) / r) if r > 0 else None

    # -- the run ------------------------------------------------------------------------
    # the step loop: QuasiStaticRun.run(writers, stop_cells=None) with the parts below.
    # From t = 0 (or the checkpoint it was built from) to time.end (or until stop_cells
    # cells). Checkpoints ([checkpoint]) go to OUT/checkpoints/: every N steps, every T
    # minutes, at the end, before a StepFailure at Δt_min is raised, and on SIGTERM /
    # SIGINT / SIGUSR1, after which the run returns with self.stopped_by set to the
    # signal's name. It returns the events.
    def result(self) -> list[tuple]:
        return self.pop.events

    def start(self, writers: bool = True, stop_cells: int | None = None) -> None:
        """Collective. Open the outputs, install the signal handlers, log the run's header
        and set the clock (from the checkpoint the run was built from, if any)."""
        sc = self.scene
        T = sc.time
        resume = self._resume
        state = resume.state if resume is not None else None
        self.writers = writers
        self.stop_cells = stop_cells
        self.series, self.surfaces = self.outputs.open(writers, state)
        doubling = self._doubling_time()
        self._rate = np.log(2.0) / doubling if doubling else 0.0
        self.log(self.outputs.header(doubling, resume))
        self._wall0 = time.perf_counter() - (state.wall_s if state else 0.0)
        self.clock = replace(state.clock) if state else Clock(0.0, T.dt, 0, 0)
        self.control = AdaptiveControl(T)
        self.stopped_by = None
        self.reached_cells = False
        self.stops.install()
        self.triggers = [SurfacesEvery(), StepLine(), Rebalance(), CheckpointAndStop()]

    def wall(self) -> float:
        """Wall seconds of the run so far (a restarted run's include its pieces before)."""
        return time.perf_counter() - self._wall0

    def at_end(self) -> bool:
        return self.clock.t >= self.scene.time.end - 1e-12

    @property
    def done(self) -> bool:
        """The end time, a signal or stop request, or stop_cells reached."""
        return self.at_end() or self.stopped_by is not None or self.reached_cells

    def step(self) -> StepReport:
        """Collective. One accepted step: attempts from the clock's time towards the next
        decision tick (or the end) until one converges, each rejected one halving the step
        and leaving no trace; then the new state, the tick's decisions if the step reached
        it, and the series row. Raises StepFailure (after a checkpoint of the last accepted
        state) when the step would fall below 2 time.dt_min."""
        T = self.scene.time
        clock, control = self.clock, self.control
        interval = self.scene.lifecycle.interval
        attempts = spent = 0
        while True:
            t, k = clock.t, clock.step
            t_decide = (clock.tick + 1) * interval
            step = control.step_length(clock, min(t_decide, T.end))
            n_before = self.n_cells_total
            res, x_new = self.try_step(t, t + step)
            attempts += 1
            its = res.newton_its
            spent += its
            # per attempt: (cells, Δt, accepted, solves, first solve's and all Newton
            # its): where the iterations go (scripts/bench_growth.py's bins)
            self.step_stats.append((n_before, step, x_new is not None, getattr(res, "solves", 1),
                                    getattr(res, "first_solve_its", its), its))
            if x_new is not None:
                break
            if control.exhausted(step):
                raise StepFailure(self.outputs.failure(res, step))
            control.rejected(clock, step)
        k += 1
        self._last = (self.store.x.copy(), step)
        self._fresh = None  # every cell has a history now
        self.store.x[:] = x_new
        self.store.age[:] = self._ages_at(step)
        self.store.g[:] = self._g_trial
        t += step
        _, cell_p = self.pressures()
        mean_p, max_p, radius, n_q, _, _ = cluster_stats(self.comm, self.store, cell_p)
        ticked = abs(t - t_decide) <= 1e-9 * max(1.0, t_decide)
        if ticked:
            # decisions on a fixed clock, keyed by its tick: the event history does not
            # depend on the step sizes the solver needed (nor on the ranks)
            t = t_decide
            clock.tick += 1
            self._events(clock.tick, t, interval, cell_p)
        clock.t, clock.step = t, k
        # the step's Newton iterations, its rejected attempts' included (what it cost)
        row = (t, self.n_cells_total, self.pop.n_divisions, self.pop.n_deaths, n_q, radius, mean_p, max_p, spent,
               self.wall())
        self.series_rows.append(row)
        if self.series is not None:
            self.series.append(row)
        self._max_p = max_p
        self._p_shell = None
        if self.shell is not None:
            self._p_shell = p_shell = self.shell_pressure()
            if self.servo is not None:
                self.servo.record(t, p_shell)
        control.accepted(clock, res.max_solve_its)
        return StepReport(k, t, step, spent, attempts, ticked, row)

    def log_step(self, report: StepReport) -> None:
        self.log(self.outputs.step_line(report))

    def finish(self, best_effort: bool = False) -> None:
        """Collective. Close the outputs (series, lineage, confinement rows) and restore
        the signal handlers. ``best_effort`` (on the way out of an error): a write that
        fails too is logged, not raised."""
        self.stops.restore()
        self.outputs.close(best_effort)

    def request_stop(self, reason: str) -> None:
        """Ask the run to stop after the step under way, with a checkpoint, as a signal
        does (StopRequests.request)."""
        self.stops.request(reason)

    def write_checkpoint(self, clock: Clock, wall: float, surfaces=None) -> Path | None:
        """Collective. A checkpoint of the state after the clock's step (GrowthOutputs.checkpoint)."""
        return self.outputs.checkpoint(clock, wall, surfaces)

    def summary(self) -> dict:
        return self.outputs.summary()

"""The step loop's parts: the clock, the adaptive step control, the report of a step, and
the triggers that act after each accepted step.

Every run kind has ``start()``, ``step()`` (one accepted step, its rejected attempts
included, returning a :class:`StepReport`), ``done`` and ``finish()``, and one ``run()``
(``QuasiStaticRun.run``) calls ``step()`` until ``done``, each step followed by the
triggers. Each trigger is a small object called after every accepted step, in list order: the
ParaView output every N steps, the step line, the rebalance, the checkpoint (by steps, by
minutes, at the end, on a signal) and the stop requests. A test can drive ``step()``
directly and see the same states as ``run()``.

The loading protocols (compression, two cells, lattice: ``QuasiStaticRun.run``) use the
same loop with ``loading.steps`` equal steps, each halved on failure up to
``loading.max_cuts`` times (``QuasiStaticRun.advance``), and the triggers WriteRows,
LoadingSurfaces, StepLine (and Rebalance for the lattice).
"""
from __future__ import annotations

import signal
import time
from dataclasses import dataclass

import numpy as np
from mpi4py import MPI


@dataclass
class Clock:
    """Where a run stands in time: what its checkpoints record of the loop."""
    t: float = 0.0  #: simulated time (h)
    dt: float = 0.5  #: the adaptive step Δt (h), before the split towards the next tick
    step: int = 0  #: accepted steps
    tick: int = 0  #: decision ticks taken (the next one is at (tick + 1) · interval)


@dataclass(frozen=True)
class StepReport:
    """What one accepted step did."""
    step: int  #: its number (1, 2, ...)
    t: float  #: the time at its end (h)
    dt: float  #: its length (h)
    newton_its: int  #: Newton iterations, its rejected attempts' included
    attempts: int  #: solves of the step (1 + the rejected ones)
    ticked: bool  #: a decision tick (divisions, deaths) ended it
    row: object  #: the series row it appended (growing cluster), or the step's record (loading runs)


class AdaptiveControl:
    """The growing cluster's step control, from ``[time]``.

    * The time to the next tick (or the end) is taken in equal steps of at most the
      adaptive Δt (0.25 + 0.25 h rather than 0.375 + 0.125 h: a step's Newton iterations
      hardly depend on its length, so a short remainder costs nearly a whole step); Δt is
      never above ``dt_max``.
    * A rejected attempt halves the step and leaves no trace in the state; below
      2 ``dt_min`` the run stops (the run raises its StepFailure).
    * After an easy step (every solve within ``easy_its`` Newton iterations) Δt grows by
      ``grow``; a step cut short by the split does not shrink the Δt that follows.
    """

    def __init__(self, spec):
        self.spec = spec

    def step_length(self, clock: Clock, t_next: float) -> float:
        """The length of the next attempt from clock.t towards t_next (the tick or the end);
        clips clock.dt to dt_max."""
        clock.dt = min(clock.dt, self.spec.dt_max)
        left = t_next - clock.t
        return left / max(1, int(np.ceil(left / clock.dt * (1.0 - 1e-12))))

    def exhausted(self, step: float) -> bool:
        """Would halving this failed attempt go below dt_min?"""
        return step * 0.5 < self.spec.dt_min

    def rejected(self, clock: Clock, step: float) -> None:
        clock.dt = step * 0.5

    def accepted(self, clock: Clock, max_solve_its: int) -> None:
        if max_solve_its <= self.spec.easy_its:
            clock.dt *= self.spec.grow


class StopRequests:
    """SIGTERM, SIGINT and SIGUSR1 (the handlers only note the signal's name) and stop
    requests from code (:meth:`request`, safe from another thread, e.g. a benchmark's
    wall-clock timer): ``pending`` is the first one's reason or None. The run stops after
    the step under way, with a checkpoint, once the ranks agree on it
    (:class:`CheckpointAndStop`). :meth:`install` while a run runs, :meth:`restore`
    after it."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1)

    def __init__(self):
        self.pending: str | None = None
        self._old: dict = {}

    def request(self, reason: str) -> None:
        self.pending = reason

    def install(self) -> None:
        def handler(signum, frame):
            self.pending = signal.Signals(signum).name
        for sig in self.SIGNALS:
            try:
                self._old[sig] = signal.signal(sig, handler)
            except ValueError:  # not the main thread: no handlers (checkpoints by steps/time only)
                pass

    def restore(self) -> None:
        for sig, h in self._old.items():
            signal.signal(sig, h)
        self._old = {}


# -- triggers ------------------------------------------------------------------------------
class SurfacesEvery:
    """The ParaView surfaces every ``output.every`` steps (when the run writes them)."""

    def __call__(self, run, report: StepReport) -> None:
        if run.surfaces is not None and report.step % run.scene.output.every == 0:
            run.write_surfaces(run.surfaces, report.t)


class WriteRows:
    """The step's record into the run's CSV series (a loading protocol's run)."""

    def __call__(self, run, report: StepReport) -> None:
        if run.series:
            run.write_rows(report.row)


class LoadingSurfaces:
    """The ParaView surfaces every ``output.every`` steps and after the last one."""

    def __call__(self, run, report: StepReport) -> None:
        if run.surfaces is not None and (report.step % run.scene.output.every == 0
                                         or report.step == run.scene.loading.steps):
            run.write_surfaces(run.surfaces, report.t)


class StepLine:
    """The progress line of a step (rank 0)."""

    def __call__(self, run, report: StepReport) -> None:
        run.log_step(report)


class Rebalance:
    """Repartition when the scene asks for it (``[balance]``)."""

    def __call__(self, run, report: StepReport) -> None:
        run.maybe_rebalance(report.step)


class CheckpointAndStop:
    """Checkpoints every ``checkpoint.every`` steps, every ``checkpoint.minutes`` of wall
    time (rank 0's clock), at the end, and on a signal or a stop request (any rank's:
    agreed on by every rank); then the stops: after a signal (``run.stopped_by``) and at
    ``stop_cells`` cells."""

    def __init__(self):
        self.last = time.perf_counter()

    def __call__(self, run, report: StepReport) -> None:
        C = run.scene.checkpoint
        comm = run.comm
        reached = run.stop_cells is not None and run.n_cells_total >= run.stop_cells
        done = run.at_end() or reached
        own = run.stops.pending or ""
        sig = comm.allreduce(own, op=MPI.MAX) if comm.size > 1 else own
        by_time = C.minutes > 0 and comm.bcast(time.perf_counter() - self.last >= 60.0 * C.minutes)
        if (C.every > 0 and report.step % C.every == 0) or by_time or sig or (done and (C.every or C.minutes)):
            path = run.write_checkpoint(run.clock, run.wall(), run.surfaces)
            self.last = time.perf_counter()
            if path is not None:
                run.log(f"checkpoint {path} (step {report.step}, t = {report.t:g} h)")
        if sig:
            run.stopped_by = sig
            run.log(f"{sig}: stopped after step {report.step} (t = {report.t:g} h) with a checkpoint; continue "
                    f"with `hpccell run --restart latest --out {run.out}`")
        elif reached:
            run.reached_cells = True

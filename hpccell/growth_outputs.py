"""The growing cluster's outputs, one writer each: series.csv and the ParaView surfaces
(continued from the checkpoint after a restart), lineage.csv, confinement.csv (the servo
shell's rows), the checkpoints and summary.json."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from hpccell import __version__
from hpccell import checkpoint as ckpt
from hpccell.cells import CellStore
from hpccell.parallel import agreed_write
from hpccell.petsc import event
from hpccell.progress import growth_eta
from hpccell.runstate import GrowthState
from hpccell.simulation import failure_reason
from hpccell.stepper import Clock

SERIES_COLUMNS = ("time", "n_cells", "n_divisions", "n_deaths", "n_quiescent", "radius_um", "mean_pressure_kPa",
                  "max_pressure_kPa", "newton_its", "wall_s")


class GrowthOutputs:
    """The outputs of one growing-cluster run (``run``: a GrowingClusterRun)."""

    def __init__(self, run):
        self.run = run

    def header(self, doubling: float | None, resume) -> str:
        """The run's first line: the cells, the hazards, the ranks, the end, the checkpoint
        it continues (``resume``, or None)."""
        run = self.run
        state = resume.state if resume is not None else None
        return (f"{run.scene.scene.name}: {run.n_cells_total} cell(s) of {run.quality}; division hazard above "
                f"a_min = {run.rates.min_age:g} h ({run.rates.cycle}), "
                + (f"implied doubling time {doubling:.1f} h; " if doubling is not None
                   else "no divisions (division_rate = 0); ")
                + f"{run.comm.size} rank(s); to t = {run.scene.time.end:g} h"
                + (f"; restarted from {resume.path} (t = {state.clock.t:g} h, step {state.clock.step}, written "
                   f"on {resume.n_ranks_written} rank(s))" if resume else ""))

    def step_line(self, report) -> str:
        """The progress line of an accepted step (its StepReport)."""
        run = self.run
        shell = ""
        if run._p_shell is not None:
            shell = f"  shell {run._p_shell:6.3f} kPa"
            if run.servo is not None:
                shell += f" (target {run.servo.target:.3g})"
        n_q, wall = report.row[4], report.row[9]
        eta = growth_eta(run.series_rows, run.scene.time.end, run._rate)
        return (f"step {report.step:5d}  cells {run.n_cells_total:5d}  t = {report.t:7.2f} h  "
                f"Δt = {report.dt:.3g} h  its {report.newton_its:3d}  p max {run._max_p:6.2f} kPa{shell}  "
                f"quiescent {n_q:4d}  wall {wall:7.1f} s  ETA {eta:6.0f} s")

    def failure(self, res, step: float) -> str:
        """Collective. The StepFailure's message for an attempt that cannot be halved
        again, after a checkpoint of the last accepted state: the step, the reason, the
        highest pressures, the cells just born and the checkpoint."""
        run = self.run
        t, k = run.clock.t, run.clock.step
        # the accepted state's pressures (the failed trial set the growth)
        run.elastic.set_growth(run.store.per_tet(run.store.g))
        _, cell_p = run.pressures()
        ids = run.comm.allgather(list(zip(cell_p.tolist(), run.store.ids.tolist())))
        worst = sorted((p for q in ids for p in q), reverse=True)[:3]
        born = sorted(i for i, r in run.pop.lineage.items() if r[1] >= 0 and abs(r[2] - t) < 1e-9)
        msg = (f"step {k + 1} (t = {t:.6g} h): the solver failed ({failure_reason(res)}) "
               f"at Δt = {step:.3g} h < 2 time.dt_min; highest pressures: "
               + ", ".join(f"cell {i} {p:.3g} kPa" for p, i in worst)
               + (f"; cells just born (at t = {t:g} h): {', '.join(map(str, born))}" if born else ""))
        path = self.checkpoint(run.clock, run.wall(), run.surfaces)
        if path is not None:
            msg += f"; the last accepted state is in {path}"
        return msg

    def open(self, writers: bool, state):
        """The series and ParaView writers; after a restart (``state``, the checkpoint's)
        they carry on from the rows and ParaView steps it recorded (later rows of an
        interrupted run go)."""
        run = self.run
        if state is None:
            return run.open_writers(writers, "series.csv", SERIES_COLUMNS)
        if not writers or run.out is None:
            return None, None
        from hpccell.io.series import CSVSeries
        series = CSVSeries(run.comm, run.out / "series.csv", SERIES_COLUMNS)
        series.extend(run.series_rows)
        return series, (run.open_surfaces(state.surfaces) if run.scene.output.every > 0 else None)

    def checkpoint(self, clock: Clock, wall: float, surfaces=None) -> Path | None:
        """Collective. A checkpoint of the state after the clock's step in OUT/checkpoints/
        (None without an output folder). The cells are rebuilt from exactly what is written
        (layout, candidate lists, solver), so a run restarted from it on the same ranks
        continues bit for bit like this one."""
        run = self.run
        if run.out is None:
            return None
        st, sc = run.store, run.scene
        x_last = run._last[0] if run._last is not None else None
        packs = st.pack_all(x_last, run._fresh)
        for p in packs:
            p["parent"], p["birth_time"] = run.pop.lineage[p["id"]][1], run.pop.lineage[p["id"]][2]
        dt_last = run._last[1] if run._last is not None else None
        run._build(CellStore.from_packs(packs), None if x_last is None else x_last.copy())
        owned = run.comm.allgather(run.store.ids.tolist())
        owners = {i: r for r, ids in enumerate(owned) for i in ids}
        k = clock.step
        meta = GrowthState(
            clock=clock, seed=run.rates.seed, next_id=run.pop.next_id, n_divisions=run.pop.n_divisions,
            n_deaths=run.pop.n_deaths, events=run.pop.events, lineage=run.pop.lineage, series_rows=run.series_rows,
            wall_s=wall, dt_last=dt_last, owners=[owners[i] for i in sorted(owners)], migrations=run.migrations,
            surfaces=surfaces.steps if surfaces is not None else [],
            shell=run.servo.state() if run.servo is not None else None, scene=sc.to_toml(),
            code_version=__version__).to_meta()
        ev = event("Checkpoint")
        ev.begin()
        try:
            return ckpt.write(run.out / "checkpoints", run.comm, k, meta, packs, keep=sc.checkpoint.keep)
        finally:
            ev.end()

    def shell_rows(self) -> None:
        """Collective. OUT/confinement.csv: the external pressure's target, what the shell
        held, its radius and the corrections it took, per accepted step."""
        run = self.run
        path = run.out / "confinement.csv"

        def write():
            with path.open("w", newline="") as f:
                w = csv.writer(f)
                w.writerow(("time", "target_kPa", "shell_kPa", "radius_um", "corrections"))
                w.writerows(run.servo.rows)
        agreed_write(run.comm, write, path, "series")

    def lineage(self) -> None:
        """Collective. OUT/lineage.csv: every cell's parent, birth and death."""
        run = self.run
        path = run.out / "lineage.csv"

        def write():
            with path.open("w", newline="") as f:
                w = csv.writer(f)
                w.writerow(("id", "parent", "birth_time", "death_time"))
                for i in sorted(run.pop.lineage):
                    w.writerow(run.pop.lineage[i])
        agreed_write(run.comm, write, path, "series")

    def close(self, best_effort: bool = False) -> None:
        """Collective. Close series.csv; write lineage.csv and confinement.csv. With
        ``best_effort`` (on the way out of an error) a write that fails too is logged, not
        raised."""
        run = self.run
        try:
            if run.series is not None:
                run.series.close()
            if run.writers and run.out is not None:
                self.lineage()
                if run.servo is not None:
                    self.shell_rows()
        except OSError as exc:
            if not best_effort:
                raise
            run.log(f"hpccell: also not written at the stop: {exc}")

    def summary(self) -> dict:
        """summary.json's contents."""
        run = self.run
        rows = run.series_rows
        return {"scene": run.scene.scene.name, "ranks": run.comm.size, "cells": run.n_cells_total,
                "divisions": run.pop.n_divisions, "deaths": run.pop.n_deaths, "steps": len(rows),
                "newton_its": int(sum(r[8] for r in rows)), "time_h": rows[-1][0] if rows else 0.0,
                "implied_doubling_time_h": run._doubling_time(),
                "wall_s": rows[-1][-1] if rows else 0.0, "migrations": run.migrations,
                "skin_resolves": run.skin_resolves,
                "watch_stops": run.watch_stops, "local_solves": run.local_solves, "local_its": run.local_its,
                "shell_pressure_kPa": run.shell_pressure(), "stopped_by": getattr(run, "stopped_by", None),
                "external_pressure_kPa": run.scene.confinement.pressure,
                "shell_pressure_mean_kPa": self._mean_shell_pressure()}

    def _mean_shell_pressure(self) -> float:
        """The mean pressure the servo shell held over the steps with a target (kPa)."""
        run = self.run
        held = [r[2] for r in run.servo.rows if r[1] > 0] if run.servo is not None else []
        return float(np.mean(held)) if held else 0.0

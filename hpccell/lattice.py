"""The lattice scene (kind ``lattice``): ``lattice.n``³ cells on a cubic lattice, spaced
``lattice.spacing`` diameters apart, growing by the scene's growth law, pressing on and
sticking to their neighbours; no constraint holds them (the drag keeps the rigid motions
well posed). The workhorse of the rank-count-independence test and the strong-scaling
benchmark: every rank computes the lattice's centres, METIS assigns the cells, and each
rank meshes only its own.

Outputs: ``lattice.csv`` (one row per step), ParaView surfaces (``output.every``),
``summary.json``.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mpi4py import MPI

from hpccell.cluster import ClusterRun, place_cells
from hpccell.parallel import Log
from hpccell.scene import Scene

LATTICE_COLUMNS = ("step", "time_h", "n_cells", "mean_pressure_kPa", "max_pressure_kPa", "newton_its", "step_cuts",
                   "skin_resolves", "imbalance", "halo_kB_max", "wall_s")


@dataclass
class LatticeRecord:
    step: int
    time: float
    n_cells: int
    mean_pressure: float
    max_pressure: float
    newton_its: int
    cuts: int
    resolves: int  # solves repeated because a node left the neighbour-list skin
    imbalance: float
    halo_kb: float
    wall: float

    def row(self):
        return (self.step, self.time, self.n_cells, self.mean_pressure, self.max_pressure, self.newton_its, self.cuts,
                self.resolves, self.imbalance, self.halo_kb, self.wall)


def lattice_centres(scene: Scene) -> np.ndarray:
    """(n³, 3) cell centres, id = lexicographic (i, j, k) index."""
    n = scene.lattice.n
    d = 2.0 * scene.radius * scene.lattice.spacing
    return np.array(list(itertools.product(range(n), repeat=3)), float) * d


class LatticeRun(ClusterRun):
    def __init__(self, scene: Scene, comm, out_dir: str | Path | None = None, prefix: str = "",
                 log: Log | None = None):
        sc = scene
        template = sc.cell_mesh()
        centres = lattice_centres(sc)
        cells = place_cells(comm, template, centres, sc.interaction_reach)
        super().__init__(scene, comm, cells, out_dir=out_dir, prefix=prefix, log=log)
        self.records: list[LatticeRecord] = []

    # -- the loading protocol's parts (QuasiStaticRun.run) ------------------------------------
    log_every_step = True
    rebalances = True

    def open_outputs(self, writers: bool):
        return self.open_series(writers, ("lattice.csv", LATTICE_COLUMNS))

    def header(self) -> str:
        sc, L = self.scene, self.scene.loading
        return (f"{sc.scene.name}: {self.n_cells_total} cells ({sc.lattice.n}³, spacing {sc.lattice.spacing:g} "
                f"diameters) of {self.quality}; κ_p = {self.kappa_p:.4g} kPa/µm; adhesion "
                f"{'κ_a = %g' % sc.adhesion.kappa if self.with_adhesion else 'off'}; {self.comm.size} rank(s); "
                f"{L.steps} steps over {L.duration:g} h")

    def before_step(self) -> int:
        return self.skin_resolves

    def record(self, k, t, its, lits, cuts, before, wall) -> LatticeRecord:
        _, cell_p = self.pressures()
        vals = self.comm.gather(cell_p, root=0)
        allp = np.concatenate(vals) if self.comm.rank == 0 else None
        stats = self.comm.bcast((float(allp.mean()), float(allp.max())) if self.comm.rank == 0 else None)
        halo = self.comm.allreduce(self.halo_bytes, op=MPI.MAX) / 1e3
        return LatticeRecord(k, t, self.n_cells_total, stats[0], stats[1], its, cuts,
                             self.skin_resolves - before, self.balancer.imbalance(), halo, wall)

    def step_line(self, rec: LatticeRecord) -> str:
        return (f"step {rec.step:4d}/{self.scene.loading.steps}  t = {rec.time:6.2f} h  p mean "
                f"{rec.mean_pressure:7.3f} max {rec.max_pressure:7.3f} kPa  its {rec.newton_its:3d}  cuts {rec.cuts}  "
                f"wall {rec.wall:7.1f} s")

    def summary(self) -> dict:
        return {"scene": self.scene.scene.name, "ranks": self.comm.size, "cells": self.n_cells_total,
                "nodes_per_cell": self.quality.n_nodes, "penalty_kPa_per_um": self.kappa_p,
                "steps": len(self.records), "newton_its": int(sum(r.newton_its for r in self.records)),
                "newton_its_per_step": [r.newton_its for r in self.records],
                "step_cuts": int(sum(r.cuts for r in self.records)), "neighbour_list_builds": self.list_builds,
                "skin_resolves": self.skin_resolves, "migrations": self.migrations,
                "cells_moved": self.cells_moved, "search_s": self.search_time,
                "wall_s": self.records[-1].wall if self.records else 0.0}

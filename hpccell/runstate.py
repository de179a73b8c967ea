"""What a growing cluster's checkpoint stores besides its cells, as one dataclass
(:class:`GrowthState`), and what a restart reads (:class:`Resume`). The checkpoint's
run metadata is ``GrowthState.to_meta()``, and ``GrowthState.from_meta`` reads it back
(the same keys as the files written before this class existed: old checkpoints restart)."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hpccell import checkpoint as ckpt
from hpccell.stepper import Clock


@dataclass
class GrowthState:
    """The growing cluster's state besides its cells."""
    clock: Clock  #: time, adaptive Δt, step and decision tick
    seed: int  #: the life cycle's random stream
    next_id: int  #: the id the next daughter gets
    n_divisions: int
    n_deaths: int
    events: list[tuple]  #: (step, time, kind, cell id, daughters)
    lineage: dict[int, list]  #: id -> [id, parent, birth time, death time]
    series_rows: list[tuple]  #: series.csv's rows so far
    wall_s: float  #: the run's wall seconds so far (all its pieces)
    dt_last: float | None  #: the last accepted step's Δt (the predictor's), None before one
    owners: list[int]  #: the rank of each cell, in id order
    migrations: int
    surfaces: list[tuple[float, str]] = field(default_factory=list)  #: the ParaView collection's steps
    shell: dict | None = None  #: the servo shell's state (hpccell.confinement.ServoShell.state)
    scene: str = ""  #: the effective scene (TOML)
    code_version: str = ""

    def to_meta(self) -> dict:
        """The checkpoint's run metadata."""
        c = self.clock
        return {"time": c.t, "dt": c.dt, "step": c.step, "tick": c.tick, "seed": self.seed, "next_id": self.next_id,
                "n_divisions": self.n_divisions, "n_deaths": self.n_deaths, "events": [list(e) for e in self.events],
                "lineage": [self.lineage[i] for i in sorted(self.lineage)],
                "series_rows": [list(r) for r in self.series_rows], "wall_s": self.wall_s, "dt_last": self.dt_last,
                "owners": list(self.owners), "migrations": self.migrations,
                "surfaces": [list(s) for s in self.surfaces], "shell": self.shell, "scene": self.scene,
                "code_version": self.code_version}

    @classmethod
    def from_meta(cls, m: dict) -> GrowthState:
        return cls(clock=Clock(float(m["time"]), float(m["dt"]), int(m["step"]), int(m["tick"])),
                   seed=int(m.get("seed", 0)), next_id=int(m["next_id"]), n_divisions=int(m["n_divisions"]),
                   n_deaths=int(m["n_deaths"]), events=[tuple(e) for e in m["events"]],
                   lineage={int(r[0]): [int(r[0]), int(r[1]), float(r[2]), r[3]] for r in m["lineage"]},
                   series_rows=[tuple(r) for r in m["series_rows"]], wall_s=float(m["wall_s"]),
                   dt_last=m["dt_last"], owners=[int(o) for o in m.get("owners", [])],
                   migrations=int(m.get("migrations", 0)),
                   surfaces=[(float(a), str(b)) for a, b in m.get("surfaces", [])], shell=m.get("shell"),
                   scene=m.get("scene", ""), code_version=m.get("code_version", ""))


@dataclass
class Resume:
    """A restart: the checkpoint's state, this rank's cells (packs) and where they came from."""
    state: GrowthState
    packs: list[dict]
    path: str
    n_ranks_written: int

    @classmethod
    def read(cls, path, comm, reach: float) -> Resume:
        """Collective. The checkpoint's state and this rank's cells: the ranks that owned
        them when the rank count is the same (bit for bit), else a METIS partition of
        their stored centroids and radii."""
        from hpccell.cluster import initial_parts
        meta = ckpt.read_meta(path, comm)
        ids = np.asarray(meta["cell_id"], np.int64)
        owners = np.asarray(meta.get("owners", []), np.int64)
        if meta["n_ranks_written"] == comm.size and len(owners) == len(ids):
            parts = owners
        elif comm.size > 1:
            parts = initial_parts(comm, np.asarray(meta["centroid"]), np.asarray(meta["radius"]),
                                  3 * np.asarray(meta["n_nodes"], np.int64), reach)
        else:
            parts = np.zeros(len(ids), np.int64)
        packs = ckpt.read_cells(path, comm, ids[parts == comm.rank].tolist())
        return cls(GrowthState.from_meta(meta), packs, str(Path(path)), int(meta["n_ranks_written"]))

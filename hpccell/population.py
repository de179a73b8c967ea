"""The growing cluster as a population: the ids given out, every cell's lineage, the
counts and the event history (divisions, deaths, removals of apoptotic bodies), and the
daughters' cells a division makes. The decisions themselves are hpccell.lifecycle's."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hpccell import lifecycle as lc


@dataclass
class Population:
    """Ids, lineage, counts and events of a growing cluster (the same on every rank)."""
    next_id: int  #: the id the next daughter gets
    lineage: dict[int, list] = field(default_factory=dict)  #: id -> [id, parent, birth time, death time]
    n_divisions: int = 0
    n_deaths: int = 0
    events: list[tuple] = field(default_factory=list)  #: (step, time, kind, cell id, daughters)

    @classmethod
    def founders(cls, n0: int) -> Population:
        """The cells 0..n0-1 at t = 0, without parents."""
        return cls(n0, {i: [i, -1, 0.0, ""] for i in range(n0)})

    @classmethod
    def from_state(cls, state) -> Population:
        """A checkpoint's (hpccell.runstate.GrowthState)."""
        return cls(state.next_id, state.lineage, state.n_divisions, state.n_deaths, state.events)

    def record(self, k: int, t: float, divided: list[int], died: list[int], gone: set[int],
               apoptosis: bool) -> dict[int, tuple]:
        """Tick k's decisions at time t (every rank's, sorted): the daughters' ids (in
        order of their mothers' ids), their lineage, the deaths, the removals of
        apoptotic bodies (``apoptosis``: the dying cells stayed as such), the events.
        Returns mother id -> daughter ids."""
        daughters, self.next_id = lc.assign_ids(self.next_id, divided)
        for m in divided:
            for c in daughters[m]:
                self.lineage[c] = [c, m, t, ""]
            self.events.append((k, t, "division", m, daughters[m]))
        for i in died:
            self.lineage[i][3] = t
            self.events.append((k, t, "death", i, ()))
        if apoptosis:
            for i in sorted(gone):
                self.events.append((k, t, "removal", i, ()))
        self.n_divisions += len(divided)
        self.n_deaths += len(died)
        return daughters

    def lineage_rows(self) -> list[list]:
        """lineage.csv's rows, by id."""
        return [self.lineage[i] for i in sorted(self.lineage)]


def daughter_packs(scene, store, c: int, ids: tuple, fill: float, key: tuple, tol: float) -> list[dict]:
    """The two daughters of own cell c (ids ``ids``) as packs: half-volume ellipsoids of
    the scene's mesh fitted to the mother's current shape (lifecycle.daughter_ellipsoids,
    the mesh fill ``fill``, the division plane drawn from the keyed stream ``key``), at
    rest, age 0, g 1, growing, with the mother's material."""
    n0, n1 = store.node_ptr[c], store.node_ptr[c + 1]
    tets = store.tets[store.tet_ptr[c]:store.tet_ptr[c + 1]] - n0
    halves, _ = lc.daughter_ellipsoids(store.x[n0:n1], tets, fill, key=key, tol=tol)
    packs = []
    for did, (axes, centre, rot) in zip(ids, halves):
        m = scene.cell_mesh(axes, centre=centre, rotation=rot)
        packs.append({"id": did, "X": m.nodes, "x": m.nodes.copy(), "x_last": None, "tets": m.tets, "tris": m.tris,
                      "sets": m.node_sets, "age": 0.0, "g": 1.0, "phase": lc.GROWING,
                      "lam": float(store.lam[c]), "mu": float(store.mu[c])})
    return packs


def cluster_stats(comm, store, cell_p: np.ndarray):
    """Collective. (mean, max pressure, cluster radius, quiescent count, all cell
    pressures and centre distances on rank 0) of the cells of every rank's ``store``
    with their mean pressures ``cell_p``."""
    st = store
    cen = np.array([st.x[st.node_ptr[c]:st.node_ptr[c + 1]].mean(axis=0) for c in range(st.n_cells)]) \
        if st.n_cells else np.empty((0, 3))
    rad = np.array([np.linalg.norm(st.x[st.node_ptr[c]:st.node_ptr[c + 1]] - cen[c], axis=1).max()
                    for c in range(st.n_cells)]) if st.n_cells else np.empty(0)
    parts = comm.gather((cen, rad, cell_p, int((st.phase == lc.QUIESCENT).sum())), root=0)
    out = None
    if comm.rank == 0:
        C = np.concatenate([p[0] for p in parts])
        r = np.concatenate([p[1] for p in parts])
        P = np.concatenate([p[2] for p in parts])
        mid = C.mean(axis=0)
        dist = np.linalg.norm(C - mid, axis=1)
        out = (float(P.mean()), float(P.max()), float((dist + r).max()), sum(p[3] for p in parts), P, dist)
    return comm.bcast(out, root=0)

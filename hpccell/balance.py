"""Dynamic load balance of a cluster run: the ranks' DOF imbalance, a METIS repartition
of the current cell graph (``[balance]``) and the migration of cells with their whole
state to their new ranks."""
from __future__ import annotations

import numpy as np

from decomposition import cell_graph
from hpccell.cells import CellStore, pack_history
from hpccell.halo import exchange_spheres
from hpccell.neighbours import BoundingSpheres, bounding_spheres
from hpccell.petsc import event


class Balancer:
    """The load balance of one cluster run (``run``: a ClusterRun, whose cells it moves
    and rebuilds)."""

    def __init__(self, run):
        self.run = run

    def weights(self) -> np.ndarray:
        """DOFs of each own cell (the graph's vertex weights)."""
        return 3 * np.diff(self.run.store.node_ptr)

    def imbalance(self) -> float:
        """Collective. max rank DOFs / mean rank DOFs."""
        w = np.array(self.run.layout.mpi.allgather(int(self.weights().sum())), float)
        return float(w.max() / w.mean()) if w.mean() > 0 else 1.0

    def maybe(self, k: int) -> None:
        """Collective. Repartition after step k when the scene asks for it: every
        ``balance.every`` steps (forced), or when the imbalance exceeds
        ``balance.threshold``."""
        run = self.run
        b = run.scene.balance
        if run.comm.size == 1:
            return
        if (b.every > 0 and k % b.every == 0) or self.imbalance() > b.threshold:
            self.repartition(force=b.every > 0 and k % b.every == 0)

    def repartition(self, force: bool = False) -> int:
        """Collective. METIS on the current cell graph; migrate the cells whose part
        changed (relabelled to keep moves few). Returns the number of cells moved."""
        run = self.run
        mpi = run.layout.mpi
        st = run.store
        spheres = bounding_spheres(st.x, st.tris, st.tri_ptr) if st.n_cells else BoundingSpheres(np.empty((0, 3)),
                                                                                               np.empty(0))
        table = exchange_spheres(mpi, st.ids, spheres, run.reach)
        pairs = table.pairs(run.reach)
        owner = dict(zip(table.ids.tolist(), table.owners.tolist()))
        own_pairs = pairs[[owner[int(i)] == mpi.rank for i in pairs[:, 0]]] if len(pairs) else pairs
        everything = mpi.gather((st.ids, self.weights(), own_pairs), root=0)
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
        """Collective. Send own cell c to rank ``dest[c]`` with its whole state
        (CellStore.pack: reference and current nodes, predictor history, tets, surface,
        node sets, age, g, phase, material); rebuild the run's layout, terms and solver.
        Returns the cells moved (all ranks)."""
        run = self.run
        mpi = run.layout.mpi
        st = run.store
        dest = np.asarray(dest, np.int64)
        moved = int(mpi.allreduce(int((dest != mpi.rank).sum())))
        if moved == 0:
            return 0
        ev = event("Migration")
        ev.begin()
        x_last = run._last[0] if run._last is not None else None
        packs = [[] for _ in range(mpi.size)]
        keep = []
        for c, pack in enumerate(st.pack_all(x_last, run._fresh)):
            (keep if dest[c] == mpi.rank else packs[dest[c]]).append(pack)
        got = mpi.alltoall(packs)
        cells = keep + [p for q in got for p in q]
        cells.sort(key=lambda p: p["id"])
        xl, run._fresh = pack_history(cells, run._last is not None)
        run._build(CellStore.from_packs(cells), xl)
        run.migrations += 1
        run.cells_moved += moved
        ev.end()
        return moved

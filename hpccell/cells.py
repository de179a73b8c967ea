"""The cells a rank owns, as a struct of arrays (no PETSc, no MPI).

Nodes of cell c are ``node_ptr[c]:node_ptr[c+1]`` of the local arrays, tets and surface
triangles likewise (``tet_ptr``, ``tri_ptr``), with node indices local to the store.
``ids`` are global cell ids (stable across ranks and restarts).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hpccell.mesh import Mesh, nodal_areas, nodal_volumes

#: a cell's phase: the store's ``phase`` holds the index, PHASES the name
GROWING, QUIESCENT, DIVIDING, DEAD = 0, 1, 2, 3
PHASES = ("growing", "quiescent", "dividing", "dead")


@dataclass
class CellStore:
    ids: np.ndarray
    node_ptr: np.ndarray
    tet_ptr: np.ndarray
    tri_ptr: np.ndarray
    X: np.ndarray  # reference positions (n, 3)
    x: np.ndarray  # current positions (n, 3)
    tets: np.ndarray  # (m, 4)
    tris: np.ndarray  # (k, 3)
    age: np.ndarray  # hours, per cell
    g: np.ndarray  # growth stretch, per cell
    phase: np.ndarray  # index into PHASES, per cell
    lam: np.ndarray  # kPa, per cell
    mu: np.ndarray  # kPa, per cell
    node_sets: dict[str, np.ndarray] = field(default_factory=dict)  # store-local nodes

    @classmethod
    def from_meshes(cls, ids, meshes: list[Mesh], lam, mu) -> "CellStore":
        nc = len(meshes)
        node_ptr = np.zeros(nc + 1, dtype=np.int64)
        tet_ptr = np.zeros(nc + 1, dtype=np.int64)
        tri_ptr = np.zeros(nc + 1, dtype=np.int64)
        for c, m in enumerate(meshes):
            node_ptr[c + 1] = node_ptr[c] + m.n_nodes
            tet_ptr[c + 1] = tet_ptr[c] + len(m.tets)
            tri_ptr[c + 1] = tri_ptr[c] + len(m.tris)
        X = np.concatenate([m.nodes for m in meshes]) if nc else np.empty((0, 3))
        tets = np.concatenate([m.tets + node_ptr[c] for c, m in enumerate(meshes)]) if nc else \
            np.empty((0, 4), np.int64)
        tris = np.concatenate([m.tris + node_ptr[c] for c, m in enumerate(meshes)]) if nc else \
            np.empty((0, 3), np.int64)
        names = set().union(*(m.node_sets for m in meshes)) if nc else {"centre", "surface", "top", "bottom"}
        sets = {n: (np.concatenate([m.node_sets[n] + node_ptr[c] for c, m in enumerate(meshes)])
                    if nc else np.empty(0, np.int64)) for n in names}
        return cls(ids=np.asarray(ids, dtype=np.int64), node_ptr=node_ptr, tet_ptr=tet_ptr, tri_ptr=tri_ptr,
                   X=X, x=X.copy(), tets=tets, tris=tris, age=np.zeros(nc), g=np.ones(nc),
                   phase=np.zeros(nc, dtype=np.int8),
                   lam=np.broadcast_to(np.asarray(lam, float), (nc,)).copy(),
                   mu=np.broadcast_to(np.asarray(mu, float), (nc,)).copy(), node_sets=sets)

    @classmethod
    def from_packs(cls, packs: list[dict]) -> "CellStore":
        """The store of packed cells (:meth:`pack`'s dicts, in their order): the whole
        state of each, as a migration, a division or a checkpoint carries it."""
        meshes = [Mesh(p["X"], p["tets"], p["tris"], p["sets"]) for p in packs]
        st = cls.from_meshes([p["id"] for p in packs], meshes, [p["lam"] for p in packs], [p["mu"] for p in packs])
        if packs:
            st.x[:] = np.concatenate([p["x"] for p in packs])
            st.age[:] = [p["age"] for p in packs]
            st.g[:] = [p["g"] for p in packs]
            st.phase[:] = [p["phase"] for p in packs]
        return st

    def pack(self, c: int, x_last: np.ndarray | None = None) -> dict:
        """Own cell c's whole state as a dict of its own arrays (cell-local node numbers):
        reference and current nodes, the predictor's last positions (from the store-wide
        ``x_last``, or None), tets, surface, node sets, age, g, phase, material."""
        n0, n1 = self.node_ptr[c], self.node_ptr[c + 1]
        sl = slice(n0, n1)
        sets = {k: v[(v >= n0) & (v < n1)] - n0 for k, v in self.node_sets.items()}
        return {"id": int(self.ids[c]), "X": self.X[sl].copy(), "x": self.x[sl].copy(),
                "x_last": None if x_last is None else x_last[sl].copy(),
                "tets": self.tets[self.tet_ptr[c]:self.tet_ptr[c + 1]] - n0,
                "tris": self.tris[self.tri_ptr[c]:self.tri_ptr[c + 1]] - n0,
                "sets": sets, "age": float(self.age[c]), "g": float(self.g[c]), "phase": int(self.phase[c]),
                "lam": float(self.lam[c]), "mu": float(self.mu[c])}

    def pack_all(self, x_last: np.ndarray | None, fresh: np.ndarray | None) -> list[dict]:
        """Every own cell's :meth:`pack`; a cell marked in ``fresh`` (a daughter without a
        predictor history yet) is packed without ``x_last``, so that whoever unpacks it
        grows its first guess too."""
        packs = [self.pack(c, x_last) for c in range(self.n_cells)]
        if fresh is not None:
            for p, f in zip(packs, fresh):
                if f:
                    p["x_last"] = None
        return packs

    @property
    def n_cells(self) -> int:
        return len(self.ids)

    @property
    def n_nodes(self) -> int:
        return int(self.node_ptr[-1])

    def cell_of_tet(self) -> np.ndarray:
        return np.repeat(np.arange(self.n_cells), np.diff(self.tet_ptr))

    def per_tet(self, per_cell: np.ndarray) -> np.ndarray:
        return np.repeat(np.asarray(per_cell), np.diff(self.tet_ptr))

    def reference_nodal_areas(self) -> np.ndarray:
        return nodal_areas(self.X, self.tris, self.n_nodes)

    def reference_nodal_volumes(self) -> np.ndarray:
        return nodal_volumes(self.X, self.tets, self.n_nodes)


def pack_history(packs: list[dict], has_history: bool) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The predictor's last positions of packed cells in their order (a pack without
    ``x_last``, a daughter that has none yet, at rest: its positions) and which cells
    those are (None when none is), for a run that has a history (``has_history``);
    (None, None) otherwise."""
    if not has_history:
        return None, None
    xl = np.concatenate([p["x"] if p["x_last"] is None else p["x_last"] for p in packs]) if packs else \
        np.empty((0, 3))
    fresh = np.array([p["x_last"] is None for p in packs], dtype=bool)
    return xl, (fresh if fresh.any() else None)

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

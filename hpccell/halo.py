"""The halo: which foreign cells a rank needs, and the ghost exchange of their surface
nodes (the parallel rules of docs/design.md).

Broad phase across ranks (:func:`exchange_spheres`): every rank allgathers one box per
rank (its cells' bounding boxes inflated by the interaction range + skin: 6 doubles per
rank, the only data that grows with the rank count), then sends the bounding spheres of
those of its cells that reach into another rank's box to that rank alone. Each rank then
knows every foreign cell that may interact with one of its own, and the candidate pairs
(:func:`hpccell.neighbours.candidate_pairs`) are the same on any rank count.

A pair is computed once, by the owner of its lower cell id; that rank needs the other
cell's surface, a *halo cell*. :func:`request_halo` fetches the halo cells' static
surface data (global node ids, triangles, reference areas) from their owners once per
neighbour-list rebuild; :class:`GhostExchange` then moves only their surface node
coordinates, once per residual evaluation (``forward``), and adds the rows computed for
them back into their owners (``reverse``), on a PETSc ghosted vector with begin/end
halves.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hpccell.neighbours import BoundingSpheres, candidate_pairs
from hpccell.parallel import alltoall_rows
from hpccell.petsc import PETSc, event


@dataclass
class SphereTable:
    """Bounding spheres of a rank's own cells and of the foreign cells near them."""
    ids: np.ndarray  # (n,) global cell ids, own first (sorted), then foreign (sorted)
    centres: np.ndarray  # (n, 3)
    radii: np.ndarray  # (n,)
    owners: np.ndarray  # (n,) rank of each cell
    n_own: int

    def pairs(self, reach: float) -> np.ndarray:
        """(k, 2) candidate pairs as global ids (lower first) with at least one own cell,
        sorted."""
        local = candidate_pairs(BoundingSpheres(self.centres, self.radii), reach)
        if len(local) == 0:
            return np.empty((0, 2), dtype=np.int64)
        keep = (local[:, 0] < self.n_own) | (local[:, 1] < self.n_own)
        g = np.sort(self.ids[local[keep]], axis=1)
        return g[np.lexsort((g[:, 1], g[:, 0]))]


def exchange_spheres(mpi, ids: np.ndarray, spheres: BoundingSpheres, reach: float) -> SphereTable:
    """Collective. Own spheres plus the foreign spheres that may be within ``reach`` of an
    own cell. Ranks without cells take part (their box is empty)."""
    ids = np.asarray(ids, dtype=np.int64)
    c, r = spheres.centres, spheres.radii
    me, size = mpi.rank, mpi.size
    if size == 1:
        return SphereTable(ids, c, r, np.zeros(len(ids), np.int64), len(ids))
    if len(ids):
        box = np.concatenate([(c - (r + reach)[:, None]).min(axis=0), (c + (r + reach)[:, None]).max(axis=0)])
    else:
        box = np.array([np.inf] * 3 + [-np.inf] * 3)
    boxes = np.array(mpi.allgather(box))  # (size, 6): O(ranks)
    lo, hi = c - r[:, None], c + r[:, None]
    send = []
    for q in range(size):
        if q == me or len(ids) == 0:
            send.append(None)
            continue
        hit = ((hi >= boxes[q, :3]) & (lo <= boxes[q, 3:])).all(axis=1)
        send.append((ids[hit], c[hit], r[hit]) if hit.any() else None)
    got = mpi.alltoall(send)
    f_ids, f_c, f_r, f_o = [], [], [], []
    for q, item in enumerate(got):
        if item is None:
            continue
        f_ids.append(item[0])
        f_c.append(item[1])
        f_r.append(item[2])
        f_o.append(np.full(len(item[0]), q, np.int64))
    if f_ids:
        fi = np.concatenate(f_ids)
        order = np.argsort(fi, kind="stable")
        fi, fc, fr, fo = fi[order], np.concatenate(f_c)[order], np.concatenate(f_r)[order], np.concatenate(f_o)[order]
    else:
        fi, fc, fr, fo = np.empty(0, np.int64), np.empty((0, 3)), np.empty(0), np.empty(0, np.int64)
    return SphereTable(np.concatenate([ids, fi]), np.concatenate([c, fc]), np.concatenate([r, fr]),
                       np.concatenate([np.full(len(ids), me, np.int64), fo]), len(ids))


@dataclass
class HaloCells:
    """The foreign cells a rank computes pairs with, sorted by id, and their surfaces:
    ghost node k of the rank is global node ``nodes[k]``; cell c's ghost nodes are
    ``node_ptr[c]:node_ptr[c+1]``, its triangles (ghost-local node ids)
    ``tris[tri_ptr[c]:tri_ptr[c+1]]``."""
    ids: np.ndarray
    owners: np.ndarray
    nodes: np.ndarray  # global node ids of the ghost nodes
    node_ptr: np.ndarray
    tris: np.ndarray
    tri_ptr: np.ndarray
    areas: np.ndarray  # reference tributary area of every ghost node

    @classmethod
    def empty(cls) -> "HaloCells":
        z = np.zeros(1, np.int64)
        return cls(np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0, np.int64), z, np.empty((0, 3), np.int64),
                   z.copy(), np.empty(0))

    @property
    def n_cells(self) -> int:
        return len(self.ids)

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)


@dataclass(frozen=True)
class ExtendedCells:
    """The own cells followed by the halo's, in one numbering (the "extended" arrays the
    interaction terms and the pattern work on): node k < n_own is own node k, node
    n_own + j is ghost node j; cell c < n_own_cells is own cell c."""
    n_nodes: int  #: own + ghost nodes
    col_map: np.ndarray  #: global node id of every extended node
    ids: np.ndarray  #: cell ids, own then halo
    node_ptr: np.ndarray  #: each cell's nodes (a ghost cell: its surface nodes only)
    tri_ptr: np.ndarray
    tris: np.ndarray  #: surface triangles over extended nodes
    areas: np.ndarray  #: reference tributary area of every extended node

    @classmethod
    def of(cls, store, halo: HaloCells, node_start: int, areas: np.ndarray) -> "ExtendedCells":
        """The view of ``store``'s own cells (global nodes from ``node_start``, nodal
        areas ``areas``) and ``halo``'s."""
        n_own = store.n_nodes
        return cls(n_own + halo.n_nodes,
                   np.concatenate([node_start + np.arange(n_own, dtype=np.int64), halo.nodes]),
                   np.concatenate([store.ids, halo.ids]),
                   np.concatenate([store.node_ptr, n_own + halo.node_ptr[1:]]),
                   np.concatenate([store.tri_ptr, store.tri_ptr[-1] + halo.tri_ptr[1:]]),
                   np.concatenate([store.tris, halo.tris + n_own]) if len(halo.tris) else store.tris,
                   np.concatenate([areas, halo.areas]))


def request_halo(mpi, wanted_ids: np.ndarray, wanted_owners: np.ndarray, surface_of) -> HaloCells:
    """Collective. Fetch the surfaces of the foreign cells ``wanted_ids`` (owned by
    ``wanted_owners``) from their owners; ``surface_of(id)`` answers for an own cell with
    (global surface node ids, triangles over them as 0..k-1, reference areas)."""
    order = np.argsort(wanted_ids, kind="stable")
    wanted_ids, wanted_owners = np.asarray(wanted_ids, np.int64)[order], np.asarray(wanted_owners, np.int64)[order]
    if mpi.size == 1 or mpi.allreduce(len(wanted_ids)) == 0:
        return HaloCells.empty()
    asks = [wanted_ids[wanted_owners == q] for q in range(mpi.size)]
    asked = mpi.alltoall(asks)
    answers = mpi.alltoall([[surface_of(int(i)) for i in a] for a in asked])
    by_id = {}
    for q in range(mpi.size):
        for i, ans in zip(asks[q], answers[q]):
            by_id[int(i)] = ans
    if len(wanted_ids) == 0:
        return HaloCells.empty()
    nodes, tris, areas = [], [], []
    node_ptr = [0]
    tri_ptr = [0]
    for i in wanted_ids:
        g, t, a = by_id[int(i)]
        tris.append(t + node_ptr[-1])
        nodes.append(g)
        areas.append(a)
        node_ptr.append(node_ptr[-1] + len(g))
        tri_ptr.append(tri_ptr[-1] + len(t))
    return HaloCells(wanted_ids, wanted_owners, np.concatenate(nodes).astype(np.int64),
                     np.array(node_ptr, np.int64), np.concatenate(tris).astype(np.int64),
                     np.array(tri_ptr, np.int64), np.concatenate(areas))


class GhostExchange:
    """Collective (construction, forward, reverse). Own DOFs plus ghost DOFs as one local
    array: ``forward`` fills the ghosts from their owners, ``reverse`` adds the ghost rows
    into the owners' rows. Both on a PETSc ghosted vector (VecGhostUpdate), in
    begin/end halves. With no ghost on any rank both are copies. ``width``: the numbers
    per node (3: positions, DOF vectors; 18: a node's rows of the coarse space)."""

    def __init__(self, layout, ghost_nodes: np.ndarray, width: int = 3):
        self.layout = layout
        self.n_own = layout.n_local
        self.n_ghost = len(ghost_nodes)
        self.ghost_nodes = np.asarray(ghost_nodes, dtype=np.int64)
        self.width = int(width)
        self.bytes_forward = 8 * self.width * self.n_ghost  # per forward exchange, received by this rank
        self.vec = PETSc.Vec().createGhost(np.asarray(ghost_nodes, dtype=PETSc.IntType),
                                           size=(self.width * layout.n_local, self.width * layout.n_global),
                                           bsize=self.width, comm=layout.petsc_comm)
        self._ext = np.empty((self.n_own + self.n_ghost, self.width))
        self.n_forward = 0  # exchanges so far (ghost positions in)
        self.n_reverse = 0  # (ghost rows out)

    def forward_begin(self, own: np.ndarray) -> None:
        event("HaloExchange").begin()
        self.n_forward += 1
        self.vec.getArray()[:] = np.asarray(own).ravel()
        self.vec.ghostUpdateBegin(PETSc.InsertMode.INSERT_VALUES, PETSc.ScatterMode.FORWARD)

    def forward_end(self) -> np.ndarray:
        """(n_own + n_ghost, width) values; valid until the next exchange."""
        self.vec.ghostUpdateEnd(PETSc.InsertMode.INSERT_VALUES, PETSc.ScatterMode.FORWARD)
        with self.vec.localForm() as loc:
            self._ext.reshape(-1)[:] = loc.getArray(readonly=True)
        event("HaloExchange").end()
        return self._ext

    def forward(self, own: np.ndarray) -> np.ndarray:
        self.forward_begin(own)
        return self.forward_end()

    def reverse(self, ext: np.ndarray, out: np.ndarray) -> None:
        """out (own DOFs, flat) = own rows of ext + the ghost rows other ranks computed."""
        event("HaloExchange").begin()
        self.n_reverse += 1
        with self.vec.localForm() as loc:
            loc.getArray()[:] = np.asarray(ext).ravel()
        self.vec.ghostUpdateBegin(PETSc.InsertMode.ADD_VALUES, PETSc.ScatterMode.REVERSE)
        self.vec.ghostUpdateEnd(PETSc.InsertMode.ADD_VALUES, PETSc.ScatterMode.REVERSE)
        out[:] = self.vec.getArray(readonly=True)
        event("HaloExchange").end()

    def destroy(self) -> None:
        self.vec.destroy()


def owner_pattern_extra(mpi, layout, ghost_row_pairs: np.ndarray) -> np.ndarray:
    """Collective. Send each ghost-row coupling (global row node, global column node) to
    the row's owner; returns the (local row, global column) couplings others add here."""
    if mpi.size == 1:
        return np.empty((0, 2), np.int64)
    starts = np.concatenate([[0], np.cumsum(layout.counts)])
    owner = np.searchsorted(starts, ghost_row_pairs[:, 0], side="right") - 1
    got = alltoall_rows(mpi, np.asarray(ghost_row_pairs).reshape(-1, 2), owner)
    return np.column_stack([got[:, 0] - layout.start, got[:, 1]])

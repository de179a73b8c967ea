"""Nonlinear elimination of the cells where a Newton solve crawls (``contact.local_solves``).

A growing cluster's Newton solve spends most of its iterations on a few cells: after
four or five iterations, two to ten cells of a few hundred hold 90 % of the squared
residual, and the global iterations that follow, each costing the whole cluster, make
progress only there (a pair of cells sliding past each other, an adhesion patch
snapping in: the energy is not convex there, docs/lifecycle.md#local-solves). Those
cells are *hot*; this module solves them alone, their neighbours held where they are,
and hands the global solve a state in which only the neighbours' response is left.

The subproblem is the energy of the whole cluster as a function of the hot cells' nodes
alone: every term that involves a hot node involves only the hot cells and the cells
within the interaction reach of them (the neighbour lists' pairs), so those are all it
needs, the neighbours as Dirichlet nodes. It is a :class:`hpccell.cluster.ClusterRun`
of its own on ``MPI.COMM_SELF``, built from the cells' packed state gathered to every
rank in the order of their ids: every rank solves the same subproblem with the same
numbers, the same way whatever the rank count, and takes back its own hot cells' nodes.
Its energy can only fall (a line-searched Newton solve from the global iterate), so the
global solve goes on from a state at least as good.
"""
from __future__ import annotations

import numpy as np
from mpi4py import MPI

from hpccell.cells import CellStore
from hpccell.physics.dirichlet import Dirichlet
from hpccell.solver import ATOL

#: the global solve stops for a local one when the last Newton iteration reduced the
#: residual norm by less than this factor (it crawls) ...
CRAWL = 0.5
#: ... its residual is still above this (nN; below it the global Newton steps are
#: quadratic and cheap) ...
MIN_NORM = 1e-2
#: ... and the hot cells, those whose residual norm exceeds HOT times the largest cell's,
#: hold at least SHARE of the squared residual and are at most MAX_SHARE of the cells
#: (docs/lifecycle.md#local-solves, 2 ranks: HOT = 0.1 and SHARE = 0.8 took the
#: dominant cells only, and the global solve then crawled on the next ones, 220 Newton
#: iterations from 300 to 362 cells against 129 with these; MAX_SHARE = 0.3 let the hot
#: groups grow to a third of the cluster, a local stop cost 2.6 s from 300 to 497 cells
#: and the run 447 s against 305 s with 0.1)
HOT = 0.01
SHARE = 0.5
MAX_SHARE = 0.1
#: a local solve converges to this fraction of the global residual norm at the stop
#: (at least the solver's absolute tolerance): the global Newton steps finish the rest
RTOL = 0.1


def hot_cells(mpi, store: CellStore, f: np.ndarray, fnorms: list[float], n_total: int) -> np.ndarray | None:
    """Collective. The global ids of the hot cells (sorted, the same on every rank) when
    the solve's residual has gathered in a few of them while it crawls, else None.
    ``f``: the own residual rows (store order), ``fnorms`` the solve's norms so far."""
    if len(fnorms) < 2 or fnorms[-1] < MIN_NORM or fnorms[-1] < CRAWL * fnorms[-2]:
        return None  # the same norms on every rank: all return here, or none does
    ptr = store.node_ptr
    if store.n_cells:
        r2 = np.add.reduceat(np.einsum("ij,ij->i", f, f), ptr[:-1])
    else:
        r2 = np.empty(0)
    top = float(mpi.allreduce(float(r2.max()) if len(r2) else 0.0, op=MPI.MAX))
    hot = r2 > HOT * HOT * top
    share = mpi.allreduce(np.array([float(r2[hot].sum()), float(r2.sum()), float(hot.sum())]))
    if top <= 0.0 or share[0] < SHARE * share[1] or share[2] > max(1.0, MAX_SHARE * n_total):
        return None
    ids = mpi.allgather(store.ids[hot])
    return np.sort(np.concatenate(ids)).astype(np.int64)


def _touching(mpi, pairs: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Collective. Every rank's pairs with a cell of ``ids``, unique and sorted."""
    mine = pairs[np.isin(pairs[:, 0], ids) | np.isin(pairs[:, 1], ids)] if len(pairs) else \
        np.empty((0, 2), np.int64)
    every = np.concatenate(mpi.allgather(np.asarray(mine, np.int64).reshape(-1, 2)))
    return np.unique(every, axis=0) if len(every) else every


def _partners(pairs: np.ndarray, ids: np.ndarray) -> np.ndarray:
    if not len(pairs):
        return np.empty(0, np.int64)
    a, b = np.isin(pairs[:, 0], ids), np.isin(pairs[:, 1], ids)
    out = np.unique(np.concatenate([pairs[a, 1], pairs[b, 0]]).astype(np.int64))
    return out[~np.isin(out, ids)]


def components(pairs: np.ndarray, hot: np.ndarray) -> list[np.ndarray]:
    """The hot cells in groups that touch no other group's cells (connected components
    of the pairs between hot cells), each sorted, in the order of their first ids. A
    group's neighbours are held, so the groups are independent subproblems."""
    root = {int(i): int(i) for i in hot}

    def find(a: int) -> int:
        while root[a] != a:
            root[a] = root[root[a]]
            a = root[a]
        return a

    for a, b in pairs.tolist():
        if a in root and b in root:
            ra, rb = find(a), find(b)
            if ra != rb:
                root[max(ra, rb)] = min(ra, rb)
    groups: dict[int, list[int]] = {}
    for i in sorted(root):
        groups.setdefault(find(i), []).append(i)
    return [np.array(g, np.int64) for _, g in sorted(groups.items())]


def assign(groups: list[np.ndarray], sizes: list[int], n_ranks: int) -> list[int]:
    """The rank that solves each group: the largest first, each to the least loaded
    rank so far (the lowest on ties); the same on every rank."""
    load = [0] * n_ranks
    owner = [0] * len(groups)
    for k in sorted(range(len(groups)), key=lambda k: (-sizes[k], int(groups[k][0]))):
        r = min(range(n_ranks), key=lambda q: (load[q], q))
        owner[k] = r
        load[r] += sizes[k]
    return owner


def gather_region(comm, store: CellStore, x: np.ndarray, g: np.ndarray, ids: np.ndarray) -> list[dict]:
    """Collective. The packed state of the cells ``ids`` (own ones from every rank), at
    the positions ``x`` and with the growth stretches ``g`` (own cells, store order),
    the step's start ``x_prev`` with them; in the order of their ids on every rank."""
    packs = []
    for c in np.flatnonzero(np.isin(store.ids, ids)):
        p = store.pack(int(c))
        sl = slice(store.node_ptr[c], store.node_ptr[c + 1])
        p["x_prev"], p["x"], p["g"] = p["x"], x[sl].copy(), float(g[c])
        packs.append(p)
    everything = [p for part in comm.allgather(packs) for p in part]
    return sorted(everything, key=lambda p: p["id"])


def solve_region(parent, x_iter: np.ndarray, hot: np.ndarray, atol: float = ATOL) -> int:
    """Collective. Solve the hot cells of the parent run's solve at its iterate
    ``x_iter`` (own positions, updated in place where a local solve converged) against
    their neighbours held there, to the absolute tolerance ``atol`` (nN): each group of
    hot cells that touch (:func:`components`) on its own, the groups shared out over the
    ranks (:func:`assign`), every group's subproblem the same whatever the rank count.
    Returns the local Newton iterations, summed over the groups (a group that did not
    converge stays where it was)."""
    from hpccell.cluster import LocalRegionRun  # the run type of the subproblem

    comm, mpi = parent.comm, parent.layout.mpi
    touching = _touching(mpi, parent.pairs, hot)
    groups = components(touching, hot)
    rings = [_partners(touching, grp) for grp in groups]
    cells = np.unique(np.concatenate([hot] + rings))
    packs = gather_region(comm, parent.store, x_iter, parent._trial_growth(), cells)
    by_id = {p["id"]: p for p in packs}
    owner = assign(groups, [len(g) + len(r) for g, r in zip(groups, rings)], comm.size)
    t, dt = parent._step_span
    solved, its, error = {}, 0, None
    for grp, ring, r in zip(groups, rings, owner):
        if r != comm.rank or error is not None:
            continue
        try:  # a rank's own work: an error is reported on every rank below, none waits
            sub = LocalRegionRun(parent, [by_id[i] for i in sorted(np.concatenate([grp, ring]).tolist())], ring, t,
                                 dt, atol)
            try:
                n, ok, guess = sub.solve()
            finally:
                sub.destroy()
        except Exception as exc:  # noqa: BLE001 - raised on every rank below
            error = f"rank {comm.rank}, cells {grp.tolist()}: {type(exc).__name__}: {exc}"
            continue
        its += n
        if ok:
            sst, mine = sub.store, set(grp.tolist())
            for k, cid in enumerate(sst.ids.tolist()):
                if cid in mine:
                    solved[cid] = guess[sst.node_ptr[k]:sst.node_ptr[k + 1]]
    parts = comm.allgather((solved, error))
    errors = [e for _, e in parts if e is not None]
    if errors:
        raise RuntimeError("local solve failed: " + "; ".join(errors))
    solved = {i: x for part, _ in parts for i, x in part.items()}
    st = parent.store
    for c, cid in enumerate(st.ids.tolist()):
        if cid in solved:
            x_iter[st.node_ptr[c]:st.node_ptr[c + 1]] = solved[cid]
    return int(comm.allreduce(its))


def region_state(store: CellStore, packs: list[dict], ring: np.ndarray):
    """The subproblem's step-start positions and its Dirichlet constraint: the ring
    cells' nodes held at their positions."""
    x_prev = np.concatenate([p["x_prev"] for p in packs]) if packs else np.empty((0, 3))
    held = np.flatnonzero(np.isin(store.ids, ring))
    nodes = np.concatenate([np.arange(store.node_ptr[c], store.node_ptr[c + 1]) for c in held]) if len(held) \
        else np.empty(0, np.int64)
    return x_prev, Dirichlet(nodes, store.x[nodes])

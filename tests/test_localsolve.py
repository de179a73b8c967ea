"""contact.local_solves: the hot cells of a crawling Newton solve solved alone against their
neighbours held (hpccell/localsolve.py)."""
import numpy as np
import pytest
from mpi4py import MPI

from hpccell import localsolve as L
from hpccell.cells import CellStore
from hpccell.growing import GrowingClusterRun
from hpccell.mesh import ellipsoid_mesh
from hpccell.scene import SceneError, load_scene

BASE = ["time.end=14", "cluster.initial_cells=2", "lifecycle.min_age=5", "growth.duration=5", "output.every=0"]


def _store(n_cells: int) -> CellStore:
    m = ellipsoid_mesh((1.0, 1.0, 1.0), 0, 1)
    return CellStore.from_meshes(list(range(10, 10 + n_cells)), [m] * n_cells, 40.3, 4.48)


def test_hot_cells_only_when_the_residual_gathered_in_few_cells_while_it_crawls():
    st = _store(20)
    f = np.full((st.n_nodes, 3), 1e-3)
    k = 7
    f[st.node_ptr[k]:st.node_ptr[k + 1]] = 1.0  # one cell holds nearly all of it
    comm = MPI.COMM_SELF
    assert L.hot_cells(comm, st, f, [10.0, 9.0], st.n_cells).tolist() == [17]
    assert L.hot_cells(comm, st, f, [10.0, 4.0], st.n_cells) is None  # fell by more than half: not crawling
    assert L.hot_cells(comm, st, f, [10.0], st.n_cells) is None  # no iteration yet
    assert L.hot_cells(comm, st, f * 1e-3, [5e-3, 4e-3], st.n_cells) is None  # below MIN_NORM: Newton finishes
    spread = np.ones((st.n_nodes, 3))
    assert L.hot_cells(comm, st, spread, [10.0, 9.0], st.n_cells) is None  # every cell is hot: a global matter
    f[:, :] = 1e-3
    f[st.node_ptr[3]:st.node_ptr[3 + 1]] = 1.0
    f[st.node_ptr[4]:st.node_ptr[4 + 1]] = 0.5
    assert L.hot_cells(comm, st, f, [10.0, 9.0], st.n_cells).tolist() == [13, 14]


def test_neighbours_of_takes_both_sides_of_the_pairs():
    pairs = np.array([[1, 2], [2, 5], [3, 4], [5, 9]])
    def neighbours_of(p, ids):  # solve_region's rings: every rank's pairs with them, less them
        return L._partners(L._touching(MPI.COMM_SELF, p, ids), ids)
    assert neighbours_of(pairs, np.array([2, 9])).tolist() == [1, 5]
    assert neighbours_of(np.empty((0, 2), np.int64), np.array([2])).tolist() == []


def test_a_local_solve_is_the_global_energy_restricted_to_the_hot_cell():
    """A grown cluster at the start of a step; one cell pushed 0.3 µm into the others.
    Solving it alone (its neighbours held) must zero the *global* residual on its nodes
    (every term on them is in the subproblem, with the same numbers), lower the global
    energy, and leave every other node where it was, bit for bit."""
    run = GrowingClusterRun(load_scene("cluster", BASE), MPI.COMM_SELF)
    try:
        run.run(writers=False)
        st = run.store
        assert st.n_cells >= 4
        t, dt = run.series_rows[-1][0], 0.25
        x0 = st.x.copy()
        run._step_span = (t + dt, dt)
        run._set_state(t + dt, dt, x0)
        centres = np.add.reduceat(x0, st.node_ptr[:-1], axis=0) / np.diff(st.node_ptr)[:, None]
        k = int(np.argmin(np.linalg.norm(centres - centres.mean(axis=0), axis=1)))  # the innermost cell
        guess = x0.copy()
        rows = slice(st.node_ptr[k], st.node_ptr[k + 1])
        push = centres.mean(axis=0) - centres[k]
        push = push / np.linalg.norm(push) if np.linalg.norm(push) > 1e-9 else np.array([1.0, 0.0, 0.0])
        guess[rows] += 0.3 * push
        run._before_solve(x0, guess)
        pb = run.problem
        r = np.zeros_like(guess)
        pb.residual(guess, r)
        r_before = np.linalg.norm(r[rows])
        e_before = pb.energy(guess)
        other = np.ones(len(guess), bool)
        other[rows] = False
        x_other = guess[other].copy()
        its = L.solve_region(run, guess, np.array([st.ids[k]]))
        assert its > 0
        r[:] = 0.0
        pb.residual(guess, r)
        assert r_before > 1.0  # nN: the push put it out of equilibrium
        assert np.linalg.norm(r[rows]) < 1e-4 * r_before
        assert pb.energy(guess) < e_before
        assert np.array_equal(guess[other], x_other)
    finally:
        run.destroy()


def test_local_solves_reach_the_same_cluster(monkeypatch):
    """The same scene with and without contact.local_solves: the local solves happen, and
    the run ends with the same cells at the same places within the solver's tolerance
    (both are equilibria of the same energy at every step). Hot groups of up to 30 % of
    the cells (the default 10 % of a 26-cell cluster is two cells, which stop rarely)."""
    monkeypatch.setattr(L, "MAX_SHARE", 0.3)
    out = {}
    base = ["time.end=14", "cluster.initial_cells=6", "lifecycle.min_age=5", "growth.duration=5", "output.every=0"]
    for n in (0, 4):
        run = GrowingClusterRun(load_scene("cluster", base + [f"contact.local_solves={n}"]), MPI.COMM_SELF)
        try:
            run.run(writers=False)
            st = run.store
            centres = {int(i): st.x[st.node_ptr[c]:st.node_ptr[c + 1]].mean(axis=0) for c, i in enumerate(st.ids)}
            out[n] = (run.local_solves, run.local_its, centres, [r[1] for r in run.series_rows])
        finally:
            run.destroy()
    (s0, i0, c0, n0), (s4, i4, c4, n4) = out[0], out[4]
    assert s0 == 0 and i0 == 0 and s4 > 0 and i4 > 0
    assert n0 == n4 and sorted(c0) == sorted(c4) and len(c0) >= 4
    assert max(np.linalg.norm(c0[i] - c4[i]) for i in c0) < 1e-3  # µm


def test_local_solves_refuse_a_confining_shell():
    with pytest.raises(SceneError, match=r"contact\.local_solves.*confining shell"):
        load_scene("cluster", ["contact.local_solves=2", "confinement.shell_radius=6"])
    assert load_scene("cluster", ["contact.local_solves=2"]).contact.local_solves == 2


def test_an_error_in_a_local_solve_is_raised_not_swallowed(monkeypatch):
    """A group's subproblem that raises (on whichever rank solves it) ends the step with
    one RuntimeError naming the cells, on every rank (solve_region gathers the errors
    before anyone waits for the others' positions)."""
    from hpccell import cluster
    run = GrowingClusterRun(load_scene("cluster", BASE), MPI.COMM_SELF)
    try:
        run.run(writers=False)
        t = run.series_rows[-1][0]
        run._step_span = (t + 0.25, 0.25)
        run._set_state(t + 0.25, 0.25, run.store.x.copy())
        guess = run.store.x.copy()
        run._before_solve(run.store.x, guess)

        def broken(self):
            raise ValueError("no")
        monkeypatch.setattr(cluster.LocalRegionRun, "solve", broken)
        before = guess.copy()
        with pytest.raises(RuntimeError, match=rf"local solve failed: rank 0, cells \[{run.store.ids[0]}\]: "
                                               r"ValueError: no"):
            L.solve_region(run, guess, np.array([run.store.ids[0]]))
        assert np.array_equal(guess, before)
    finally:
        run.destroy()

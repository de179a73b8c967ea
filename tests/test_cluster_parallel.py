"""Distributed cells under MPI (run by scripts/test at 2 and 3 ranks; marked 'parallel'):
a cross-rank pair gives the one-rank forces, a rank may own nothing, a cell may migrate
mid-run, and the lattice gives the same positions and Newton counts on any rank count."""
import numpy as np
import pytest
from mpi4py import MPI

from hpccell.growing import GrowingClusterRun
from hpccell.lattice import LatticeRun
from hpccell.scene import load_scene
from hpccell.twocells import TwoCellRun

pytestmark = pytest.mark.parallel
WORLD = MPI.COMM_WORLD


def _serial(fn):
    """fn(MPI.COMM_SELF) on rank 0, its result on every rank."""
    out = fn(MPI.COMM_SELF) if WORLD.rank == 0 else None
    return WORLD.bcast(out, root=0)


def _positions(run):
    pos = run.gather_positions()
    out = np.concatenate([pos[i] for i in sorted(pos)]) if WORLD.rank == 0 or run.comm.size == 1 else None
    return out if run.comm.size == 1 else WORLD.bcast(out, root=0)


def _two_cells(comm):
    run = TwoCellRun(load_scene("two_cells", ["loading.steps=20", "output.every=0"]), comm)
    try:
        recs = run.run(writers=False)
        owners = comm.allgather(run.store.ids.tolist())
        return (np.array([[r.contact, r.adhesion, r.max_pressure, r.area, r.newton_its] for r in recs]),
                _positions(run), owners)
    finally:
        run.destroy()


def test_pair_split_across_ranks_gives_the_one_rank_forces():
    """The whole 20-step pull-off. The two aligned icospheres put slave points exactly on
    features shared by several triangles; the closest feature there is decided by the tie
    rule (hpccell.physics.contact.TIE), not by round-off, so the 1e-12 differences
    between rank counts do not change the active sets."""
    par, x_par, owners = _two_cells(WORLD)
    assert owners[0] != owners[1] and all(len(o) <= 1 for o in owners)  # the pair spans two ranks
    if WORLD.size > 2:
        assert any(len(o) == 0 for o in owners)  # and some rank owns no cell
    ser, x_ser, _ = _serial(_two_cells)
    assert (ser[:, 0] > 0).any() and (ser[:, 1] > 0).any()  # contact and adhesion both acted
    assert np.allclose(par[:, :4], ser[:, :4], rtol=1e-8, atol=1e-10)
    assert np.array_equal(par[:, 4], ser[:, 4])
    assert np.abs(x_par - x_ser).max() <= 1e-8 * np.abs(x_ser).max()


LATTICE = ["lattice.n=3", "loading.steps=8", "loading.duration=8.0", "output.every=0"]


def _lattice(comm, overrides=(), migrate_after=None):
    run = LatticeRun(load_scene("lattice", LATTICE + list(overrides)), comm)
    try:
        if migrate_after is None:
            recs = run.run(writers=False)
        else:  # stop after some steps, move cells, and go on: step() by hand, no triggers
            run.start(writers=False)
            recs = []
            while not run.done:
                report = run.step()
                recs.append(report.newton_its)
                if report.step == migrate_after:
                    # every rank hands its lowest-id cell to the next rank
                    dest = np.full(run.store.n_cells, comm.rank)
                    if run.store.n_cells:
                        dest[0] = (comm.rank + 1) % comm.size
                    moved = run.balancer.migrate(dest)
                    assert moved == comm.allreduce(1 if len(dest) else 0)
            return np.array(recs), _positions(run), run.migrations
        return np.array([r.newton_its for r in recs]), _positions(run), run.migrations
    finally:
        run.destroy()


def test_lattice_same_positions_and_newton_counts_on_any_rank_count():
    its_par, x_par, _ = _lattice(WORLD)
    its_ser, x_ser, _ = _serial(_lattice)
    assert its_ser.sum() > len(its_ser)  # real work: contact and adhesion on every face
    assert np.array_equal(its_par, its_ser), f"Newton its {its_par.tolist()} vs one rank {its_ser.tolist()}"
    assert np.abs(x_par - x_ser).max() <= 1e-8 * np.abs(x_ser).max()


def test_lattice_with_a_gamg_coarse_level_on_any_rank_count(monkeypatch):
    """The coarse level by GAMG (COARSE_DIRECT_MAX lowered to 0, as for clusters of more
    than 3,072 cells): converged at every step on this rank count, pressed and apart; and
    apart (5 % gaps that adhesion acts across, no contact during the 4 steps: a unique
    equilibrium) the positions of one rank within the Newton tolerance. The pressed
    lattice's contact has several equilibria close to each other that another path may
    reach (tests/test_cellpc.py, APART)."""
    from hpccell import coarse
    monkeypatch.setattr(coarse, "COARSE_DIRECT_MAX", 0)
    its_pressed, _, _ = _lattice(WORLD, ["loading.steps=4", "loading.duration=4.0"])
    assert len(its_pressed) == 4 and (its_pressed > 0).all()
    apart = ["lattice.spacing=1.05", "loading.steps=4", "loading.duration=4.0"]
    its_par, x_par, _ = _lattice(WORLD, apart)
    its_ser, x_ser, _ = _serial(lambda comm: _lattice(comm, apart))
    assert len(its_par) == len(its_ser) == 4 and (its_par > 0).all()
    assert np.abs(x_par - x_ser).max() <= 1e-6


def test_cell_migrating_mid_run_changes_nothing():
    its_mig, x_mig, migrations = _lattice(WORLD, migrate_after=3)
    assert migrations == 1
    its_ser, x_ser, _ = _serial(_lattice)
    assert np.array_equal(its_mig, its_ser)
    assert np.abs(x_mig - x_ser).max() <= 1e-8 * np.abs(x_ser).max()


def test_repartition_restores_balance_after_a_pile_up():
    run = LatticeRun(load_scene("lattice", ["lattice.n=2", "loading.steps=1", "output.every=0"]), WORLD)
    try:
        run.balancer.migrate(np.zeros(run.store.n_cells, np.int64))  # everything onto rank 0
        assert WORLD.allgather(run.store.n_cells)[1:] == [0] * (WORLD.size - 1)
        assert run.balancer.imbalance() == pytest.approx(WORLD.size)
        moved = run.balancer.repartition()
        assert moved > 0 and run.balancer.imbalance() < 1.6
        run.run(writers=False)  # and the run goes on on the new partition
        assert run.records and run.records[-1].newton_its > 0
    finally:
        run.destroy()


GROWING = ["time.end=18", "cluster.initial_cells=2", "lifecycle.min_age=6", "growth.duration=6", "output.every=0"]
DYING = ["time.end=10", "cluster.initial_cells=4", "lifecycle.min_age=4", "growth.duration=4",
         "lifecycle.death_rate=0.08", "lifecycle.apoptosis_duration=2", "output.every=0"]


def _growing(comm, overrides=GROWING, mechanics=False):
    run = GrowingClusterRun(load_scene("cluster", overrides), comm)
    try:
        events = run.run(writers=False)
        out = [events, [r[1] for r in run.series_rows], sorted(run.pop.lineage.values())]
        if mechanics:  # the series, every node's position and every cell's pressure, by cell id
            _, cell_p = run.pressures()
            p = {i: v for d in comm.allgather(dict(zip(run.store.ids.tolist(), cell_p.tolist()))) for i, v in d.items()}
            out += [np.array([r[:-1] for r in run.series_rows]), _positions(run), np.array([p[i] for i in sorted(p)]),
                    (run.skin_resolves, run.watch_stops)]
        return out
    finally:
        run.destroy()


#: the series' mechanics columns (radius, mean and max pressure) agree within this
#: relative difference, pressures near zero within PRESSURE_FLOOR (kPa): a state just
#: after a division is stress-free to round-off
SERIES_RTOL, PRESSURE_FLOOR = 1e-6, 1e-9


def assert_same_series(rows, ref):
    """Times, counts and Newton iterations equal; radius, mean and max pressure within
    SERIES_RTOL (the issue's bar for any rank count)."""
    assert rows.shape == ref.shape
    assert np.array_equal(rows[:, [0, 1, 2, 3, 4, 8]], ref[:, [0, 1, 2, 3, 4, 8]])
    scale = np.maximum(np.maximum(np.abs(rows[:, 5:8]), np.abs(ref[:, 5:8])), PRESSURE_FLOOR / SERIES_RTOL)
    rel = np.abs(rows[:, 5:8] - ref[:, 5:8]) / scale
    assert rel.max() <= SERIES_RTOL, f"row {int(rel.max(axis=1).argmax())}: {rel.max():.3g} relative"


def test_growing_cluster_is_the_same_on_any_rank_count():
    """Events, and the mechanics through several divisions: the series' radius and
    pressures at every step, the final positions of every node and the final pressure of
    every cell, as on one rank (round-off only: docs/parallel.md#rank-count)."""
    events, counts, lineage, rows, x, p, acc = _growing(WORLD, mechanics=True)
    s_events, s_counts, s_lineage, s_rows, s_x, s_p, s_acc = _serial(lambda comm: _growing(comm, mechanics=True))
    assert sum(e[2] == "division" for e in s_events) >= 3  # cells divided
    assert events == s_events and lineage == s_lineage
    assert counts[-1] == s_counts[-1]
    assert_same_series(rows, s_rows)
    assert x.shape == s_x.shape and np.abs(x - s_x).max() <= 1e-6  # µm
    assert np.abs(p - s_p).max() <= SERIES_RTOL * max(np.abs(s_p).max(), PRESSURE_FLOOR / SERIES_RTOL)
    assert acc == s_acc  # the skin re-solves and stops: decided on global quantities


LOCAL = ["time.end=14", "cluster.initial_cells=6", "lifecycle.min_age=5", "growth.duration=5", "output.every=0",
         "contact.local_solves=4"]


def _local(comm):
    run = GrowingClusterRun(load_scene("cluster", LOCAL), comm)
    try:
        events = run.run(writers=False)
        return events, np.array([r[:-1] for r in run.series_rows]), _positions(run), (run.local_solves, run.local_its)
    finally:
        run.destroy()


def test_local_solves_are_the_same_on_any_rank_count(monkeypatch):
    """contact.local_solves: the hot cells' groups are solved on whichever rank, each the
    same subproblem: the same stops, local iterations, events and series, and the same
    positions within round-off, as on one rank (hot groups of up to 30 % of the cells, so
    that a 26-cell cluster stops often)."""
    from hpccell import localsolve
    monkeypatch.setattr(localsolve, "MAX_SHARE", 0.3)
    events, rows, x, counts = _local(WORLD)
    s_events, s_rows, s_x, s_counts = _serial(_local)
    assert s_counts[0] > 0  # local solves happened
    assert counts == s_counts and events == s_events
    assert_same_series(rows, s_rows)
    assert x.shape == s_x.shape and np.abs(x - s_x).max() <= 1e-6  # µm


def test_divisions_deaths_and_apoptotic_removals_are_the_same_on_any_rank_count():
    events, counts, lineage = _growing(WORLD, DYING)
    s_events, s_counts, s_lineage = _serial(lambda comm: _growing(comm, DYING))
    kinds = {e[2] for e in s_events}
    assert kinds == {"division", "death", "removal"}  # the seed's history has all three
    assert events == s_events and lineage == s_lineage
    assert counts[-1] == s_counts[-1]


def _pressed(comm):
    sc = load_scene("cluster_pressure", ["confinement.pressure=5", "time.end=4", "cluster.initial_cells=3",
                                         "lifecycle.min_age=2", "growth.duration=2", "output.every=0",
                                         "checkpoint.every=0"])
    run = GrowingClusterRun(sc, comm)
    try:
        events = run.run(writers=False)
        return [list(e[:4]) for e in events], [r[:3] for r in run.servo.rows], run.skin_resolves
    finally:
        run.destroy()


def test_the_servo_shell_is_the_same_on_any_rank_count():
    """The external pressure's shell (collective force sums, extent and centre) on 2-3
    ranks, some owning one cell or none: the event history, the steps, the skin re-solves
    and the pressure held per step as on one rank, to round-off (before the contact's tie
    rule, alternating contact sets let round-off pick the member from the third step on)."""
    events, rows, resolves = _pressed(WORLD)
    s_events, s_rows, s_resolves = _serial(_pressed)
    assert events == s_events and resolves == s_resolves
    assert len(rows) == len(s_rows) and rows[-1][1] == 5.0
    r, s_r = np.array(rows), np.array(s_rows)
    assert np.array_equal(r[:, :2], s_r[:, :2])
    # the pressure held: a converged solve's (|F| <= 1e-5 nN), so within the solver
    # tolerance's reach, not bit for bit: 1.06e-9 relative at t = 2 h on 2 ranks on an
    # AMD EPYC host (below 1e-9 on the machine before); 1e-8 keeps a margin
    assert np.allclose(r, s_r, rtol=1e-8, atol=1e-12)

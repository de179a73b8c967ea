"""MPI tests (run by scripts/test under mpirun at 2 and 3 ranks; marked 'parallel')."""
import numpy as np
import pytest
from mpi4py import MPI

from hpccell.parallel import on_root
from hpccell.scene import SceneError, load_scene
from hpccell.simulation import CompressionRun

pytestmark = pytest.mark.parallel


def _curve(comm, overrides):
    run = CompressionRun(load_scene("compression", overrides), comm)
    try:
        recs = run.run(writers=False)
        return np.array([[r.strain, r.force, r.newton_its] for r in recs]), run.store.n_cells
    finally:
        run.destroy()


def test_compression_same_curve_on_all_ranks_as_on_one():
    world = MPI.COMM_WORLD
    assert world.size >= 2, "run me under mpirun -n 2 or 3"
    ov = ["loading.steps=10", "mesh.surface_level=2", "mesh.layers=2"]
    par, n_mine = _curve(world, ov)
    owners = world.allgather(n_mine)
    assert sorted(owners) == [0] * (world.size - 1) + [1]  # one rank owns the cell, the others nothing
    ser, _ = _curve(MPI.COMM_SELF, ov) if world.rank == 0 else (None, None)
    ser = world.bcast(ser, root=0)
    assert np.allclose(par[:, 0], ser[:, 0], rtol=0, atol=1e-14)
    assert np.allclose(par[:, 1], ser[:, 1], rtol=1e-7)
    assert np.array_equal(par[:, 2], ser[:, 2])


def test_scene_error_reaches_every_rank(tmp_path_factory):
    world = MPI.COMM_WORLD
    path = on_root(world, lambda: str(tmp_path_factory.mktemp("bad") / "bad.toml"))
    if world.rank == 0:
        open(path, "w").write("[material]\nmu = -1.0\n")
    world.Barrier()
    with pytest.raises(SceneError, match="material.mu"):
        on_root(world, load_scene, path)
    world.Barrier()  # every rank got here: nobody was left in a collective


def test_outputs_under_mpi_match_one_rank(tmp_path_factory):
    """Writers on several ranks (the ones without cells take part): the CSV equals the
    one-rank run and the ParaView step files hold the whole surface."""
    from hpccell.io.xdmf import read_step
    world = MPI.COMM_WORLD
    base = on_root(world, lambda: tmp_path_factory.mktemp("mpi_out"))
    sc = load_scene("compression", ["loading.steps=4", "output.every=2"])
    outs = {}
    for label, comm in (("par", world), ("ser", MPI.COMM_SELF if world.rank == 0 else None)):
        if comm is None:
            continue
        out = base / label
        if comm.rank == 0:
            out.mkdir(exist_ok=True)
        comm.Barrier()
        run = CompressionRun(sc, comm, out)
        try:
            run.run()
        finally:
            run.destroy()
        outs[label] = out
    world.Barrier()
    checks = None
    if world.rank == 0:  # read on rank 0, then every rank asserts (no rank left in a collective)
        par = np.loadtxt(outs["par"] / "compression.csv", delimiter=",", skiprows=1)
        ser = np.loadtxt(outs["ser"] / "compression.csv", delimiter=",", skiprows=1)
        last = read_step(outs["par"] / "paraview" / "cells_00002.h5")
        checks = (par.shape, ser.shape, bool(np.allclose(par, ser, rtol=1e-7)), last["geometry"].shape,
                  np.unique(last["cell/owner_rank"]).tolist())
    shape_par, shape_ser, same, geo, owners = world.bcast(checks, root=0)
    assert shape_par == shape_ser == (4, 3) and same
    assert geo == (42, 3) and len(owners) == 1 and 0 <= owners[0] < world.size


def test_two_cells_under_mpi_match_one_rank():
    from hpccell.twocells import TwoCellRun
    world = MPI.COMM_WORLD
    sc = load_scene("two_cells", ["loading.steps=6", "loading.duration=12.0", "output.every=0"])
    curves = {}
    for label, comm in (("par", world), ("ser", MPI.COMM_SELF if world.rank == 0 else None)):
        if comm is None:
            continue
        run = TwoCellRun(sc, comm)
        try:
            curves[label] = np.array([[r.contact, r.adhesion, r.newton_its] for r in run.run(writers=False)])
        finally:
            run.destroy()
    ser = world.bcast(curves.get("ser"), root=0)
    assert ser[:, 0].max() > 1.0
    assert np.allclose(curves["par"][:, :2], ser[:, :2], rtol=1e-7, atol=1e-9)
    assert np.array_equal(curves["par"][:, 2], ser[:, 2])


def test_alltoall_rows_is_the_pickled_alltoall():
    """parallel.alltoall_rows gives what concatenating mpi.alltoall of each destination's
    rows gives (by source rank, each source's rows in their order), with its counts,
    also where a rank sends nothing or to nobody."""
    from hpccell.parallel import alltoall_rows
    world = MPI.COMM_WORLD
    rng = np.random.default_rng(100 + world.rank)
    n = 0 if world.rank == 1 else 7 + 5 * world.rank  # rank 1 sends nothing
    rows = rng.integers(-50, 10 ** 12, size=(n, 3))
    dest = rng.integers(0, world.size, size=n)
    if world.rank == 0:
        dest[:] = np.where(dest == world.size - 1, 0, dest)  # rank 0 sends nothing to the last rank
    got, order, send, counts = alltoall_rows(world, rows, dest, with_plan=True)
    want = world.alltoall([rows[dest == q] for q in range(world.size)])
    assert np.array_equal(got, np.concatenate(want).reshape(-1, 3))
    assert counts.tolist() == [len(w) for w in want]
    assert send.tolist() == [int((dest == q).sum()) for q in range(world.size)]
    assert np.array_equal(rows[order], np.concatenate([rows[dest == q] for q in range(world.size)]))
    assert got.dtype == np.int64


def test_assembled_matrix_and_block_operator_agree_across_ranks():
    """Random local blocks over own and ghost nodes on every rank (the ghost rows are what
    a rank's pairs add to other ranks' nodes): the matrix assembled by the owners
    (OwnerMatrix: ghost rows sent to their owners) and the block operator (products with
    the ghost exchange, no assembly) multiply alike, and twice the same values give the
    same matrix bit for bit."""
    from hpccell import assembly as asm
    from hpccell.cellpc import BlockOperator
    from hpccell.halo import GhostExchange
    from hpccell.petsc import Layout, OwnerMatrix
    world = MPI.COMM_WORLD
    assert world.size >= 2, "run me under mpirun -n 2 or 3"
    rng = np.random.default_rng(17 + world.rank)
    n_own = 6 + world.rank
    layout = Layout(world, n_own)
    others = np.setdiff1d(np.arange(layout.n_global), np.arange(layout.start, layout.start + n_own))
    ghosts = np.sort(rng.choice(others, size=min(4, len(others)), replace=False))
    n = n_own + len(ghosts)
    el = np.array([rng.choice(n, size=3, replace=False) for _ in range(10)])
    pat, _ = asm.union(n, [el])
    vals = rng.standard_normal((pat.nnz, 3, 3))
    col_map = np.concatenate([layout.start + np.arange(n_own), ghosts])
    A = OwnerMatrix(layout, pat, col_map)
    ex = GhostExchange(layout, ghosts)
    try:
        A.fill(vals)
        x, y = A.mat.createVecs()
        x.getArray()[:] = rng.standard_normal(3 * n_own)
        y2 = y.duplicate()
        A.mat.mult(x, y)
        op = BlockOperator(n_own, ex)
        op.set(pat, vals)
        op.mult(x, y2)
        d = y2.copy()
        d.axpy(-1.0, y)
        assert d.norm() <= 1e-12 * max(y.norm(), 1.0)
        first = A.mat.getValuesCSR()[2].copy()
        A.fill(vals)
        assert np.array_equal(A.mat.getValuesCSR()[2], first)
        for v in (x, y, y2, d):
            v.destroy()
    finally:
        ex.destroy()
        A.destroy()

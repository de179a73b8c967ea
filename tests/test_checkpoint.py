"""Checkpoints (hpccell/checkpoint/): round trip of packs and run metadata, the atomic
write and rotation, the validity checks (CRC, truncation, interrupted write, newer schema),
latest, export and info; under MPI (marked 'parallel', run at 2 and 3 ranks) a
distributed write read back with another distribution, identical to a serial write."""
import os

import h5py
import numpy as np
import pytest

from hpccell import checkpoint as ck
from hpccell.mesh import ellipsoid_mesh


def make_packs(n=6, seed=0):
    """n coarse cells (43 nodes) with perturbed positions; odd cells have no x_last, cell
    ids are not in list order, one cell lacks the 'top' set, one has an extra set."""
    rng = np.random.default_rng(seed)
    packs = []
    for i in range(n):
        m = ellipsoid_mesh((2.8, 2.8, 2.8), 1, 1, centre=(6.0 * i, 0.5 * i, 0.0))
        x = m.nodes + rng.normal(0.0, 0.1, m.nodes.shape)
        sets = {k: v.copy() for k, v in m.node_sets.items()}
        if i == 1:
            del sets["top"]
        if i == 2:
            sets["contact"] = np.array([3, 5, 7], np.int64)
        packs.append({"id": (7 * i + 3) % 17, "X": m.nodes.copy(), "x": x,
                      "x_last": None if i % 2 else x - rng.normal(0.0, 0.01, x.shape),
                      "tets": m.tets.copy(), "tris": m.tris.copy(), "sets": sets, "age": 1.5 * i + 0.1,
                      "g": 1.0 + 0.01 * i, "phase": i % 3, "lam": 40.3, "mu": 4.48 + i,
                      "parent": -1 if i == 0 else (7 * (i - 1) + 3) % 17, "birth_time": 0.25 * i})
    return packs


def make_meta(step=12):
    return {"time": 3.75, "step": step, "dt": 0.05, "tick": 7, "seed": 42, "next_id": 17, "n_divisions": 5,
            "n_deaths": 0, "dt_last": None, "converged": True, "scene": '[scene]\nname = "cluster"\nkind = "cluster"\n',
            "code_version": "0.1.0-test", "lineage": np.array([[0, -1, 0.0, np.nan], [3, 0, 1.5, np.nan]]),
            "events": [[1.5, "divide", 0, [3, 10]], [2.0, "die", 4, []]], "series_rows": 75,
            "counts": {"growing": 5, "dead": 0}, "pair": (1, 2.5), "flags": np.array([True, False]),
            "big": "x" * 40000, "np_scalar": np.float64(2.5), "np_int": np.int32(-3), "empty": np.zeros((0, 3)),
            "zero_d": np.array(1.5)}


def assert_pack_equal(got, want):
    w = ck.normalise_pack(want)
    assert got.keys() == w.keys()
    for k in ("X", "x", "tets", "tris"):
        assert got[k].dtype == w[k].dtype and np.array_equal(got[k], w[k]), k
    if w["x_last"] is None:
        assert got["x_last"] is None
    else:
        assert np.array_equal(got["x_last"], w["x_last"])
    assert got["sets"].keys() == w["sets"].keys()
    for k in w["sets"]:
        assert got["sets"][k].dtype == np.int64 and np.array_equal(got["sets"][k], w["sets"][k])
    for k in ("id", "age", "g", "phase", "lam", "mu", "parent", "birth_time"):
        assert got[k] == w[k] and type(got[k]) is type(w[k]), k


def assert_meta_equal(got, meta):
    for k, v in meta.items():
        g = got[k]
        if isinstance(v, np.ndarray):
            assert isinstance(g, np.ndarray) and g.dtype == v.dtype and g.shape == v.shape
            assert np.array_equal(g, v, equal_nan=v.dtype.kind == "f"), k
        elif isinstance(v, tuple):
            assert g == list(v)
        elif isinstance(v, np.generic):
            assert g == v.item() and type(g) is type(v.item())
        else:
            assert g == v and type(g) is type(v), k


def datasets(path) -> dict:
    """Every dataset's bytes and every attribute except the two that name the writer."""
    out = {}
    with h5py.File(path, "r") as f:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                out[name] = (obj.dtype.str, obj.shape, obj[()].tobytes() if obj.size else b"")
            for k, v in obj.attrs.items():
                out[f"{name}@{k}"] = np.asarray(v).tobytes() if not isinstance(v, str) else v
        visit("/", f)
        f.visititems(visit)
    for k in ("/@n_ranks_written", "/@created_utc"):
        out.pop(k)
    return out


def flip_middle(path, dataset="nodes/x") -> int:
    """Flip bytes in the middle of a dataset on disk; returns the id of the cell hit."""
    with h5py.File(path, "r") as f:
        d = f[dataset]
        off, nbytes = d.id.get_offset(), d.id.get_storage_size()
        row = (nbytes // 2) // (d.dtype.itemsize * int(np.prod(d.shape[1:])))
        cell = int(f["cells/id"][np.searchsorted(f["cells/node_ptr"][...], row, side="right") - 1])
    with open(path, "r+b") as fh:
        fh.seek(off + nbytes // 2)
        b = fh.read(4)
        fh.seek(off + nbytes // 2)
        fh.write(bytes(x ^ 0x5A for x in b))
    return cell


# -- serial --------------------------------------------------------------------------------
def test_round_trip_packs_and_meta(tmp_path):
    packs, meta = make_packs(), make_meta()
    p = ck.write(tmp_path / "ck", None, 12, meta, packs)
    assert p == tmp_path / "ck" / "ckpt_00000012.h5" and p.is_file()
    got = ck.read_meta(p)
    assert_meta_equal(got, meta)
    assert got["schema_version"] == ck.SCHEMA_VERSION and got["n_ranks_written"] == 1
    assert got["code_version"] == "0.1.0-test" and got["n_cells"] == len(packs)
    ids = sorted(q["id"] for q in packs)
    assert np.array_equal(got["cell_id"], ids)
    by_id = {q["id"]: q for q in packs}
    for i, cid in enumerate(ids):
        x = by_id[cid]["x"]
        c = x.mean(axis=0)
        assert np.array_equal(got["centroid"][i], c)
        assert got["radius"][i] == np.sqrt(((x - c) ** 2).sum(axis=1).max())
        assert got["n_nodes"][i] == 43
    want = [packs[3]["id"], packs[0]["id"], packs[1]["id"], packs[3]["id"]]  # any order, a duplicate
    cells = ck.read_cells(p, None, want)
    assert [c["id"] for c in cells] == want
    for c in cells:
        assert_pack_equal(c, by_id[c["id"]])
    assert cells[0]["x"] is not cells[3]["x"]  # duplicates are copies
    assert [c["x_last"] is None for c in cells] == [True, False, True, True]
    assert "top" not in cells[2]["sets"] and "top" in cells[1]["sets"]
    assert ck.validate(p) == (True, f"{p}: valid (schema 1, step 12, 6 cells)")


def test_defaults_and_meta_without_step(tmp_path):
    packs = make_packs(2)
    for q in packs:
        del q["parent"], q["birth_time"]
    p = ck.write(tmp_path, None, 5, {"time": 1.0}, packs)
    got = ck.read_meta(p)
    from hpccell import __version__
    assert got["step"] == 5 and got["code_version"] == __version__
    cells = ck.read_cells(p, None, [q["id"] for q in packs])
    assert [(c["parent"], c["birth_time"]) for c in cells] == [(-1, 0.0), (-1, 0.0)]


def test_rank_independent_content_and_pack_order(tmp_path):
    packs = make_packs()
    a = ck.write(tmp_path / "a", None, 1, make_meta(1), packs)
    b = ck.write(tmp_path / "b", None, 1, make_meta(1), packs[::-1])
    assert datasets(a) == datasets(b)
    packs[2]["x"][5, 1] += 1e-12  # and the comparison sees a one-ulp-scale change
    c = ck.write(tmp_path / "c", None, 1, make_meta(1), packs)
    assert datasets(a) != datasets(c)


def test_bad_input_is_refused(tmp_path):
    packs = make_packs(3)
    with pytest.raises(ValueError, match="given twice"):
        ck.write(tmp_path, None, 1, {}, packs + [packs[0]])
    bad = dict(packs[0], tets=packs[0]["tets"] + 100)
    with pytest.raises(ValueError, match="out of range"):
        ck.write(tmp_path, None, 1, {}, [bad])
    with pytest.raises(ValueError, match="unknown pack key"):
        ck.write(tmp_path, None, 1, {}, [dict(packs[0], colour=1)])
    with pytest.raises(ValueError, match="reserved"):
        ck.write(tmp_path, None, 1, {"cell_id": 1}, packs)
    with pytest.raises(ValueError, match="differs from the step"):
        ck.write(tmp_path, None, 1, {"step": 2}, packs)
    with pytest.raises(TypeError, match="unsupported type"):
        ck.write(tmp_path, None, 1, {"obj": object()}, packs)
    with pytest.raises(TypeError, match="dtype"):
        ck.write(tmp_path, None, 1, {"s": np.array(["a"])}, packs)
    assert not list(tmp_path.glob("*.h5")) and not list(tmp_path.glob(".*"))


def test_atomic_write_keeps_the_newest(tmp_path):
    packs = make_packs(2)
    (tmp_path / ".ckpt_00000099.h5.tmp").write_bytes(b"partial")  # left by a crashed run
    for step in range(1, 6):
        ck.write(tmp_path, None, step, {"time": 0.1 * step}, packs, keep=3)
    names = sorted(os.listdir(tmp_path))
    assert names == ["ckpt_00000003.h5", "ckpt_00000004.h5", "ckpt_00000005.h5"]
    assert ck.latest(tmp_path) == tmp_path / "ckpt_00000005.h5"
    (tmp_path / ".ckpt_00000002.h5.tmp").write_bytes(b"partial")
    ck.write(tmp_path, None, 6, {}, packs, keep=None)
    assert len(list(tmp_path.glob("ckpt_*.h5"))) == 4 and not list(tmp_path.glob(".*"))
    assert ck.latest(tmp_path / "nothing") is None


def test_crash_during_write_leaves_the_previous(tmp_path, monkeypatch, capsys):
    packs = make_packs(3)
    good = ck.write(tmp_path, None, 1, {"time": 1.0}, packs)
    from hpccell.checkpoint import writer
    real = writer._write_body

    def crash(f, *args):
        real(f, *args)
        raise RuntimeError("node failure")
    monkeypatch.setattr(writer, "_write_body", crash)
    with pytest.raises(RuntimeError, match="node failure"):
        ck.write(tmp_path, None, 2, {"time": 2.0}, packs)
    assert not (tmp_path / "ckpt_00000002.h5").exists()
    tmp = tmp_path / ".ckpt_00000002.h5.tmp"
    assert tmp.exists()  # only the temporary file is partial ...
    with h5py.File(tmp, "r") as f:
        assert "complete" not in f.attrs
    assert ck.latest(tmp_path) == good and ck.validate(good)[0]  # ... and ignored
    os.replace(tmp, tmp_path / "ckpt_00000002.h5")  # were it renamed, it would be refused
    with pytest.raises(ck.CheckpointError, match="incomplete"):
        ck.read_meta(tmp_path / "ckpt_00000002.h5")
    assert ck.latest(tmp_path) == good
    assert "ckpt_00000002.h5: incomplete" in capsys.readouterr().err


def test_latest_skips_corrupted_and_truncated(tmp_path, capsys):
    packs = make_packs()
    paths = [ck.write(tmp_path, None, s, {"time": float(s)}, packs, keep=None) for s in (1, 2, 3)]
    hit = flip_middle(paths[2])
    ok, why = ck.validate(paths[2])
    assert not ok and f"cell {hit}: CRC mismatch" in why and str(paths[2]) in why
    assert ck.read_meta(paths[2])["n_cells"] == 6  # metadata itself is intact
    with pytest.raises(ck.CheckpointError, match=f"ckpt_00000003.h5: cell {hit}: CRC mismatch"):
        ck.read_cells(paths[2], None, [hit])
    others = [q["id"] for q in packs if q["id"] != hit]
    assert len(ck.read_cells(paths[2], None, others)) == 5  # the undamaged cells still read
    size = paths[1].stat().st_size
    with open(paths[1], "r+b") as fh:
        fh.truncate(size // 2)
    ok, why = ck.validate(paths[1])
    assert not ok and "truncated" in why
    with pytest.raises(ck.CheckpointError, match="ckpt_00000002.h5: not a readable HDF5 file, or truncated"):
        ck.read_meta(paths[1])
    capsys.readouterr()
    assert ck.latest(tmp_path) == paths[0]
    err = capsys.readouterr().err
    assert "skipping" in err and "CRC mismatch" in err and "truncated" in err


def test_refusals(tmp_path):
    packs = make_packs(2)
    p = ck.write(tmp_path, None, 1, {"time": 1.0}, packs)
    with h5py.File(p, "r+") as f:
        f.attrs["schema_version"] = ck.SCHEMA_VERSION + 1
    with pytest.raises(ck.CheckpointError) as e:
        ck.read_meta(p)
    assert str(e.value) == f"{p}: written by a newer hpccell, schema 2 > 1; upgrade hpccell"
    with pytest.raises(ck.CheckpointError, match="upgrade hpccell"):
        ck.read_cells(p, None, [packs[0]["id"]])
    p = ck.write(tmp_path, None, 2, {"time": 1.0}, packs)
    with h5py.File(p, "r+") as f:
        del f.attrs["complete"]
    with pytest.raises(ck.CheckpointError, match="incomplete"):
        ck.read_cells(p, None, [])
    p = ck.write(tmp_path, None, 3, {"time": 1.0}, packs)
    with h5py.File(p, "r+") as f:
        f["run"].attrs["time"] = 1.5
    with pytest.raises(ck.CheckpointError, match="metadata CRC mismatch"):
        ck.read_meta(p)
    p = ck.write(tmp_path, None, 4, {"time": 1.0}, packs)
    with h5py.File(p, "r+") as f:
        f["cells/radius"][0] = 9.0
    with pytest.raises(ck.CheckpointError, match="index CRC mismatch"):
        ck.read_meta(p)
    junk = tmp_path / "ckpt_00000005.h5"
    junk.write_bytes(b"not hdf5 at all" * 100)
    with pytest.raises(ck.CheckpointError, match="ckpt_00000005.h5: not a readable HDF5 file"):
        ck.read_meta(junk)
    assert not ck.validate(junk)[0]
    with pytest.raises(ck.CheckpointError, match="no cell"):
        ck.read_cells(ck.write(tmp_path, None, 6, {}, packs), None, [999])


def test_export_npz(tmp_path):
    packs = make_packs()
    p = ck.write(tmp_path, None, 1, {}, packs)
    ck.export_npz(p, tmp_path / "x.npz")
    z = np.load(tmp_path / "x.npz")
    order = sorted(range(len(packs)), key=lambda i: packs[i]["id"])
    assert np.array_equal(z["cell_id"], [packs[i]["id"] for i in order])
    assert np.array_equal(z["node_offset"], 43 * np.arange(len(packs) + 1))
    assert np.array_equal(z["x"], np.concatenate([packs[i]["x"] for i in order]))
    for k in ("age", "g", "phase"):
        assert np.array_equal(z[k], [packs[i][k] for i in order])
    flip_middle(p)
    with pytest.raises(ck.CheckpointError, match="CRC mismatch"):
        ck.export_npz(p, tmp_path / "y.npz")


def test_info(tmp_path):
    p = ck.write(tmp_path, None, 12, make_meta(), make_packs())
    text = ck.info(p)
    for want in (str(p), "valid:         yes", "schema:        1", "0.1.0-test", "time:          3.75",
                 "step:          12", "cells:         6", "1 rank(s)", "scene:         cluster",
                 "created (UTC): 20"):
        assert want in text, want
    flip_middle(p)
    assert "valid:         NO: " in ck.info(p) and "CRC mismatch" in ck.info(p)
    q = tmp_path / "ckpt_00000013.h5"
    q.write_bytes(b"\0" * 64)
    assert "NO:" in ck.info(q)


def test_empty_checkpoint(tmp_path):
    p = ck.write(tmp_path, None, 0, {"time": 0.0}, [])
    m = ck.read_meta(p)
    assert m["n_cells"] == 0 and m["cell_id"].shape == (0,) and m["centroid"].shape == (0, 3)
    assert ck.read_cells(p, None, []) == [] and ck.validate(p)[0]


# -- MPI -----------------------------------------------------------------------------------
@pytest.fixture
def shared_dir():
    """One temporary directory for all ranks (rank 0 makes and removes it)."""
    import shutil
    import tempfile
    from pathlib import Path

    from mpi4py import MPI
    comm = MPI.COMM_WORLD
    d = Path(comm.bcast(tempfile.mkdtemp(prefix="hpccell-ckpt-") if comm.rank == 0 else None, root=0))
    yield d
    comm.Barrier()
    if comm.rank == 0:
        shutil.rmtree(d, ignore_errors=True)


@pytest.mark.parallel
def test_parallel_h5py_is_used():
    from mpi4py import MPI
    if MPI.COMM_WORLD.size == 1:
        pytest.skip("run under mpirun")
    assert h5py.get_config().mpi, "h5py is not the MPI build under mpirun: checkpoints fall back to rank 0"
    assert ck.parallel_io(MPI.COMM_WORLD)


@pytest.mark.parallel
def test_distributed_write_read_matches_serial(shared_dir):
    from mpi4py import MPI
    comm = MPI.COMM_WORLD
    d = shared_dir
    packs = make_packs(7, seed=3)  # the same cells on every rank
    owner = [0 if i % 2 == 0 else comm.size - 1 for i in range(len(packs))]  # rank 1 of 3 owns nothing
    mine = [q for q, o in zip(packs, owner) if o == comm.rank]
    if comm.size == 3:
        assert comm.allgather(len(mine))[1] == 0
    p = ck.write(d / "par", comm, 4, make_meta(4), mine)
    assert p == d / "par" / "ckpt_00000004.h5"
    m = ck.read_meta(p, comm)
    assert m["n_ranks_written"] == comm.size and m["n_cells"] == 7
    assert_meta_equal(m, make_meta(4))
    by_id = {q["id"]: q for q in packs}
    ids = sorted(by_id)
    want = [i for k, i in enumerate(ids) if (k + 1) % comm.size == comm.rank][::-1]  # another distribution
    if comm.rank == comm.size - 1:
        want = want + ids[:1]  # and one cell read by two ranks
    got = ck.read_cells(p, comm, want)
    assert [g["id"] for g in got] == want
    for g in got:
        assert_pack_equal(g, by_id[g["id"]])
    assert sum(comm.allgather(len(got))) == 8
    assert ck.validate(p, comm)[0] and ck.latest(d / "par", comm) == p
    ser = ck.write(d / "ser", MPI.COMM_SELF, 4, make_meta(4), packs) if comm.rank == 0 else None
    if comm.rank == 0:
        assert datasets(p) == datasets(ser)
    comm.Barrier()


@pytest.mark.parallel
def test_distributed_errors_reach_every_rank(shared_dir):
    from mpi4py import MPI
    comm = MPI.COMM_WORLD
    d = shared_dir
    packs = make_packs(5)
    mine = [q for i, q in enumerate(packs) if i % comm.size == comm.rank]
    with pytest.raises(ValueError, match="given twice"):  # a cell on two ranks
        ck.write(d, comm, 1, {}, mine + ([packs[0]] if comm.rank == comm.size - 1 else []))
    first = ck.write(d, comm, 1, {"time": 1.0}, mine)
    second = ck.write(d, comm, 2, {"time": 2.0}, mine)
    hit = flip_middle(second) if comm.rank == 0 else None
    hit = comm.bcast(hit, root=0)
    ids = [q["id"] for q in packs]
    with pytest.raises(ck.CheckpointError, match=f"cell {hit}: CRC mismatch"):
        ck.read_cells(second, comm, ids if comm.rank == 0 else [])  # only rank 0 reads the bad cell
    assert ck.latest(d, comm) == first
    assert not ck.validate(second, comm)[0]


@pytest.mark.parallel
def test_fallback_without_parallel_h5py(shared_dir, monkeypatch):
    """h5py without MPI: rank 0 gathers and writes alone, readers open independently."""
    from mpi4py import MPI
    comm = MPI.COMM_WORLD
    packs = make_packs(5, seed=1)
    mine = [q for i, q in enumerate(packs) if i % comm.size == comm.rank]
    par = ck.write(shared_dir / "par", comm, 3, make_meta(3), mine)
    monkeypatch.setattr(ck, "parallel_io", lambda comm: False)
    p = ck.write(shared_dir / "gather", comm, 3, make_meta(3), mine)
    assert ck.read_meta(p, comm)["n_ranks_written"] == comm.size
    ids = sorted(q["id"] for q in packs)[comm.rank::comm.size][::-1]
    by_id = {q["id"]: q for q in packs}
    for g in ck.read_cells(p, comm, ids):
        assert_pack_equal(g, by_id[g["id"]])
    if comm.rank == 0:
        assert datasets(p) == datasets(par)

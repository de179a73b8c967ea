#!/usr/bin/env python3
"""Checkpoint I/O: file size and write/read wall time of N synthetic coarse cells on 1 and 2 ranks.

    .venv/bin/python scripts/bench_io.py --json docs/data/bench_io.json

Cells are ``ellipsoid_mesh((2.8, 2.8, 2.8), 1, 1)`` (43 nodes, 80 tets, 80 surface
triangles, 4 node sets) on a cubic lattice of spacing 6 µm, positions perturbed, every
cell with x_last. Cell ids are a random permutation of the lattice sites and each rank
owns a slab of the lattice, so a rank's cells are scattered over the file (as the ids of
a partitioned, growing cluster are). Per cell count and rank count, under ``mpirun -n P``:
``checkpoint.write`` (keep=1) and ``checkpoint.read_cells`` of every rank's own cells
(best of --repeats, barrier to barrier, the slowest rank), and serial ``validate`` (rank 0,
every CRC). The file sits in --dir (default: a temporary directory); reads come from the
page cache right after the write, so the times are the software path, not the disk.
Ranks yield the CPU when idle (Open MPI's mpi_yield_when_idle) unless --busy-wait.
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))


def synthetic_cells(n: int, seed: int = 0):
    """(packs of all n cells, lattice slab coordinate per cell) - the same on every rank."""
    from hpccell.mesh import ellipsoid_mesh
    m = ellipsoid_mesh((2.8, 2.8, 2.8), 1, 1)
    rng = np.random.default_rng(seed)
    side = int(np.ceil(n ** (1 / 3)))
    ijk = np.stack(np.unravel_index(np.arange(n), (side, side, side)), axis=1)
    ids = rng.permutation(n)
    packs = []
    for c in range(n):
        X = m.nodes + 6.0 * ijk[c]
        x = X + rng.normal(0.0, 0.05, X.shape)
        packs.append({"id": int(ids[c]), "X": X, "x": x, "x_last": x - 1e-3, "tets": m.tets, "tris": m.tris,
                      "sets": m.node_sets, "age": float(rng.uniform(0, 12)), "g": 1.1, "phase": 0, "lam": 40.3,
                      "mu": 4.48, "parent": -1, "birth_time": 0.0})
    return packs, ijk[:, 0] / side


def worker(a):
    from mpi4py import MPI
    from hpccell import checkpoint as ck
    comm = MPI.COMM_WORLD
    rows = []
    for n in a.cells:
        packs, slab = synthetic_cells(n)
        mine = [p for p, s in zip(packs, slab) if min(int(s * comm.size), comm.size - 1) == comm.rank]
        ids = [p["id"] for p in mine]
        meta = {"time": 1.0, "step": 1, "lineage": np.zeros((n, 4)), "events": [[0.5, "divide", 0, [1, 2]]] * 10}
        d = Path(a.dir) / f"n{n}_p{comm.size}"
        tw, tr = [], []
        for _ in range(a.repeats):
            comm.Barrier()
            t = time.perf_counter()
            path = ck.write(d, comm, 1, meta, mine, keep=1)
            comm.Barrier()
            tw.append(comm.allreduce(time.perf_counter() - t, op=MPI.MAX))
            comm.Barrier()
            t = time.perf_counter()
            got = ck.read_cells(path, comm, ids)
            comm.Barrier()
            tr.append(comm.allreduce(time.perf_counter() - t, op=MPI.MAX))
            assert len(got) == len(ids) and all(np.array_equal(g["x"], p["x"]) for g, p in zip(got, mine))
        tv = None
        if comm.rank == 0:
            t = time.perf_counter()
            ok, why = ck.validate(path)
            tv = time.perf_counter() - t
            assert ok, why
        size = path.stat().st_size if comm.rank == 0 else 0
        rows.append({"cells": n, "ranks": comm.size, "parallel_io": ck.parallel_io(comm), "bytes": size,
                     "bytes_per_1000_cells": size * 1000 / n, "write_s": min(tw), "read_s": min(tr),
                     "write_all_s": tw, "read_all_s": tr, "validate_serial_s": tv,
                     "cells_per_rank": comm.allgather(len(mine))})
    if comm.rank == 0:
        Path(a.worker).write_text(json.dumps(rows))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", type=int, nargs="+", default=[1000, 5000])
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dir", help="where the checkpoints go (default: a temporary directory, removed)")
    ap.add_argument("--timeout", type=int, default=600, help="seconds per rank count")
    ap.add_argument("--busy-wait", action="store_true",
                    help="leave Open MPI's busy polling on (default: mpi_yield_when_idle, for machines shared with "
                         "other jobs, where a spinning rank takes the core its partner needs)")
    ap.add_argument("--json")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        return worker(a)
    sys.path.insert(0, str(HERE))
    from _benchlib import machine, mpirun_cmd, mpirun_env
    own_dir = a.dir is None
    base = Path(a.dir or tempfile.mkdtemp(prefix="bench_io-"))
    base.mkdir(parents=True, exist_ok=True)
    rows, load = [], list(os.getloadavg())  # other jobs on the machine share its cores
    try:
        for p in a.ranks:
            with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
                tmp = f.name
            yld = [] if a.busy_wait else ["--mca", "mpi_yield_when_idle", "1"]
            cmd = mpirun_cmd(p) + yld + [sys.executable, str(Path(__file__).resolve()), "--worker", tmp,
                                         "--dir", str(base), "--repeats", str(a.repeats),
                                         "--cells", *map(str, a.cells)]
            subprocess.run(cmd, env=mpirun_env(), check=True, timeout=a.timeout)
            rows += json.loads(Path(tmp).read_text())
            os.unlink(tmp)
    finally:
        if own_dir:
            shutil.rmtree(base, ignore_errors=True)
    print(f"\n{os.cpu_count()} CPUs, load average {load[0]:.2f} before, {os.getloadavg()[0]:.2f} after")
    print("| cells | ranks | mpio | file MB | MB per 1,000 cells | write s | read s | write MB/s | "
          "validate (serial) s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in sorted(rows, key=lambda r: (r["cells"], r["ranks"])):
        print(f"| {r['cells']:,} | {r['ranks']} | {'yes' if r['parallel_io'] else 'no'} | {r['bytes'] / 1e6:.2f} "
              f"| {r['bytes_per_1000_cells'] / 1e6:.3f} | {r['write_s']:.3f} | {r['read_s']:.3f} "
              f"| {r['bytes'] / 1e6 / r['write_s']:.0f} | {r['validate_serial_s']:.3f} |")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps({"machine": machine(load[0]), "repeats": a.repeats, "rows": rows},
                                           indent=2) + "\n")


if __name__ == "__main__":
    main()

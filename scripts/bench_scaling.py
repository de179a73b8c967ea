#!/usr/bin/env python3
"""Strong scaling of one fixed cluster: the lattice scene with n³ coarse cells in contact
and adhesion, the same Newton iterations on 1 and 2 ranks (and 4, oversubscribed on this
2-core machine, reported apart: not a scaling measurement there).

    .venv/bin/python scripts/bench_scaling.py --json docs/data/bench_scaling.json

Each rank count runs as ``mpirun -n P python bench_scaling.py --worker``: one step of the
lattice scene (growth already under way, so every face is pressed) capped at --its
Newton iterations (the cost of an iteration is the point, not convergence). Times per
phase are PETSc log events (max over ranks): SNESSolve, Residual, Energy, Assembly, the
linear solver (KSPSolve + PCSetUp), HaloExchange, ContactSearch + PatternRebuild; the
parallel efficiency is T₁ / (P·T_P) per Newton iteration; load imbalance is max/mean
DOFs per rank; halo bytes are the ghost positions a rank receives per Newton iteration
(max over ranks).
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
EVENTS = ("SNESSolve", "Residual", "Energy", "Assembly", "KSPSolve", "PCSetUp", "HaloExchange", "ContactSearch",
          "PatternRebuild", "Migration")


def worker(a):
    import petsc4py
    petsc4py.init([sys.argv[0], "-snes_max_it", str(a.its)] + a.petsc.split())
    from mpi4py import MPI
    from petsc4py import PETSc
    from hpccell.lattice import LatticeRun
    from hpccell.scene import load_scene
    from hpccell.simulation import StepFailure
    comm = MPI.COMM_WORLD
    PETSc.Log.begin()
    sc = load_scene("lattice", [f"lattice.n={a.n}", "loading.steps=1", f"loading.duration={a.dt}",
                                "loading.max_cuts=0", "output.every=0", f"growth.duration={a.dt * 4}"])
    t0 = time.perf_counter()
    run = LatticeRun(sc, comm)
    setup = time.perf_counter() - t0
    ev0 = {k: PETSc.Log.Event(k).getPerfInfo()["time"] for k in EVENTS}
    t0 = time.perf_counter()
    try:
        run.run(writers=False)
    except StepFailure:
        pass  # capped iterations: the step "fails" by design
    wall = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    its = int(run.solver.snes.getIterationNumber())
    ev = {k: comm.allreduce(PETSc.Log.Event(k).getPerfInfo()["time"] - ev0[k], op=MPI.MAX) for k in EVENTS}
    dofs = comm.allgather(3 * run.store.n_nodes)
    ex = run.exchange
    halo_bytes = comm.allreduce((ex.bytes_forward * ex.n_forward) if ex is not None else 0, op=MPI.MAX)
    halo_cells = comm.allreduce(run.halo.n_cells, op=MPI.MAX)
    row = {"ranks": comm.size, "cells": run.n_cells_total, "dofs": sum(dofs), "newton_its": its, "setup_s": setup,
           "wall_s": wall, "per_newton_it_s": ev["SNESSolve"] / max(1, its), "events_s": ev,
           "imbalance": max(dofs) / (sum(dofs) / comm.size), "halo_cells_max": halo_cells,
           "halo_bytes_per_newton_it_max": halo_bytes / max(1, its), "list_builds": run.list_builds}
    run.destroy()
    if comm.rank == 0:
        Path(a.worker).write_text(json.dumps(row))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=10, help="cells per lattice side (10: 1,000 cells)")
    ap.add_argument("--its", type=int, default=3, help="Newton iterations measured")
    ap.add_argument("--dt", type=float, default=1.0, help="step length (h)")
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--oversubscribed", type=int, nargs="*", default=[4])
    ap.add_argument("--timeout", type=int, default=3000)
    ap.add_argument("--bind", default="none", help="mpirun --bind-to (core on a cluster)")
    ap.add_argument("--petsc", default="", help="PETSc options for the runs (one string)")
    ap.add_argument("--json")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        return worker(a)
    sys.path.insert(0, str(HERE))
    from _benchlib import mpirun_cmd, mpirun_env
    env = mpirun_env()
    rows = []
    for p in a.ranks + a.oversubscribed:
        with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
            tmp = f.name
        cmd = mpirun_cmd(p, a.bind if p not in a.oversubscribed else "none") + [
               sys.executable, str(Path(__file__).resolve()),
               "--worker", tmp, "--n", str(a.n), "--its", str(a.its), "--dt", str(a.dt), f"--petsc={a.petsc}"]
        subprocess.run(cmd, env=env, check=True, timeout=a.timeout)
        row = json.loads(Path(tmp).read_text())
        os.unlink(tmp)
        row["oversubscribed"] = p in a.oversubscribed
        rows.append(row)
        print(f"{p} rank(s): {row['per_newton_it_s']:.3f} s per Newton iteration", flush=True)
    t1 = next((r["per_newton_it_s"] for r in rows if r["ranks"] == 1), None)
    for r in rows:
        r["efficiency"] = t1 / (r["ranks"] * r["per_newton_it_s"]) if t1 else None
    print("\n| ranks | cells | DOFs | s per Newton it | efficiency | linear solve | assembly | residual+energy "
          "| halo exchange | search | imbalance | halo cells | halo kB per it |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        e, n = r["events_s"], max(1, r["newton_its"])
        tag = " (oversubscribed)" if r["oversubscribed"] else ""
        print(f"| {r['ranks']}{tag} | {r['cells']:,} | {r['dofs']:,} | {r['per_newton_it_s']:.3f} | "
              f"{100 * r['efficiency']:.0f} % | {(e['KSPSolve'] + e['PCSetUp']) / n:.3f} | {e['Assembly'] / n:.3f} | "
              f"{(e['Residual'] + e['Energy']) / n:.3f} | {e['HaloExchange'] / n:.4f} | "
              f"{e['ContactSearch'] + e['PatternRebuild']:.2f} | {r['imbalance']:.3f} | {r['halo_cells_max']} | "
              f"{r['halo_bytes_per_newton_it_max'] / 1e3:.1f} |")
    if a.json:
        sys.path.insert(0, str(HERE))
        from _benchlib import git_commit
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps({"commit": git_commit(), "n": a.n, "its": a.its, "petsc": a.petsc,
                                            "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()

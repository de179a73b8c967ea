#!/usr/bin/env python3
"""Cost of contact per Newton iteration and per neighbour search on lattices of coarse
cells in contact, one rank.

    .venv/bin/python scripts/bench_contact.py --json docs/data/bench_contact.json

Cells (s=1, r=1: 43 nodes) on a cubic lattice with spacing 0.98 of their diameter, so
every neighbour pair overlaps slightly and the first Newton iterations carry contact on
every face; adhesion on (the two_cells scene's constants). Each lattice takes one step
with at most --its Newton iterations (convergence is not the point: the cost of an
iteration is). Times come from PETSc log events: ContactSearch (Verlet list + narrow
phase), PatternRebuild, Residual, Energy, Assembly (tangent + setValuesCSR) and the
linear solver (KSPSolve + PCSetUp); the shares are of SNESSolve + search.
"""
import argparse
import itertools

import numpy as np
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import petsc4py  # noqa: E402

petsc4py.init([sys.argv[0]])
from mpi4py import MPI  # noqa: E402
from petsc4py import PETSc  # noqa: E402

from hpccell import mesh as M  # noqa: E402
from hpccell.scene import load_scene  # noqa: E402
from hpccell.simulation import StepFailure  # noqa: E402
from hpccell.twocells import TwoCellRun  # noqa: E402
from _benchlib import git_commit  # noqa: E402

EVENTS = ("ContactSearch", "PatternRebuild", "Residual", "Energy", "Assembly", "KSPSolve", "PCSetUp", "SNESSolve")


def event_times():
    out = {}
    for name in EVENTS:
        info = PETSc.Log.Event(name).getPerfInfo()
        out[name] = float(info["time"])
    return out


def lattice(side, spacing_factor, sc):
    R = sc.semi_axes()[0]
    base = M.ellipsoid_mesh((R, R, R), 1, 1)
    return [M.Mesh(base.nodes + 2 * R * spacing_factor * np.array(i, float), base.tets, base.tris, base.node_sets)
            for i in itertools.product(range(side), repeat=3)]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sides", type=int, nargs="+", default=[2, 4, 8, 16], help="cells per lattice side")
    ap.add_argument("--its", type=int, default=3, help="Newton iterations per lattice")
    ap.add_argument("--spacing", type=float, default=0.98, help="lattice spacing / cell diameter")
    ap.add_argument("--json")
    a = ap.parse_args()
    PETSc.Log.begin()
    PETSc.Options()["snes_max_it"] = a.its
    sc = load_scene("two_cells", ["mesh.surface_level=1", "mesh.layers=1", "growth.law=none", "pulling.start=1e9",
                                  "constraints.fixed=[]", "constraints.fixed_xy=[]", "loading.steps=1",
                                  "loading.duration=0.1", "loading.max_cuts=0", "output.every=0"])
    rows = []
    for side in a.sides:
        meshes = lattice(side, a.spacing, sc)
        t_setup = time.perf_counter()
        run = TwoCellRun(sc, MPI.COMM_SELF, meshes=meshes)
        t_setup = time.perf_counter() - t_setup
        ev0 = event_times()
        t0 = time.perf_counter()
        try:
            run.run(writers=False)
        except StepFailure:
            pass  # capped iterations: the step "fails" by design
        wall = time.perf_counter() - t0
        ev = {k: v - ev0[k] for k, v in event_times().items()}
        its = int(run.solver.snes.getIterationNumber())
        n_it = max(1, its)
        search = ev["ContactSearch"] + ev["PatternRebuild"]
        linear = ev["KSPSolve"] + ev["PCSetUp"]
        total = ev["SNESSolve"] + search
        pairs = len(getattr(run, "pairs", ()))
        n_contact = len(run.contact_term.cand_tri) if run.contact_term is not None else 0
        rows.append({"cells": len(meshes), "dofs": 3 * run.store.n_nodes, "candidate_pairs": pairs,
                     "node_triangle_candidates": n_contact, "newton_its": its, "setup_s": t_setup, "wall_s": wall,
                     "search_s": ev["ContactSearch"], "pattern_s": ev["PatternRebuild"], "searches": run.list_builds,
                     "residual_s": ev["Residual"], "energy_s": ev["Energy"], "assembly_s": ev["Assembly"],
                     "linear_s": linear, "snes_s": ev["SNESSolve"],
                     "per_newton_it_s": ev["SNESSolve"] / n_it,
                     "per_search_s": search / max(1, run.list_builds),
                     "share_search": search / total, "share_assembly": ev["Assembly"] / total,
                     "share_solve": linear / total})
        run.destroy()
        r = rows[-1]
        print(f"{r['cells']:5d} cells {r['dofs']:8d} dofs: {r['per_newton_it_s']:.3f} s/Newton it, "
              f"{r['per_search_s']:.3f} s/search; shares search {r['share_search']:.0%} "
              f"assembly {r['share_assembly']:.0%} solve {r['share_solve']:.0%}", flush=True)
    print(f"\n{'cells':>6} {'DOFs':>8} {'pairs':>7} {'s/Newton it':>12} {'s/search':>9} {'search':>7} "
          f"{'assembly':>9} {'solve':>6} {'other':>6}")
    for r in rows:
        other = 1 - r["share_search"] - r["share_assembly"] - r["share_solve"]
        print(f"{r['cells']:6d} {r['dofs']:8d} {r['candidate_pairs']:7d} {r['per_newton_it_s']:12.4f} "
              f"{r['per_search_s']:9.4f} {r['share_search']:7.1%} {r['share_assembly']:9.1%} "
              f"{r['share_solve']:6.1%} {other:6.1%}")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps({"commit": git_commit(), "its": a.its, "spacing": a.spacing,
                                            "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()

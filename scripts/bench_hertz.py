#!/usr/bin/env python3
"""Hertz accuracy against the mesh: the single sphere between plates (CompressionRun) and
two equal spheres stacked between plates (hpccell.hertz.PlateStackRun), F/F_Hertz at
light compression, one rank.

    .venv/bin/python scripts/bench_hertz.py --json docs/data/bench_hertz.json

Meshes are given as s,r,c (surface level, radial layers, pole refinement). The sphere
between plates is compared with F = (4/3) E/(1 − ν²) √R (Δ/2)^{3/2} at Δ/2R; the stack
with the sphere-sphere formula (R* = R/2, E* = E/(2(1 − ν²))) at the centroid approach
δ/2R (by symmetry the stack is two spheres each between two flat surfaces).
"""
import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import petsc4py  # noqa: E402

petsc4py.init([sys.argv[0]])
from mpi4py import MPI  # noqa: E402

from hpccell.analytic import hertz_force  # noqa: E402
from hpccell.hertz import PlateStackRun  # noqa: E402
from hpccell.scene import load_scene  # noqa: E402
from hpccell.simulation import CompressionRun  # noqa: E402
from _benchlib import git_commit  # noqa: E402


def mesh_overrides(spec):
    s, r, c = spec.split(",")
    return [f"mesh.surface_level={s}", f"mesh.layers={r}", f"mesh.pole_refinement={c}"]


def single(spec, strain, steps):
    sc = load_scene("compression", mesh_overrides(spec) + [f"loading.max_strain={strain}", f"loading.steps={steps}",
                                                           "output.every=0"])
    run = CompressionRun(sc, MPI.COMM_SELF)
    t0 = time.perf_counter()
    recs = run.run(writers=False)
    wall = time.perf_counter() - t0
    out = {"setup": "sphere between plates", "mesh": spec, "nodes": run.quality.n_nodes, "wall_s": wall,
           "strain": [r.strain for r in recs],
           "ratio": [r.force / float(hertz_force(r.strain, run.R, sc.material.lam, sc.material.mu)) for r in recs],
           "newton_its": [r.newton_its for r in recs]}
    run.destroy()
    return out


def stack(spec, strain, steps, extra=()):
    sc = load_scene("two_cells", mesh_overrides(spec) + ["growth.law=none", "adhesion.kappa=0", "constraints.fixed=[]",
                                                         "output.every=0", "loading.duration=1.0"] + list(extra))
    R = sc.semi_axes()[2]
    run = PlateStackRun(sc, MPI.COMM_SELF, max_travel=2 * strain * 2 * R)
    t0 = time.perf_counter()
    recs = run.run_stack(steps)
    wall = time.perf_counter() - t0
    out = {"setup": "two spheres stacked between plates", "mesh": spec, "nodes": 2 * run.quality.n_nodes,
           "wall_s": wall, "strain": [q.approach / (2 * R) for q in recs], "ratio": [q.ratio for q in recs],
           "newton_its": [q.newton_its for q in recs],
           "plate_over_contact": [q.plate_forces[0] / q.contact_force for q in recs]}
    run.destroy()
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--single", nargs="*", default=["4,8,2", "4,8,3", "4,8,4", "5,8,2", "4,12,3", "4,16,2", "4,16,3",
                                                    "4,24,3"])
    ap.add_argument("--stack", nargs="*", default=["3,4,1", "4,8,2", "4,16,2"])
    ap.add_argument("--strain", type=float, default=0.02)
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], help="scene overrides of the stack (e.g. "
                    "contact.penalty_factor=1000)")
    ap.add_argument("--json")
    a = ap.parse_args()
    rows = []
    for spec in a.single:
        rows.append(single(spec, a.strain, a.steps))
        print(rows[-1]["setup"], spec, [round(v, 4) for v in rows[-1]["ratio"]], flush=True)
    for spec in a.stack:
        rows.append(stack(spec, a.strain, a.steps, a.set))
        print(rows[-1]["setup"], spec, [round(v, 4) for v in rows[-1]["ratio"]], flush=True)
    print("\n| set-up | mesh s,r,c | nodes | " + " | ".join(f"F/F_H at {k + 1}/{a.steps}" for k in range(a.steps))
          + " | wall s |")
    print("|---|---|---|" + "---|" * a.steps + "---|")
    for r in rows:
        cells = " | ".join(f"{q:.3f} ({100 * s:.2f} %)" for q, s in zip(r["ratio"], r["strain"]))
        print(f"| {r['setup']} | {r['mesh']} | {r['nodes']:,} | {cells} | {r['wall_s']:.0f} |")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps({"commit": git_commit(), "strain": a.strain, "steps": a.steps,
                                            "overrides": a.set, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()

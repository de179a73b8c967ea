#!/usr/bin/env python3
"""Neighbour-search cost per cell on lattices of 10 to 10,000 coarse cells.

    .venv/bin/python scripts/bench_neighbours.py --json docs/data/bench_neighbours.json

Cells (s=1, r=1 meshes, radius 5.2 µm) on a jittered cubic lattice of spacing 10 µm, so
neighbours nearly touch. Times per cell: bounding spheres + broad phase (k-d tree over
the centres) and the cluster-wide narrow phase (node-triangle candidates between
different cells). The claim checked: time per cell stays within 2x of constant.
"""
import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hpccell import mesh as M  # noqa: E402
from hpccell.cells import CellStore  # noqa: E402
from hpccell.neighbours import bounding_spheres, candidate_pairs, cluster_node_triangle_candidates  # noqa: E402


def lattice(n_cells, rng):
    side = int(round(n_cells ** (1 / 3)))
    dims = [side, side, max(1, int(round(n_cells / side**2)))]
    base = M.ellipsoid_mesh((5.2, 5.2, 5.2), 1, 1)
    meshes = []
    for idx in itertools.product(*[range(d) for d in dims]):
        shift = np.array(idx, float) * 10.0 + rng.uniform(-0.4, 0.4, 3)
        meshes.append(M.Mesh(base.nodes + shift, base.tets, base.tris, base.node_sets))
    return CellStore.from_meshes(np.arange(len(meshes)), meshes, 40.3, 4.48)


def best_of(fn, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 100, 1000, 10000])
    ap.add_argument("--reach", type=float, default=1.0, help="interaction range + skin (µm)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", help="write the results here")
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    rows = []
    for n in a.sizes:
        st = lattice(n, rng)
        tb, pairs = best_of(lambda: candidate_pairs(bounding_spheres(st.x, st.tris, st.tri_ptr), a.reach), a.repeats)
        tn, (ni, ti) = best_of(lambda: cluster_node_triangle_candidates(st.x, st.tris, st.tri_ptr, a.reach),
                               a.repeats)
        rows.append({"cells": st.n_cells, "pairs": len(pairs), "node_triangle_candidates": len(ni),
                     "broad_us_per_cell": 1e6 * tb / st.n_cells, "narrow_us_per_cell": 1e6 * tn / st.n_cells,
                     "total_us_per_cell": 1e6 * (tb + tn) / st.n_cells})
    per = [r["total_us_per_cell"] for r in rows]
    spread = max(per) / min(per)
    print(f"{'cells':>7} {'pairs':>7} {'node-tri':>9} {'broad µs/cell':>14} {'narrow µs/cell':>15} {'total':>8}")
    for r in rows:
        print(f"{r['cells']:7d} {r['pairs']:7d} {r['node_triangle_candidates']:9d} {r['broad_us_per_cell']:14.2f} "
              f"{r['narrow_us_per_cell']:15.2f} {r['total_us_per_cell']:8.2f}")
    print(f"max/min time per cell: {spread:.2f} (claim: within 2x of constant -> {'yes' if spread <= 2 else 'NO'})")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps({"reach_um": a.reach, "rows": rows, "max_over_min_per_cell": spread},
                                           indent=2) + "\n")


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Projection for strong scaling: METIS partitions of synthetic clusters of 1e5-1e6 cells.

    .venv/bin/python scripts/bench_partition.py --json docs/data/bench_partition.json

Cells are the points of a jittered face-centred cubic lattice (nearest-neighbour distance
1) inside a ball; two cells interact when their centres are closer than --contact (about
12 neighbours inside, fewer at the surface). Vertex weight = DOFs of a coarse cell, edge
weight = node-triangle candidate pairs of a contact. Per part count: METIS wall time, edge
cut, imbalance, halo (foreign cells adjacent to a rank's cells), halo bytes per Newton
iteration (each halo cell's surface nodes, 3 doubles each) and the efficiency predicted by

    T_p = max over ranks r of [ work_r * t_cell + latency * neighbours_r
                                + exchanges * max(recv_r, send_r) * bytes_per_cell / bandwidth ]
    T_1 = n_cells * t_cell,   efficiency = T_1 / (p * T_p)

per Newton iteration (work_r = part weight / DOFs per cell). Not modelled: the linear
solver's own scaling, global reductions, the cost of halo cells' pair terms, overlap of
communication with computation. The constants are arguments and are written to the JSON.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _benchlib import git_commit  # noqa: E402
from decomposition import (  # noqa: E402
    cell_graph, contiguous_partition, edge_cut, halo_stats, imbalance, match_parts, migration_plan, partition)


def fcc_ball(n_cells: int, jitter: float, rng: np.random.Generator) -> np.ndarray:
    """(n_cells, 3) centres: the n_cells FCC sites (spacing 1) nearest the origin, jittered
    by U(-jitter, jitter) per coordinate, in lexicographic lattice order."""
    radius = (3 * n_cells * 2**1.5 / (16 * np.pi)) ** (1 / 3) * 1.05 + 2  # FCC: sqrt(2)/1 sites per unit volume
    m = int(np.ceil(radius * np.sqrt(2)))
    g = np.arange(-m, m + 1)
    ijk = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    ijk = ijk[ijk.sum(axis=1) % 2 == 0]
    pts = ijk / np.sqrt(2)
    keep = np.sort(np.argsort(np.einsum("ij,ij->i", pts, pts), kind="stable")[:n_cells])
    return pts[keep] + rng.uniform(-jitter, jitter, (n_cells, 3))


def model(weights: np.ndarray, parts: np.ndarray, n_parts: int, halo, a) -> dict:
    """Predicted time per Newton iteration of the critical rank and the efficiency."""
    cells = np.bincount(parts, weights=weights, minlength=n_parts) / a.dofs
    bytes_cell = a.surface_nodes * 3 * 8
    volume = np.maximum(halo.halo_cells, halo.send_cells) * bytes_cell * a.exchanges
    comm = a.latency * halo.neighbours * a.exchanges + volume / a.bandwidth
    t_rank = cells * a.t_cell + comm
    crit = int(np.argmax(t_rank))
    t_p, t_1 = float(t_rank[crit]), float(cells.sum() * a.t_cell)
    # the t_cell below which some rank would spend more time communicating than computing
    break_even = float((comm / np.maximum(cells, 1e-300)).max())
    return {"t1_s": t_1, "tp_s": t_p, "t_cell_break_even_s": break_even,
            "tp_compute_s": float(cells[crit] * a.t_cell), "tp_comm_s": float(comm[crit]),
            "comm_share": float(comm[crit] / t_p), "efficiency": t_1 / (n_parts * t_p),
            "halo_bytes_max": int(volume.max()), "halo_bytes_mean": float(volume.mean())}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--parts", type=int, nargs="+", default=[64, 256, 1024, 4096])
    ap.add_argument("--contact", type=float, default=1.1, help="contact range, in nearest-neighbour distances")
    ap.add_argument("--jitter", type=float, default=0.05, help="uniform jitter per coordinate, same unit")
    ap.add_argument("--dofs", type=int, default=129, help="DOFs per coarse cell (vertex weight), 3 x 43 nodes")
    ap.add_argument("--pair-weight", type=int, default=40, help="node-triangle candidates per contact (edge weight)")
    ap.add_argument("--surface-nodes", type=int, default=42, help="surface nodes a halo cell sends")
    ap.add_argument("--t-cell", type=float, default=2e-3, help="compute time per cell per Newton iteration (s)")
    ap.add_argument("--latency", type=float, default=2e-6, help="per message (s)")
    ap.add_argument("--bandwidth", type=float, default=5e9, help="per rank (B/s)")
    ap.add_argument("--exchanges", type=int, default=1, help="halo exchanges per Newton iteration")
    ap.add_argument("--imbalance-tol", type=float, nargs="+", default=[1.05, 1.01], help="METIS targets")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reseed", type=int, default=12345,
                    help="seed of a second partition relabelled onto the first (METIS seeds 0 and 1 coincide)")
    ap.add_argument("--min-cells-per-part", type=int, default=16, help="skip part counts giving fewer")
    ap.add_argument("--budget-s", type=float, default=540, help="skip the remaining combinations after this")
    ap.add_argument("--json", default="docs/data/bench_partition.json", help="write the results here")
    a = ap.parse_args()
    start = time.perf_counter()
    rows, skipped, clusters = [], [], []
    for n in a.sizes:
        t = time.perf_counter()
        x = fcc_ball(n, a.jitter, np.random.default_rng(a.seed))
        pairs = cKDTree(x).query_pairs(a.contact, output_type="ndarray")
        g = cell_graph(n, pairs, np.full(len(pairs), a.pair_weight), np.full(n, a.dofs))
        clusters.append({"cells": n, "edges": g.n_edges, "mean_degree": 2 * g.n_edges / n,
                         "radius": float(np.linalg.norm(x, axis=1).max()), "build_s": time.perf_counter() - t})
        total_cut = int(g.eweights.sum()) // 2
        for p in a.parts:
            if n / p < a.min_cells_per_part:
                skipped.append({"cells": n, "parts": p, "why": "too few cells per part"})
                continue
            naive = contiguous_partition(g.vweights, p)
            hn = halo_stats(g, naive, p)
            for tol in a.imbalance_tol:
                if time.perf_counter() - start > a.budget_s:
                    skipped.append({"cells": n, "parts": p, "imbalance_tol": tol, "why": "time budget"})
                    continue
                t = time.perf_counter()
                parts = partition(g, p, a.seed, tol)
                metis_s = time.perf_counter() - t
                h = halo_stats(g, parts, p)
                # a second METIS partition (other seed) relabelled onto this one: scratch-remap moves
                other = partition(g, p, a.reseed, tol)
                t = time.perf_counter()
                other = match_parts(parts, other, p, g.vweights)
                match_s = time.perf_counter() - t
                cut = edge_cut(g, parts)
                own = np.maximum(np.bincount(parts, minlength=p), 1)
                row = {"cells": n, "parts": p, "imbalance_tol": tol, "cells_per_part": n / p, "metis_s": metis_s,
                       "edge_cut": cut, "edge_cut_fraction": cut / total_cut,
                       "imbalance": imbalance(g.vweights, parts, p),
                       "halo_cells_max": int(h.halo_cells.max()), "halo_cells_mean": float(h.halo_cells.mean()),
                       "halo_over_own_max": float((h.halo_cells / own).max()),
                       "neighbours_max": int(h.neighbours.max()), "neighbours_mean": float(h.neighbours.mean()),
                       "contiguous_edge_cut": edge_cut(g, naive),
                       "contiguous_halo_cells_max": int(hn.halo_cells.max()),
                       "match_s": match_s, "reseed_moved_fraction": migration_plan(parts, other).n_moves / n}
                row.update(model(g.vweights, parts, p, h, a))
                row["contiguous_efficiency"] = model(g.vweights, naive, p, hn, a)["efficiency"]
                rows.append(row)
                print(f"  {n} cells / {p} parts / tol {tol}: METIS {metis_s:.2f} s", file=sys.stderr)
    print("| cells | ranks | cells/rank | tol | METIS s | edge cut (% of pairs) | imbalance | halo cells max / mean "
          "| nbr ranks max | halo kB max | comm share | break-even t_cell | efficiency | contiguous: cut, efficiency |")
    print("|" + "---|" * 14)
    for r in rows:
        print(f"| {r['cells']:,} | {r['parts']} | {r['cells_per_part']:.0f} | {r['imbalance_tol']} "
              f"| {r['metis_s']:.2f} "
              f"| {r['edge_cut']:,} ({100 * r['edge_cut_fraction']:.1f} %) | {r['imbalance']:.3f} "
              f"| {r['halo_cells_max']:,} / {r['halo_cells_mean']:.0f} | {r['neighbours_max']} "
              f"| {r['halo_bytes_max'] / 1e3:.0f} | {100 * r['comm_share']:.3f} % "
              f"| {1e6 * r['t_cell_break_even_s']:.2f} µs "
              f"| {100 * r['efficiency']:.1f} % "
              f"| {r['contiguous_edge_cut']:,}, {100 * r['contiguous_efficiency']:.1f} % |")
    for s in skipped:
        print(f"skipped {s['cells']} cells / {s['parts']} parts {s.get('imbalance_tol', '')}: {s['why']}")
    print(f"total {time.perf_counter() - start:.0f} s")
    if a.json:
        assumptions = {k: getattr(a, k) for k in ("contact", "jitter", "dofs", "pair_weight", "surface_nodes",
                                                  "t_cell", "latency", "bandwidth", "exchanges", "seed", "reseed")}
        assumptions["bytes_per_halo_cell"] = a.surface_nodes * 3 * 8
        out = {"commit": git_commit(), "command": "python " + " ".join(sys.argv), "assumptions": assumptions,
               "model": "T_p = max_r[work_r*t_cell + latency*neighbours_r + exchanges*max(recv_r, send_r)"
                        "*bytes_per_halo_cell/bandwidth]; T_1 = n_cells*t_cell; efficiency = T_1/(p*T_p)",
               "clusters": clusters, "rows": rows, "skipped": skipped, "total_s": time.perf_counter() - start}
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()

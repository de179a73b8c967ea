#!/usr/bin/env python3
"""Micro-benchmark of the two hot paths of a Newton iteration, in µs per tet.

(a) the elastic residual + tangent kernel: ``NeoHookeanGrowth.add_residual_tangent``
    (numba ``residual_tangent_kernel``), which adds the residual into r (n, 3) and the
    tangent straight into the block values (nnz, 3, 3) through the precomputed block map
    (:mod:`hpccell.assembly`);
(b) assembly into PETSc: ``OwnerMatrix.fill`` (the blocks into the scalar AIJ arrays the
    matrix holds, in place, + ``MatAssemblyBegin/End``) on a matrix created once.

A plain-numpy (einsum + bincount) residual + tangent is timed beside the numba kernel on
the smaller meshes as a reference, and checked against it. Meshes are
``hpccell.mesh.ellipsoid_mesh((8.44,)*3, s, r)`` with (s, r) chosen (by
``estimate_counts``, without building) to come closest to each target tet count; the
state is the reference mesh under a fixed homogeneous stretch plus a small random
perturbation (all J > 0), growth g = 1.02. Numba is warmed up (JIT/cache load
excluded); every timing is the best and the median of ``--repeats`` repeats, each
repeat averaging enough calls to last at least ``--min-time`` seconds. Single process,
no MPI launcher needed; PETSc options on the command line (e.g. -log_view) pass through.

    .venv/bin/python scripts/bench_kernels.py --json docs/data/bench_kernels.json
    .venv/bin/python scripts/bench_kernels.py --sizes 1e3 1e4 --repeats 5
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import petsc4py

petsc4py.init(sys.argv)  # before hpccell.petsc is imported (PETSc options such as -log_view pass through)

import numpy as np  # noqa: E402
from petsc4py import PETSc  # noqa: E402

from hpccell import assembly as asm  # noqa: E402
from hpccell import mesh as meshmod  # noqa: E402
from hpccell.petsc import Layout, OwnerMatrix  # noqa: E402
from hpccell.physics.base import Maps  # noqa: E402
from hpccell.physics.elastic import NeoHookeanGrowth  # noqa: E402
from _benchlib import machine  # noqa: E402

#: targets the kernels are held to (one core)
TARGET_RT_US = 0.5
TARGET_ASM_US = 1.0
LAM, MU = 40.3, 4.48  # kPa, the compression scene's constants
RADIUS = 8.44  # µm


# -- the numpy reference --------------------------------------------------------------------
def numpy_residual_tangent(x, tets, G, vol, g, lam, mu, r, vals, bmap):
    """Residual + tangent with einsum (same formulas as elastic.py's docstring).

    Adds into r (n, 3) and the blocks vals (nnz, 3, 3) at the block map bmap (m, 16);
    returns the number of tets with J <= 0.
    """
    n = r.shape[0]
    Gd = G / g[:, None, None]  # (m, 4, 3)
    F = np.einsum("mai,maK->miK", x[tets], Gd)
    J = np.linalg.det(F)
    bad = int((J <= 0).sum())
    if bad:
        return bad
    Finv = np.linalg.inv(F)  # (m, K, i)
    lnJ = np.log(J)
    Vg = vol * g**3
    P = mu[:, None, None] * F + (lam * lnJ - mu)[:, None, None] * Finv.transpose(0, 2, 1)
    re = Vg[:, None, None] * np.einsum("miK,maK->mai", P, Gd)  # (m, 4, 3)
    idx = tets.ravel()
    for i in range(3):
        r[:, i] += np.bincount(idx, weights=re[:, :, i].ravel(), minlength=n)
    B = np.einsum("mKi,maK->mai", Finv, Gd)  # B_a = F⁻ᵀ Gd_a
    gg = np.einsum("maK,mbK->mab", Gd, Gd)
    c1 = Vg * mu
    c2 = Vg * (mu - lam * lnJ)
    c3 = Vg * lam
    K = (c2[:, None, None, None, None] * np.einsum("mbi,maj->maibj", B, B)
         + c3[:, None, None, None, None] * np.einsum("mai,mbj->maibj", B, B))
    eye = np.eye(3)
    K += (c1[:, None, None] * gg)[:, :, None, :, None] * eye[None, None, :, None, :]
    blocks = K.transpose(0, 1, 3, 2, 4).reshape(-1, 9)  # (m, a, b, i, j): block (a, b) row-major
    flat = vals.reshape(-1, 9)
    for c in range(9):
        flat[:, c] += np.bincount(bmap.ravel(), weights=blocks[:, c], minlength=len(flat))
    return 0


# -- set-up -----------------------------------------------------------------------------------
def choose_mesh(target: float, max_level: int = 6, max_layers: int = 24) -> tuple[int, int, int]:
    """(s, r, tets) with r >= 2 whose estimated tet count is closest to target (log scale)."""
    best = None
    for s in range(1, max_level + 1):
        for r in range(2, max_layers + 1):
            try:
                _, m = meshmod.estimate_counts(s, r)
            except ValueError:  # a (s, r) the mesh generator rejects
                continue
            d = abs(math.log(m / target))
            if best is None or d < best[0] - 1e-12:
                best = (d, s, r, m)
    if best is None:
        raise SystemExit(f"no mesh found near {target:g} tets")
    return best[1], best[2], best[3]


def deformed_state(X: np.ndarray, seed: int = 0) -> np.ndarray:
    """A generic state inside the domain: stretch + shear + random noise of 0.1 % of the radius."""
    rng = np.random.default_rng(seed)
    F0 = np.array([[1.05, 0.02, 0.0], [0.0, 0.97, 0.03], [0.01, 0.0, 0.92]])
    return X @ F0.T + 0.01 * RADIUS / 10 * rng.standard_normal(X.shape)


def timeit(fn, repeats: int, min_time: float) -> dict:
    """Best and median seconds per call over `repeats` repeats (each >= min_time)."""
    fn()  # warm-up
    t0 = time.perf_counter()
    fn()
    one = max(time.perf_counter() - t0, 1e-9)
    inner = max(1, int(math.ceil(min_time / one)))
    per_call = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        per_call.append((time.perf_counter() - t0) / inner)
    return {"best_s": min(per_call), "median_s": float(np.median(per_call)), "calls_per_repeat": inner,
            "repeats": repeats}


def bench_size(target: float, args) -> dict:
    s, r, _ = choose_mesh(target)
    t0 = time.perf_counter()
    mesh = meshmod.ellipsoid_mesh((RADIUS,) * 3, s, r)
    t_mesh = time.perf_counter() - t0
    X, tets = mesh.nodes, mesh.tets
    n, m = len(X), len(tets)
    el = NeoHookeanGrowth(X, tets, LAM, MU)
    el.set_growth(np.full(m, 1.02))  # exercise the growth scaling too
    t0 = time.perf_counter()
    pattern, _ = asm.union(n, [el.elements()])
    maps = Maps(pattern.block_map(el.elements()), np.empty(0, np.int64))
    t_pattern = time.perf_counter() - t0
    x = deformed_state(X)
    r_arr = np.zeros((n, 3))
    vals = np.zeros((pattern.nnz, 3, 3))

    # (a) numba residual + tangent (vals accumulate across calls: harmless for timing)
    def rt():
        if not el.add_residual_tangent(x, r_arr, vals, maps):
            raise RuntimeError("benchmark state left the domain")

    t_rt = timeit(rt, args.repeats, args.min_time)

    # zeroing r and vals, which Problem.residual/tangent do before every evaluation
    def zero():
        r_arr[:] = 0.0
        vals[:] = 0.0

    t_zero = timeit(zero, args.repeats, args.min_time)

    # a clean evaluation for the checks and the assembly
    zero()
    rt()
    row = {"target_tets": target, "surface_level": s, "layers": r, "nodes": n, "tets": m, "dofs": 3 * n,
           "nnz": 9 * int(pattern.nnz), "nnz_per_tet": 9 * pattern.nnz / m, "mesh_build_s": t_mesh,
           "pattern_and_element_map_s": t_pattern,
           "residual_tangent_us_per_tet": t_rt["best_s"] / m * 1e6,
           "residual_tangent_median_us_per_tet": t_rt["median_s"] / m * 1e6,
           "zero_arrays_us_per_tet": t_zero["best_s"] / m * 1e6,
           "residual_tangent_timing": t_rt}

    # the numpy reference (and a check that both agree)
    if m <= args.numpy_max_tets:
        r_np = np.zeros((n, 3))
        v_np = np.zeros((pattern.nnz, 3, 3))
        numpy_residual_tangent(x, el.tets, el.G, el.vol, el.g, el.lam, el.mu, r_np, v_np, maps.bmap)
        row["numpy_max_rel_diff"] = float(max(np.abs(r_np - r_arr).max() / np.abs(r_arr).max(),
                                              np.abs(v_np - vals).max() / np.abs(vals).max()))
        r2 = np.zeros((n, 3))
        v2 = np.zeros((pattern.nnz, 3, 3))

        def rt_np():
            numpy_residual_tangent(x, el.tets, el.G, el.vol, el.g, el.lam, el.mu, r2, v2, maps.bmap)

        t_np = timeit(rt_np, max(3, args.repeats // 2), args.min_time)
        row["numpy_residual_tangent_us_per_tet"] = t_np["best_s"] / m * 1e6
        row["numpy_residual_tangent_median_us_per_tet"] = t_np["median_s"] / m * 1e6
        row["numpy_timing"] = t_np

    # (b) assembly into PETSc on the reused structure
    layout = Layout(PETSc.COMM_SELF, n)
    t0 = time.perf_counter()
    A = OwnerMatrix(layout, pattern, np.arange(n))
    t_create = time.perf_counter() - t0

    def fill():
        A.fill(vals)

    t_asm = timeit(fill, args.repeats, args.min_time)
    # the two halves of fill, separately: the blocks into the AIJ arrays, and the assembly
    t_set = timeit(lambda: [asm_values(A, vals)], args.repeats, args.min_time)

    def assemble_only():
        A.mat.assemblyBegin()
        A.mat.assemblyEnd()

    t_ass = timeit(assemble_only, args.repeats, args.min_time)
    # check: the PETSc matrix holds exactly the blocks
    fill()
    ai, aj, av = A.mat.getValuesCSR()
    ip, ix, v = asm.scalar_csr(pattern, vals, n, 3 * np.arange(n))
    row["assembly_exact"] = bool(np.array_equal(ai, ip) and np.array_equal(aj, ix) and np.array_equal(av, v))
    A.destroy()
    row.update({"create_matrix_s": t_create,
                "assembly_us_per_tet": t_asm["best_s"] / m * 1e6,
                "assembly_median_us_per_tet": t_asm["median_s"] / m * 1e6,
                "fill_values_us_per_tet": t_set["best_s"] / m * 1e6,
                "assembly_begin_end_us_per_tet": t_ass["best_s"] / m * 1e6,
                "assembly_timing": t_asm})
    return row


def asm_values(A: OwnerMatrix, vals) -> None:
    """OwnerMatrix.fill without the assembly: the own blocks into the AIJ arrays."""
    from hpccell.petsc import _scalar_values, add_rows_at
    A.blocks[:] = 0.0
    add_rows_at(A.blocks, A._own_pos, vals[A._own_q])
    for q, bptr, out in A._parts:
        _scalar_values(bptr, A.blocks[q], out)


def fmt(v, w=8, p=3):
    return f"{v:{w}.{p}f}" if isinstance(v, float) and math.isfinite(v) else f"{'-':>{w}}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=float, nargs="+", default=[1e3, 1e4, 1e5],
                    help="target tet counts (default: 1e3 1e4 1e5)")
    ap.add_argument("--repeats", type=int, default=15, help="repeats per timing (best and median reported)")
    ap.add_argument("--min-time", type=float, default=0.03, help="seconds each repeat lasts at least")
    ap.add_argument("--numpy-max-tets", type=int, default=30000,
                    help="time the numpy reference on meshes up to this many tets (default 30000)")
    ap.add_argument("--json", help="write the results to this JSON file")
    args, rest = ap.parse_known_args(argv)
    unknown = [a for a in rest if a.startswith("--")]
    if unknown:
        ap.error(f"unrecognized arguments: {' '.join(unknown)}")
    if os.environ.get("NUMBA_NUM_THREADS") not in (None, "1"):
        print("note: the kernels are serial numba functions; NUMBA_NUM_THREADS does not matter", file=sys.stderr)

    load0 = os.getloadavg()[0]
    rows = []
    for target in sorted(args.sizes):
        rows.append(bench_size(target, args))
        print(f"  {rows[-1]['tets']:>8d} tets done", file=sys.stderr, flush=True)

    hdr = (f"{'s':>2} {'r':>3} {'nodes':>7} {'tets':>8} {'nnz/tet':>7} | {'res+tan':>8} {'(med)':>7} {'numpy':>8} "
           f"{'speedup':>7} | {'assembly':>8} {'(med)':>7} {'to AIJ':>8} {'asmB/E':>8} | {'zero':>6}")
    print("µs per tet (best of repeats, (med) = median; one core). res+tan = NeoHookeanGrowth.add_residual_tangent,")
    print("assembly = OwnerMatrix.fill (the blocks into the AIJ arrays in place + assemble) on a reused structure.")
    print(f"targets: residual+tangent <= {TARGET_RT_US} µs/tet, assembly <= {TARGET_ASM_US} µs/tet")
    print(hdr)
    print("-" * len(hdr))
    for rw in rows:
        npv = rw.get("numpy_residual_tangent_us_per_tet", float("nan"))
        sp = npv / rw["residual_tangent_us_per_tet"] if math.isfinite(npv) else float("nan")
        print(f"{rw['surface_level']:>2} {rw['layers']:>3} {rw['nodes']:>7} {rw['tets']:>8} {rw['nnz_per_tet']:7.1f} | "
              f"{fmt(rw['residual_tangent_us_per_tet'])} {fmt(rw['residual_tangent_median_us_per_tet'], 7)} "
              f"{fmt(npv)} {fmt(sp, 7, 1)} | "
              f"{fmt(rw['assembly_us_per_tet'])} {fmt(rw['assembly_median_us_per_tet'], 7)} "
              f"{fmt(rw['fill_values_us_per_tet'])} "
              f"{fmt(rw['assembly_begin_end_us_per_tet'])} | {fmt(rw['zero_arrays_us_per_tet'], 6)}")
    big = rows[-1]
    ok_rt = big["residual_tangent_us_per_tet"] <= TARGET_RT_US
    ok_asm = big["assembly_us_per_tet"] <= TARGET_ASM_US
    print(f"1-min load average {load0:.2f} -> {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores "
          f"(other jobs inflate these numbers)")
    print(f"at {big['tets']} tets: residual+tangent {big['residual_tangent_us_per_tet']:.3f} µs/tet "
          f"({'meets' if ok_rt else 'MISSES'} <= {TARGET_RT_US}), assembly {big['assembly_us_per_tet']:.3f} µs/tet "
          f"({'meets' if ok_asm else 'MISSES'} <= {TARGET_ASM_US})")
    for rw in rows:
        if "numpy_max_rel_diff" in rw:
            print(f"check {rw['tets']} tets: numpy vs numba max relative difference {rw['numpy_max_rel_diff']:.2e}; "
                  f"PETSc matrix equals vals: {rw['assembly_exact']}")
    if not all(rw["assembly_exact"] for rw in rows):
        print("error: PETSc matrix values differ from the assembled CSR values", file=sys.stderr)
        return 1

    if args.json:
        out = {
            "residual_tangent_us_per_tet": big["residual_tangent_us_per_tet"],
            "assembly_us_per_tet": big["assembly_us_per_tet"],
            "tets": big["tets"],
            "targets": {"residual_tangent_us_per_tet": TARGET_RT_US, "assembly_us_per_tet": TARGET_ASM_US},
            "meets_targets": {"residual_tangent": ok_rt, "assembly": ok_asm},
            "residual_tangent_us_per_tet_by_tets": {str(rw["tets"]): rw["residual_tangent_us_per_tet"] for rw in rows},
            "assembly_us_per_tet_by_tets": {str(rw["tets"]): rw["assembly_us_per_tet"] for rw in rows},
            "sizes": rows,
            "meta": {**machine(load0), "numba": __import__("numba").__version__, "repeats": args.repeats,
                     "min_time_s": args.min_time},
        }
        p = Path(args.json)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

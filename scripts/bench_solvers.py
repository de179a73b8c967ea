#!/usr/bin/env python3
"""Choose the default linear solver (KSP/PC) of the Newton solver by measurement.

Runs the compression scene once per PETSc option set, on one or more meshes, and
records for each run: converged or not (``CompressionRun.run`` raises ``StepFailure``
when the step control gives up), the wall time of the loading, total Newton and linear
iterations, step cuts, shifted (non-descent) Newton directions, the time PETSc spent in
KSPSolve / PCSetUp and in hpccell's Assembly/Residual/Energy events, and the force at the
last step (so the answers can be compared: every converged run must give the same force
to the nonlinear tolerance).

Each option set is inserted into the PETSc options database (empty prefix: the CLI's
solver) before a fresh ``CompressionRun`` is built, and removed after it is destroyed.
By default the same options also go to the ``shift_`` prefix, the KSP of the solver's
shifted (Levenberg-Marquardt) solve, so each set is measured as if it were the default
for both (``--no-shift-mirror`` leaves that KSP on the built-in default). Iterative sets
name their ``-ksp_type`` explicitly since the built-in default KSP is ``preonly``.
A run whose wall time passes ``--max-wall`` stops at the next step attempt and is
reported as not converged ("timeout"). Single process unless started under mpirun.

    .venv/bin/python scripts/bench_solvers.py --mesh small --json docs/data/bench_solvers.json
    .venv/bin/python scripts/bench_solvers.py --mesh large --sets mumps-lu,cg-gamg \\
        --json docs/data/bench_solvers.json --merge
    .venv/bin/python scripts/bench_solvers.py --list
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

petsc4py.init(sys.argv)  # before hpccell.petsc is imported; other PETSc options pass through

from mpi4py import MPI  # noqa: E402
from petsc4py import PETSc  # noqa: E402

from hpccell.scene import load_scene  # noqa: E402
from hpccell.simulation import CompressionRun, StepFailure  # noqa: E402
from _benchlib import machine  # noqa: E402

#: option sets: name -> (description, options without the leading dash)
SETS: dict[str, tuple[str, dict[str, str]]] = {
    "mumps-lu": ("direct LU, MUMPS",
                 {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"}),
    "petsc-lu": ("direct LU, PETSc's own",
                 {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "petsc"}),
    "superlu-lu": ("direct LU, SuperLU",
                   {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "superlu"}),
    "mumps-cholesky": ("direct Cholesky (LDLᵀ), MUMPS",
                       {"ksp_type": "preonly", "pc_type": "cholesky", "pc_factor_mat_solver_type": "mumps"}),
    "petsc-cholesky": ("direct Cholesky, PETSc's own",
                       {"ksp_type": "preonly", "pc_type": "cholesky", "pc_factor_mat_solver_type": "petsc"}),
    "cg-bjacobi-icc": ("CG + block Jacobi / ICC(0)",
                       {"ksp_type": "cg", "pc_type": "bjacobi", "sub_pc_type": "icc", "ksp_rtol": "1e-8"}),
    "gmres-bjacobi-icc": ("GMRES + block Jacobi / ICC(0)",
                          {"ksp_type": "gmres", "pc_type": "bjacobi", "sub_pc_type": "icc", "ksp_rtol": "1e-8"}),
    "gmres-bjacobi-ilu": ("GMRES + block Jacobi / ILU(0)",
                          {"ksp_type": "gmres", "pc_type": "bjacobi", "sub_pc_type": "ilu", "ksp_rtol": "1e-8"}),
    "cg-gamg": ("CG + GAMG (rigid-body near-null space)",
                {"ksp_type": "cg", "pc_type": "gamg", "ksp_rtol": "1e-8"}),
    "gmres-gamg": ("GMRES + GAMG (rigid-body near-null space)",
                   {"ksp_type": "gmres", "pc_type": "gamg", "ksp_rtol": "1e-8"}),
    "minres-gamg": ("MINRES + GAMG (symmetric indefinite Krylov)",
                    {"ksp_type": "minres", "pc_type": "gamg", "ksp_rtol": "1e-8"}),
    "cg-hypre": ("CG + hypre BoomerAMG",
                 {"ksp_type": "cg", "pc_type": "hypre", "pc_hypre_type": "boomeramg", "ksp_rtol": "1e-8"}),
}
DEFAULT_SETS = ["mumps-lu", "petsc-lu", "superlu-lu", "mumps-cholesky", "petsc-cholesky", "cg-bjacobi-icc",
                "gmres-bjacobi-icc", "gmres-bjacobi-ilu", "cg-gamg", "gmres-gamg", "minres-gamg"]

#: mesh presets: name -> scene overrides (on top of --set / the common loading overrides)
MESHES = {
    "small": ["mesh.surface_level=3", "mesh.layers=4"],
    "large": ["mesh.surface_level=4", "mesh.layers=8"],
}
COMMON = ["loading.max_strain=0.4", "loading.steps=8", "output.plot=false"]
EVENTS = ("KSPSolve", "PCSetUp", "Assembly", "Residual", "Energy", "SNESSolve")


class Timeout(RuntimeError):
    pass


#: a Timeout raised inside SNESSolve leaves PETSc's SNESSolve log event open, so that
#: event's time is not reliable for this run or any later one in the same process
_snes_event_open = False


def event_times() -> dict[str, float]:
    """Cumulative PETSc log-event times (s), main stage."""
    return {name: PETSc.Log.Event(name).getPerfInfo()["time"] for name in EVENTS}


def set_options(opts: dict[str, str], mirror_shift: bool) -> list[str]:
    db = PETSc.Options()
    keys = []
    for k, v in opts.items():
        for key in ([k, "shift_" + k] if mirror_shift else [k]):
            if db.hasName(key):
                raise SystemExit(f"option -{key} is already set (from the command line?): it would be "
                                 f"overwritten and then deleted; remove it")
            db[key] = v
            keys.append(key)
    return keys


def clear_options(keys: list[str]) -> None:
    db = PETSc.Options()
    for k in keys:
        db.delValue(k)


def one_run(mesh_name: str, set_name: str, overrides: list[str], args, comm) -> dict:
    desc, opts = SETS[set_name]
    scene = load_scene("compression", overrides)
    keys = set_options(opts, not args.no_shift_mirror)
    row = {"mesh": mesh_name, "set": set_name, "description": desc,
           "options": " ".join(f"-{k} {v}" for k, v in opts.items()),
           "surface_level": scene.mesh.surface_level, "layers": scene.mesh.layers,
           "steps_planned": scene.loading.steps, "max_strain": scene.loading.max_strain}
    run = None
    ev0 = event_times()
    t_build0 = time.perf_counter()
    try:
        run = CompressionRun(scene, comm)
        row["build_s"] = time.perf_counter() - t_build0
        row["nodes"], row["tets"] = run.quality.n_nodes, run.quality.n_tets
        row["dofs"] = 3 * run.quality.n_nodes
        ksp = run.solver.snes.getKSP()
        row["ksp_type"], row["pc_type"] = ksp.getType(), ksp.getPC().getType()
        deadline = time.perf_counter() + args.max_wall
        orig = run.try_step

        failures: dict[str, int] = {}
        accepted: dict[str, int] = {}
        ksp_reasons = {v: k for k, v in vars(PETSc.KSP.ConvergedReason).items() if isinstance(v, int)}

        def guarded(t0, t1, _orig=orig):  # stop a run that is too slow at the next attempt
            if time.perf_counter() > deadline:
                raise Timeout(f"wall time over --max-wall {args.max_wall:g} s")
            res, x_new = _orig(t0, t1)
            if x_new is not None:
                accepted[res.reason] = accepted.get(res.reason, 0) + 1
            else:  # a failed attempt (the step is cut): why
                why = res.reason
                if "LINEAR" in why:
                    kr = run.solver.snes.getKSP().getConvergedReason()
                    why += f" (KSP {ksp_reasons.get(kr, kr)})"
                failures[why] = failures.get(why, 0) + 1
            return res, x_new

        run.try_step = guarded

        def watchdog(snes, its, fnorm):  # and within a step, at every Newton iteration
            if time.perf_counter() > deadline:
                raise Timeout(f"wall time over --max-wall {args.max_wall:g} s (inside a step)")

        run.solver.snes.setMonitor(watchdog)
        t0 = time.perf_counter()
        status, error = "converged", ""
        try:
            run.run(writers=False)
        except StepFailure as exc:
            status, error = "failed", str(exc)
        except Timeout as exc:
            status, error = "timeout", str(exc)
        row["wall_s"] = time.perf_counter() - t0
        row["failed_attempts"] = failures
        row["converged_reasons"] = accepted
        recs = run.records
        row.update({
            "converged": status == "converged", "status": status, "error": error,
            "steps_done": len(recs),
            "newton_its": int(sum(r.newton_its for r in recs)),
            "linear_its": int(sum(r.linear_its for r in recs)),
            "step_cuts": int(sum(r.cuts for r in recs)),
            "shifted_directions": int(sum(r.shifted for r in recs)),
            "last_strain": recs[-1].strain if recs else None,
            "last_force_nN": recs[-1].force if recs else None,
            "max_penetration_um": max((r.penetration for r in recs), default=None),
        })
        # evaluation counts over every attempt, the unfinished last step of a failed run included
        row["snes_energy_evals"] = int(run.problem.counts["elastic"]["energy"])
        row["tangent_evals"] = int(run.problem.counts["elastic"]["tangent"])
    except PETSc.Error as exc:  # e.g. a factorisation type PETSc does not offer
        row.update({"converged": False, "status": "error", "error": f"PETSc error {exc.ierr}: {exc}",
                    "wall_s": time.perf_counter() - t_build0})
    finally:
        if run is not None:
            run.destroy()
        clear_options(keys)
    ev1 = event_times()
    global _snes_event_open
    if row.get("status") == "timeout":
        _snes_event_open = True
    for name in EVENTS:
        row[f"{name}_s"] = ev1[name] - ev0[name]
    if _snes_event_open:
        row["SNESSolve_s"] = None
    return row


def table(rows: list[dict]) -> str:
    hdr = (f"{'mesh':<6} {'dofs':>6} {'option set':<18} {'status':<9} {'steps':>5} {'wall s':>7} {'lin. s':>7} "
           f"{'per J':>6} {'Newton':>6} {'linear':>7} {'cuts':>4} {'shift':>5} {'F last (nN)':>12} {'ΔF/F':>8}")
    lines = [hdr, "-" * len(hdr)]
    ref: dict[str, float] = {}
    for r in rows:  # reference force per mesh: mumps-lu if it converged, else the first converged run
        if r.get("converged") and (r["set"] == "mumps-lu" or r["mesh"] not in ref):
            ref[r["mesh"]] = r["last_force_nN"]
    for r in rows:
        f = r.get("last_force_nN")
        d = (f - ref[r["mesh"]]) / ref[r["mesh"]] if r.get("converged") and r["mesh"] in ref else None
        fmt_f = f"{f:12.6f}" if f is not None else f"{'-':>12}"
        fmt_d = f"{d:8.1e}" if d is not None else f"{'-':>8}"
        lin = r.get("KSPSolve_s", 0.0) + r.get("PCSetUp_s", 0.0)
        per_j = lin / r["tangent_evals"] if r.get("tangent_evals") else float("nan")
        steps = f"{r.get('steps_done', 0)}/{r.get('steps_planned', 0)}"
        lines.append(f"{r['mesh']:<6} {r.get('dofs', 0):>6} {r['set']:<18} {r['status']:<9} {steps:>5} "
                     f"{r['wall_s']:7.2f} {lin:7.2f} {per_j:6.3f} {r.get('newton_its', 0):>6} "
                     f"{r.get('linear_its', 0):>7} "
                     f"{r.get('step_cuts', 0):>4} {r.get('shifted_directions', 0):>5} {fmt_f} {fmt_d}")
    return "\n".join(lines)


def best_by_mesh(rows: list[dict], tol: float) -> dict[str, str]:
    """Fastest converged set per mesh whose last force agrees with the reference."""
    out = {}
    for mesh in dict.fromkeys(r["mesh"] for r in rows):
        mine = [r for r in rows if r["mesh"] == mesh and r.get("converged")]
        if not mine:
            continue
        ref = next((r for r in mine if r["set"] == "mumps-lu"), mine[0])["last_force_nN"]
        ok = [r for r in mine if abs(r["last_force_nN"] - ref) <= tol * abs(ref)]
        out[mesh] = min(ok, key=lambda r: r["wall_s"])["set"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mesh", nargs="+", default=["small"], choices=sorted(MESHES),
                    help="mesh presets: small = s3 r4, large = s4 r8 (default: small)")
    ap.add_argument("--sets", default=",".join(DEFAULT_SETS),
                    help=f"comma-separated option sets (default: {','.join(DEFAULT_SETS)}; see --list)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help=f"extra scene overrides (after the presets and {' '.join(COMMON)})")
    ap.add_argument("--max-wall", type=float, default=30.0,
                    help="seconds after which a run stops at its next step attempt (default 30)")
    ap.add_argument("--force-tol", type=float, default=1e-5,
                    help="relative force agreement a run needs to count as the same answer (default 1e-5)")
    ap.add_argument("--no-shift-mirror", action="store_true",
                    help="do not copy each option set to the shift_ prefix (the shifted-solve KSP)")
    ap.add_argument("--no-warmup", action="store_true", help="skip the small warm-up run (numba, PETSc)")
    ap.add_argument("--json", help="write the results to this JSON file")
    ap.add_argument("--merge", action="store_true",
                    help="merge into an existing --json file (rows with the same mesh and set are replaced)")
    ap.add_argument("--list", action="store_true", help="list the option sets and exit")
    args, rest = ap.parse_known_args(argv)
    unknown = [a for a in rest if a.startswith("--")]
    if unknown:
        ap.error(f"unrecognized arguments: {' '.join(unknown)}")
    if args.list:
        for k, (desc, opts) in SETS.items():
            print(f"{k:<18} {desc:<44} {' '.join(f'-{a} {b}' for a, b in opts.items())}")
        return 0
    names = [s.strip() for s in args.sets.split(",") if s.strip()]
    bad = [s for s in names if s not in SETS]
    if bad:
        ap.error(f"unknown option set(s) {', '.join(bad)}; choose from {', '.join(SETS)}")
    comm = MPI.COMM_WORLD
    PETSc.Log.begin()
    load0 = os.getloadavg()
    if not args.no_warmup:  # numba cache load, PETSc/MUMPS first use: not in any timing
        w = load_scene("compression", ["loading.steps=2", "output.plot=false"])
        wr = CompressionRun(w, comm)
        wr.run(writers=False)
        wr.destroy()

    command = " ".join([Path(sys.executable).name] + sys.argv)
    if comm.size > 1:
        command = f"mpirun -n {comm.size} {command}"
    rows = []
    for mesh in args.mesh:
        overrides = MESHES[mesh] + COMMON + args.overrides
        for name in names:
            row = one_run(mesh, name, overrides, args, comm)
            row["ranks"] = comm.size
            row["command"] = command
            rows.append(row)
            if comm.rank == 0:
                print(f"  {mesh:<6} {name:<18} {row['status']:<9} {row['wall_s']:7.2f} s", file=sys.stderr,
                      flush=True)

    commands = [command]
    all_rows = rows
    if args.json and args.merge and Path(args.json).exists():
        old = json.loads(Path(args.json).read_text())
        keep = [r for r in old.get("runs", []) if (r["mesh"], r["set"]) not in {(x["mesh"], x["set"]) for x in rows}]
        all_rows = keep + rows
        commands = list(dict.fromkeys(old.get("meta", {}).get("commands", []) + commands))
    if comm.rank == 0:
        print(f"compression scene, {COMMON}; {comm.size} rank(s); wall = the loading only (mesh and solver "
              f"set-up excluded); lin. s = time in KSPSolve + PCSetUp (factorisations, AMG set-up); "
              f"per J = lin. s per Jacobian; steps = load steps done/planned")
        order = {k: i for i, k in enumerate(SETS)}
        meshes = {k: i for i, k in enumerate(MESHES)}
        all_rows = sorted(all_rows, key=lambda r: (meshes.get(r["mesh"], 99), order.get(r["set"], 99)))
        print(table(all_rows))
        floor = sum(r.get("converged_reasons", {}).get("CONVERGED_ENERGY_FLOOR", 0) for r in rows)
        solves = sum(sum(r.get("converged_reasons", {}).values()) for r in rows)
        print(f"accepted solves: {solves}, of which CONVERGED_ENERGY_FLOOR: {floor}")
        best = best_by_mesh(all_rows, args.force_tol)
        for mesh, name in best.items():
            print(f"fastest converged set with the reference force (±{args.force_tol:g}) on '{mesh}': {name}")
        for r in rows:
            if r.get("failed_attempts"):
                print(f"  {r['mesh']} {r['set']}: failed attempts (cut steps): "
                      + ", ".join(f"{k} x{v}" for k, v in r["failed_attempts"].items()))
            if not r.get("converged"):
                print(f"  {r['mesh']} {r['set']}: {r['status']}: {r['error'][:300]}")
        if args.json:
            out = {"runs": all_rows, "fastest": best,
                   "meta": {**machine(), "commands": commands, "ranks": comm.size,
                            "common_overrides": COMMON,
                            "meshes": MESHES, "shift_mirror": not args.no_shift_mirror,
                            "max_wall_s": args.max_wall,
                            "loadavg_start_end": [load0[0], os.getloadavg()[0]], "force_tol": args.force_tol}}
            p = Path(args.json)
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(json.dumps(out, indent=2, default=_json_default) + "\n")
            print(f"wrote {p}")
    return 0


def _json_default(o):
    if isinstance(o, float) and not math.isfinite(o):
        return None
    try:
        return float(o)
    except (TypeError, ValueError):
        return str(o)


if __name__ == "__main__":
    sys.exit(main())

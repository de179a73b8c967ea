#!/usr/bin/env python3
"""Cost of the cluster's linear solver per Newton iteration against the cell count: the
two-level cell-block preconditioner with truncated CG (the default) and MUMPS' LDLᵀ
(``-ksp_type preonly -pc_type cholesky``), side by side, on 1 and 2 ranks.

    .venv/bin/python scripts/bench_linear.py --cells 64 216 512 1000 4096 --ranks 1 2 \\
        --json docs/data/bench_linear.json

Each case is one step (``--hours``, default 1 h of the lattice scene's growth) of a packed
cubic lattice of coarse cells (43 nodes) spaced ``--spacing`` (0.97) diameters apart, so
that every cell presses on its neighbours from the start, adhesion on, in its own
``mpirun -n P`` process. Variants (``--variants``): ``base``; ``penalty10`` (κ_p x10);
``loose30`` (30 % of the cells moved out of the lattice onto a sparse grid, in contact
with nothing: held only by the drag); ``noadhesion``. Reported per case: Newton
iterations, step cuts, Krylov iterations per Newton iteration, the Krylov exits
(converged, negative curvature, projected fallback), blocks clamped, MUMPS'
negative pivots per factorisation (direct), time per Newton iteration (SNESSolve / its)
and per cell, the linear solver's set-up and solve times (PCSetUp, KSPSolve), assembly,
and the peak resident memory per rank. A case that passes ``--timeout`` is reported as
such. ``--repeat N`` runs every case N times (rank counts and solvers interleaved) and
keeps the fastest, with all N times in the JSON; the parallel efficiency is printed from
both the fastest and the median repeats. ``--ceiling`` also runs, with each P-rank case,
P independent one-rank copies of it at once: their slowdown against one copy alone is
the efficiency this machine allows without any communication or redundant work (shared
memory bandwidth, other work on the host). Writes JSON and prints a table; ``--plot``
draws ms per cell per Newton iteration against N, and ``--from A.json B.json --plot P.png`` redraws it from saved runs.

Solvers (``--solvers``): ``twolevel`` (the default: the two-level cell-block PC, truncated
CG, Eisenstat-Walker tolerances), ``fixedtol`` (the same at the fixed relative tolerance
1e-8, ``-newton_ksp_ew false``), ``ew`` (``-newton_ksp_ew true``: the default, by name,
as the saved runs call it), ``projected`` (the same with the projected tangent as the Newton matrix too),
``direct`` (MUMPS LDLᵀ).
"""
import argparse
import json
import os
import resource
import subprocess
import statistics
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

SOLVERS = {"twolevel": [], "direct": ["-ksp_type", "preonly", "-pc_type", "cholesky"],
           "projected": ["-newton_tangent", "projected"], "fixedtol": ["-newton_ksp_ew", "false"],
           "ew": ["-newton_ksp_ew", "true"]}
VARIANTS = {"base": [], "penalty10": ["contact.penalty_factor=1000.0"], "loose30": [], "noadhesion":
            ["adhesion.kappa=0.0"]}
EVENTS = ("SNESSolve", "KSPSolve", "PCSetUp", "PCApply", "MatMult", "Assembly", "Residual", "Energy",
          "ContactSearch", "PatternRebuild")


def worker(a):
    import numpy as np
    import petsc4py
    petsc4py.init([sys.argv[0]] + a.petsc)
    from mpi4py import MPI
    from petsc4py import PETSc
    from hpccell import mesh as meshmod
    from hpccell.lattice import lattice_centres
    from hpccell.scene import load_scene
    from hpccell.simulation import StepFailure
    from hpccell.cluster import ClusterRun
    from hpccell.twocells import distribute

    comm = MPI.COMM_WORLD
    side = round(a.n ** (1 / 3))
    sc = load_scene("lattice", [f"lattice.n={side}", f"lattice.spacing={a.spacing}", "output.every=0"]
                    + VARIANTS[a.variant])
    R = sc.radius
    template = meshmod.ellipsoid_mesh(sc.semi_axes(), sc.mesh.surface_level, sc.mesh.layers)
    centres = lattice_centres(sc)
    if a.variant == "loose30":  # 30 % of the cells (every id with id % 10 < 3) far out, each alone
        loose = np.flatnonzero(np.arange(len(centres)) % 10 < 3)
        grid = np.array(np.unravel_index(np.arange(len(loose)), (side, side, side))).T * 4.0 * R
        centres[loose] = grid + np.array([centres[:, 0].max() + 10.0 * R, 0.0, 0.0])
    meshes = [meshmod.Mesh(template.nodes + c, template.tets, template.tris, template.node_sets) for c in centres]
    reach = sc.interaction_reach
    mine = distribute(comm, meshes, reach)
    run = ClusterRun(sc, comm, mine)
    stats = {"ksp_its": [], "neg_pivots": []}
    solver = run.solver

    def monitor(snes, its, fnorm):
        if its == 0:
            return
        ksp = snes.getKSP()
        stats["ksp_its"].append(int(ksp.getIterationNumber()))
        pc = ksp.getPC()
        if pc.getType() == "cholesky" and pc.getFactorSolverType() == "mumps":
            stats["neg_pivots"].append(int(pc.getFactorMatrix().getMumpsInfog(12)))

    run.solver.snes.setMonitor(monitor)
    PETSc.Log.begin()
    t0 = time.perf_counter()
    failure, cuts = None, None
    try:
        run._apply_growth(0.0)
        cuts_allowed = sc.loading.max_cuts if a.max_cuts is None else a.max_cuts
        _, _, _, cuts = run.advance(1, 0.0, a.hours, cuts_allowed, str)
    except StepFailure as exc:
        failure = str(exc)
    wall = time.perf_counter() - t0
    ev = {name: comm.allreduce(float(PETSc.Log.Event(name).getPerfInfo()["time"]), op=MPI.MAX) for name in EVENTS}
    its = int(solver.snes.getIterationNumber())
    total_its = len(stats["ksp_its"])
    rss = comm.allreduce(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, op=MPI.MAX)
    lin = run.solver.linear_stats()
    out = {"cells": len(meshes), "ranks": comm.size, "variant": a.variant, "solver": a.solver,
           "dofs": 3 * int(comm.allreduce(run.store.n_nodes)), "wall_s": wall, "failure": failure,
           "newton_its": total_its, "cuts": cuts, "last_solve_its": its, "ksp_its_per_newton": stats["ksp_its"],
           "neg_pivots": stats["neg_pivots"], "events_s": ev, "peak_rss_bytes_per_rank": rss, **lin,
           "skin_resolves": run.skin_resolves}
    n = max(total_its, 1)
    out["s_per_newton_it"] = ev["SNESSolve"] / n
    out["ms_per_cell_per_newton_it"] = 1e3 * ev["SNESSolve"] / n / len(meshes)
    if comm.rank == 0:
        Path(a.out).write_text(json.dumps(out))
    run.destroy()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", type=int, nargs="+", default=[64, 216, 512, 1000, 4096])
    ap.add_argument("--ranks", type=int, nargs="+", default=[1])
    ap.add_argument("--solvers", nargs="+", default=["twolevel", "direct"], choices=sorted(SOLVERS))
    ap.add_argument("--variants", nargs="+", default=["base"], choices=sorted(VARIANTS))
    ap.add_argument("--spacing", type=float, default=0.97)
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--max-cuts", type=int, default=None,
                    help="step cuts allowed (default the scene's); with -snes_max_it N: the cost of N iterations")
    ap.add_argument("--timeout", type=float, default=1800.0, help="per case (s)")
    ap.add_argument("--ceiling", action="store_true",
                    help="with every P-rank case, also run P one-rank copies of it at once: the efficiency this "
                         "machine allows (shared memory bandwidth, other work) without communication")
    ap.add_argument("--repeat", type=int, default=1,
                    help="run each case this many times, the rank counts and solvers interleaved, and keep the "
                         "fastest (all repeats' times per Newton iteration are kept in the JSON)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--plot", type=Path, default=None,
                    help="PNG of ms per cell per Newton iteration against N, per solver (from --json files given "
                         "with --from, or this run's rows)")
    ap.add_argument("--from", dest="sources", type=Path, nargs="+", default=None,
                    help="no run: merge these JSON files for --plot and the table")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--solver", help=argparse.SUPPRESS)
    ap.add_argument("--variant", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    a, petsc = ap.parse_known_args()
    a.petsc = petsc
    if a.worker:
        a.petsc = SOLVERS[a.solver] + petsc
        return worker(a)
    from _benchlib import git_commit, mpirun_cmd, mpirun_env
    rows = []
    if a.sources:
        for src in a.sources:
            for r in json.loads(src.read_text())["rows"]:
                rows.append(r)
                _print_row(r, header=len(rows) == 1)
        if a.plot:
            plot(rows, a.plot)
        return 0
    samples: dict = {}  # (variant, cells, ranks, solver) -> the repeats' rows
    for variant in a.variants:
        for n in a.cells:
            # the repeats interleave the rank counts and solvers, so that each comparison's
            # samples are taken close together on a shared machine
            for rep in range(a.repeat):
                for ranks in a.ranks:
                    for solver in a.solvers:
                        row, = _run_procs(a, petsc, n, ranks, 1, solver, variant, mpirun_cmd, mpirun_env)
                        if a.repeat > 1:
                            row["repeat"] = rep
                        samples.setdefault((variant, n, ranks, solver), []).append(row)
                        _print_row(row, header=sum(map(len, samples.values())) == 1)
                        if a.ceiling and ranks > 1:  # P one-rank copies at once: what the machine allows
                            for c in _run_procs(a, petsc, n, 1, ranks, solver, variant, mpirun_cmd, mpirun_env):
                                samples.setdefault((variant, n, _ranks_key(c), solver), []).append(c)
                                _print_row(c)
                        rows = [_best_of(v) for v in samples.values()]
                        if a.json:
                            a.json.parent.mkdir(parents=True, exist_ok=True)
                            a.json.write_text(json.dumps({"commit": git_commit(), "spacing": a.spacing,
                                                          "hours": a.hours, "petsc_options": petsc,
                                                          "max_cuts": a.max_cuts, "repeat": a.repeat,
                                                          "rows": rows}, indent=2) + "\n")
    if a.repeat > 1:
        print(f"\nbest of {a.repeat} (the fastest repeat of each case):")
        for i, r in enumerate(rows):
            _print_row(r, header=i == 0)
    _print_efficiency(rows)
    if a.plot:
        plot(rows, a.plot)
    return 0


def _run_procs(a, petsc, n, ranks, copies, solver, variant, mpirun_cmd, mpirun_env) -> list:
    """``copies`` independent ``mpirun -n ranks`` processes of the case at once; their
    rows (or errors). With several copies (the --ceiling measurement: one-rank copies,
    the same work per core as a multi-rank run, with no communication and nothing
    redundant) each row has ``concurrent`` = the number of copies."""
    outs, procs = [], []
    t0 = time.perf_counter()
    for _ in range(copies):
        with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
            outs.append(f.name)
        cmd = mpirun_cmd(ranks) + [sys.executable, str(Path(__file__).resolve()), "--worker", "--n",
                               str(n), "--solver", solver, "--variant", variant, "--out", outs[-1],
                               "--spacing", str(a.spacing), "--hours", str(a.hours)] \
            + (["--max-cuts", str(a.max_cuts)] if a.max_cuts is not None else []) + petsc
        procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                      env=mpirun_env()))
    rows = []
    for proc, out in zip(procs, outs):
        base = {"cells": n, "ranks": ranks, "variant": variant, "solver": solver}
        try:
            stdout, stderr = proc.communicate(timeout=max(1.0, a.timeout - (time.perf_counter() - t0)))
            ok = proc.returncode == 0 and os.path.getsize(out) > 0
            row = json.loads(Path(out).read_text()) if ok else {**base, "error": (stderr or stdout)[-1500:]}
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            row = {**base, "error": f"timeout after {a.timeout:g} s"}
        os.unlink(out)
        row["process_s"] = time.perf_counter() - t0
        if copies > 1:
            row["concurrent"] = copies
        rows.append(row)
    return rows


def _best_of(rows: list) -> dict:
    """The repeat with the least time per Newton iteration (the least disturbed by other
    work on the machine), with every repeat's time per Newton iteration in
    ``samples_s_per_newton_it``."""
    ok = [r for r in rows if "error" not in r and r.get("newton_its")]
    if not ok:
        return rows[-1]
    best = dict(min(ok, key=lambda r: r["s_per_newton_it"]))
    if len(rows) > 1:
        best["samples_s_per_newton_it"] = [r["s_per_newton_it"] for r in ok]
    return best


def _print_efficiency(rows: list) -> None:
    """Parallel efficiency T_1 / (P T_P) per Newton iteration, where a case ran on 1 and
    on P ranks (best of the repeats, and the medians)."""
    by = {(r["variant"], r["cells"], r["solver"], _ranks_key(r)): r for r in rows if "error" not in r}
    lines = []
    for (variant, n, solver, P), r in sorted(by.items(), key=lambda kv: str(kv[0])):
        one = by.get((variant, n, solver, 1))
        if not isinstance(P, int) or P == 1 or one is None:
            continue
        eff = one["s_per_newton_it"] / (P * r["s_per_newton_it"])
        med = ""
        if "samples_s_per_newton_it" in r and "samples_s_per_newton_it" in one:
            m1 = statistics.median(one["samples_s_per_newton_it"])
            mP = statistics.median(r["samples_s_per_newton_it"])
            med = f", of the medians {100 * m1 / (P * mP):.0f} %"
        lines.append(f"  {variant} {n} cells {solver}: 1 -> {P} ranks {one['s_per_newton_it']:.3f} -> "
                     f"{r['s_per_newton_it']:.3f} s per Newton iteration, efficiency {100 * eff:.0f} %{med}")
        copies = by.get((variant, n, solver, f"1x{P}"))
        if copies is not None:
            t = copies.get("samples_s_per_newton_it", [copies["s_per_newton_it"]])
            ceiling = one["s_per_newton_it"] / statistics.median(t)
            lines.append(f"    the machine's ceiling: {P} one-rank copies at once take {statistics.median(t):.3f} s "
                         f"per Newton iteration (median of {len(t)}), {100 * ceiling:.0f} % of the speed of one "
                         f"alone")
    if lines:
        print("\nparallel efficiency:")
        print("\n".join(lines))


def _ranks_key(r: dict):
    """A row's rank count, or "1xP" for one of P concurrent one-rank copies (--ceiling)."""
    return f"1x{r['concurrent']}" if r.get("concurrent") else r["ranks"]


def plot(rows, path: Path) -> None:
    """ms per cell per Newton iteration against the cell count, one line per (solver,
    variant, ranks)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    lines = {}
    for r in rows:
        if "error" in r or not r.get("newton_its") or r.get("concurrent"):
            continue
        lines.setdefault((r["solver"], r["variant"], r["ranks"]), []).append(
            (r["cells"], r["ms_per_cell_per_newton_it"]))
    fig, ax = plt.subplots(figsize=(6, 4))
    for (solver, variant, ranks), pts in sorted(lines.items()):
        pts.sort()
        label = {"twolevel": "two-level", "direct": "MUMPS LDLᵀ", "ew": "two-level, Eisenstat-Walker (default)",
                 "fixedtol": "two-level, rtol 1e-8",
                 "projected": "two-level, projected Newton matrix"}.get(solver, solver)
        label += ("" if variant == "base" else f", {variant}") + ("" if ranks == 1 else f", {ranks} ranks")
        ax.plot(*zip(*pts), "o-", label=label)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("cells")
    ax.set_ylabel("ms per cell per Newton iteration")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    print(f"plot: {path}")


def _print_row(r, header=False):
    if header:
        print(f"{'variant':>10} {'cells':>6} {'P':>2} {'solver':>9} {'Newton':>6} {'cuts':>4} {'Krylov/N':>8} "
              f"{'s/N it':>8} {'ms/cell/N':>9} {'PCSetUp':>8} {'KSPSolve':>8} {'assembly':>8} {'RSS MB':>7}  notes")
    if "error" in r:
        print(f"{r['variant']:>10} {r['cells']:6d} {r['ranks']:2d} {r['solver']:>9}  "
              f"{r['error'].splitlines()[-1][:90]}", flush=True)
        return
    k = r["ksp_its_per_newton"]
    kr = sum(k) / max(len(k), 1)
    ev = r["events_s"]
    notes = []
    if r.get("krylov_exits"):
        e = r["krylov_exits"]
        notes.append(f"neg.curv {e['negative_curvature']} proj {e['projected']}")
    if r["neg_pivots"]:
        notes.append(f"neg. pivots {min(r['neg_pivots'])}-{max(r['neg_pivots'])}")
    if r.get("concurrent"):
        notes.insert(0, f"one of {r['concurrent']} one-rank copies at once")
    if r["failure"]:
        notes.append("FAILED: " + r["failure"][:60])
    print(f"{r['variant']:>10} {r['cells']:6d} {r['ranks']:2d} {r['solver']:>9} {r['newton_its']:6d} "
          f"{r['cuts'] if r['cuts'] is not None else '-':>4} {kr:8.1f} {r['s_per_newton_it']:8.3f} "
          f"{r['ms_per_cell_per_newton_it']:9.3f} "
          f"{ev['PCSetUp']:8.2f} {ev['KSPSolve']:8.2f} {ev['Assembly']:8.2f} "
          f"{r['peak_rss_bytes_per_rank'] / 1e6:7.0f}  {'; '.join(notes)}", flush=True)


if __name__ == "__main__":
    sys.exit(main())

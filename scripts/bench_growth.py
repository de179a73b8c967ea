#!/usr/bin/env python3
"""Wall time to grow a cluster scene from one cell to N cells, on 1 and 2 ranks, and what
a step costs at each size.

    .venv/bin/python scripts/bench_growth.py --targets 100 1000 --ranks 2 --timeout 900 \\
        --json docs/data/bench_growth.json --plot docs/img/bench_growth.png
    .venv/bin/python scripts/bench_growth.py --scene cluster_large --targets 1000 4096 10000 --ranks 2 ...
    .venv/bin/python scripts/bench_growth.py --series out/cluster_large --targets 1000 4096 10000

The second form tabulates a run made with ``hpccell run`` (e.g. cluster_large, continued
over several sittings with ``--restart latest``) from its series.csv: the same bins, without
the per-attempt statistics and memory a benchmark run records.

For each rank count, one run of the scene (its defaults, plus --set overrides; the
`cluster` scene's end time is lifted to the largest --end) under ``mpirun -n P`` that
stops when the cluster first has at least the largest target (or at the scene's end
time, or after --timeout seconds, when it stops itself after the step under way and
reports what it reached). Reported: the wall time and simulated time at which each
target was first reached, Newton iterations, peak resident memory per rank (max over
ranks), and by cell-count bin (1-15, 16-63, 64-255, 256-1,023, 1,024-4,095, 4,096-10^4;
a step counts in the bin of the cells it started with): steps, mean Newton iterations
per step and per 0.5 h of simulated time, wall seconds per step, and milliseconds per
cell per simulated hour (the bin's wall time over its cell-hours). Outputs are off
(``output.every = 0``, no checkpoints), so the time is the simulation's own.
"""
import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

BINS = [(1, 15), (16, 63), (64, 255), (256, 1023), (1024, 4095), (4096, 10000)]
#: PhysiCell's measured cost (centre-based agents, no deformation, one core, 10^4 agents)
PHYSICELL_MS = 3.7


def bin_table(rows: list, stats: list | None = None) -> list[dict]:
    """Per-bin statistics of a run's series rows (time, n_cells, ..., newton_its, wall_s)
    and its per-attempt ``step_stats`` (cells, Δt, accepted, solves, first solve's its,
    its): each step is counted in the bin of the cells it started with. Newton its per
    step are over accepted steps and include the iterations of rejected attempts (the
    series' count)."""
    out = []
    prev_t, prev_n, prev_w = 0.0, 1, 0.0
    steps = []
    for r in rows:
        steps.append((prev_n, r[0] - prev_t, int(r[8]), r[9] - prev_w))
        prev_t, prev_n, prev_w = r[0], int(r[1]), r[9]
    for lo, hi in BINS:
        ss = [s for s in steps if lo <= s[0] <= hi]
        if not ss:
            continue
        its = sum(s[2] for s in ss)
        wall = sum(s[3] for s in ss)
        sim = sum(s[1] for s in ss)
        cell_hours = sum(s[0] * s[1] for s in ss)
        row = {"bin": [lo, hi], "steps": len(ss), "simulated_h": sim, "newton_its": its,
               "its_per_step": its / len(ss), "its_per_half_hour": its / (sim / 0.5) if sim > 0 else None,
               "wall_s": wall, "wall_per_step_s": wall / len(ss),
               "ms_per_cell_per_hour": 1e3 * wall / cell_hours if cell_hours > 0 else None}
        at = [a for a in (stats or []) if lo <= a[0] <= hi]
        if at:
            acc = [a for a in at if a[2]]
            row.update({"attempts": len(at), "rejected": len(at) - len(acc),
                        "resolves_per_step": sum(a[3] - 1 for a in acc) / max(len(acc), 1),
                        "first_solve_its": sum(a[4] for a in acc) / max(len(acc), 1)})
        out.append(row)
    return out


def worker(a):
    import petsc4py
    petsc4py.init([sys.argv[0]])
    from mpi4py import MPI
    from hpccell.growing import GrowingClusterRun
    from hpccell.scene import load_scene
    comm = MPI.COMM_WORLD
    sets = ["output.every=0", "checkpoint.every=0", "checkpoint.minutes=0"]
    if a.end:
        sets.append(f"time.end={a.end}")
    sc = load_scene(a.scene, sets + a.set)
    run = GrowingClusterRun(sc, comm)
    t0 = time.perf_counter()
    stopped = None
    timer = threading.Timer(a.timeout, run.request_stop, args=("wall limit",))
    timer.daemon = True
    timer.start()
    try:
        run.run(writers=False, stop_cells=max(a.targets))
        if run.stopped_by:
            stopped = f"{run.stopped_by} ({a.timeout} s)"
    except Exception as exc:  # noqa: BLE001 - a StepFailure is a result here
        stopped = str(exc)
    timer.cancel()
    wall = time.perf_counter() - t0
    rss = comm.allreduce(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, op=MPI.MAX)
    rows = run.series_rows
    reached = {}
    for n in a.targets:
        hit = next((r for r in rows if r[1] >= n), None)
        reached[str(n)] = None if hit is None else {"time_h": hit[0], "wall_s": hit[9]}
    out = {"ranks": comm.size, "scene": a.scene, "cells": run.n_cells_total, "time_h": rows[-1][0] if rows else 0.0,
           "wall_s": wall, "newton_its": int(sum(r[8] for r in rows)), "steps": len(rows),
           "peak_rss_bytes_per_rank": rss, "reached": reached, "stopped": stopped,
           "cells_per_wall_hour": run.n_cells_total / (wall / 3600.0), "bins": bin_table(rows, run.step_stats),
           "skin_resolves": getattr(run, "skin_resolves", 0),
           "watch_stops": getattr(run, "watch_stops", 0),
           "local_solves": getattr(run, "local_solves", 0), "local_its": getattr(run, "local_its", 0),
           "step_stats": [list(a) for a in run.step_stats],
           "series": [[r[0], r[1], r[8], r[9]] for r in rows]}
    run.destroy()
    if comm.rank == 0:
        Path(a.worker).write_text(json.dumps(out))


def plot(rows: list, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for r in rows:
        b = [x for x in r.get("bins", []) if x["ms_per_cell_per_hour"]]
        if not b:
            continue
        n = [(x["bin"][0] * x["bin"][1]) ** 0.5 for x in b]
        ax[0].loglog(n, [x["ms_per_cell_per_hour"] for x in b], "o-", label=f"{r['ranks']} rank(s)")
        line, = ax[1].semilogx(n, [x["its_per_step"] for x in b], "o-", label=f"{r['ranks']} rank(s), per step")
        ax[1].semilogx(n, [x["its_per_half_hour"] for x in b], "s--", color=line.get_color(),
                       label=f"{r['ranks']} rank(s), per 0.5 h simulated")
    ax[0].axhline(PHYSICELL_MS, color="k", ls="--", lw=0.8, label="PhysiCell, 10⁴ agents (3.7 ms)")
    ax[0].set_xlabel("cells (bin's geometric centre)")
    ax[0].set_ylabel("ms per cell per simulated hour")
    ax[1].set_xlabel("cells (bin's geometric centre)")
    ax[1].set_ylabel("Newton iterations")
    for x in ax:
        x.grid(True, which="both", alpha=0.3)
        x.legend()
    fig.suptitle("bench_growth: the growing cluster, cost by cell count")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def read_series(path: str) -> list[tuple]:
    """The rows of a run's series.csv (``path``: the file or its run folder) as bin_table
    takes them. A run continued with ``--restart`` writes the file anew from the
    checkpoint's rows, and its wall time goes on from the checkpoint's: the rows are one
    run, and its wall time is the sum of the pieces (less what a killed piece did after
    its last checkpoint)."""
    import csv
    f = Path(path)
    if f.is_dir():
        f = f / "series.csv"
    if not f.is_file():
        raise SystemExit(f"bench_growth: --series {path}: no series.csv there")
    with f.open() as fh:
        rows = [tuple(float(v) for v in r) for r in csv.reader(fh) if r and r[0] != "time"]
    if not rows or len(rows[0]) < 10:
        raise SystemExit(f"bench_growth: {f}: expected the growing cluster's series (10 columns: time, n_cells, "
                         "..., newton_its, wall_s)")
    return rows


def tabulate_series(a) -> None:
    """--series: the per-bin table of runs already made (e.g. cluster_large in pieces)."""
    sys.path.insert(0, str(HERE))
    from _benchlib import git_commit
    rows = []
    for path in a.series:
        s = read_series(path)
        rows.append({"run": str(path), "cells": int(s[-1][1]), "time_h": s[-1][0], "wall_s": s[-1][9],
                     "newton_its": int(sum(r[8] for r in s)), "steps": len(s),
                     "reached": {str(n): next(({"time_h": r[0], "wall_s": r[9]} for r in s if r[1] >= n), None)
                                 for n in a.targets},
                     "bins": bin_table(s)})
    print("| run | cells | t (h) | wall s | Newton its | steps | "
          + " | ".join(f"wall s to {n}" for n in a.targets) + " |")
    print("|---|---|---|---|---|---|" + "---|" * len(a.targets))
    for r in rows:
        print(f"| {r['run']} | {r['cells']} | {r['time_h']:.1f} | {r['wall_s']:.0f} | {r['newton_its']} | "
              f"{r['steps']} | "
              + " | ".join(f"{v['wall_s']:.0f}" if v else "not reached" for v in r["reached"].values()) + " |")
    print("\n| run | cells | steps | Newton its per step | per 0.5 h | wall s per step | ms per cell per simulated h |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        for b in r["bins"]:
            print(f"| {r['run']} | {b['bin'][0]:,}-{b['bin'][1]:,} | {b['steps']} | {b['its_per_step']:.1f} | "
                  f"{b['its_per_half_hour']:.1f} | {b['wall_per_step_s']:.2f} | {b['ms_per_cell_per_hour']:.1f} |")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps({"commit": git_commit(), "series": a.series, "targets": a.targets,
                                            "rows": rows}, indent=2) + "\n")
    if a.plot:
        plot([dict(r, ranks=r["run"]) for r in rows], a.plot)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="cluster", help="a cluster-kind scene (cluster, cluster_large, a file)")
    ap.add_argument("--targets", type=int, nargs="+", default=[100, 1000, 10000])
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--end", type=float, default=None,
                    help="time.end (h); default 240 for the cluster scene (its own 72 h ends too early), "
                         "else the scene's")
    ap.add_argument("--set", action="append", default=[], help="scene overrides")
    ap.add_argument("--timeout", type=int, default=3600,
                    help="seconds per run; the run then stops after its current step (killed 600 s later)")
    ap.add_argument("--json")
    ap.add_argument("--plot", help="PNG of ms per cell per simulated hour and Newton its per step against N")
    ap.add_argument("--replot", metavar="JSON", help="only redraw --plot from a JSON this script wrote")
    ap.add_argument("--series", metavar="RUN", nargs="+",
                    help="tabulate the series.csv of runs made with `hpccell run` (a run folder or the file; a run "
                         "continued with --restart counts its pieces' wall time) instead of running the scene")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.replot:
        return plot(json.loads(Path(a.replot).read_text())["rows"], a.plot or "bench_growth.png")
    if a.series:
        return tabulate_series(a)
    if a.end is None and a.scene == "cluster":
        a.end = 240.0
    if a.worker:
        return worker(a)
    sys.path.insert(0, str(HERE))
    from _benchlib import git_commit, mpirun_cmd, mpirun_env
    env = mpirun_env()
    rows = []
    for p in a.ranks:
        with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
            tmp = f.name
        cmd = mpirun_cmd(p) + [sys.executable, str(Path(__file__).resolve()), "--worker", tmp, "--scene", a.scene,
                               "--timeout", str(a.timeout), "--targets", *map(str, a.targets)] + \
            (["--end", str(a.end)] if a.end else []) + [x for s in a.set for x in ("--set", s)]
        try:
            subprocess.run(cmd, env=env, check=True, timeout=a.timeout + 600)
            row = json.loads(Path(tmp).read_text())
        except subprocess.TimeoutExpired:
            row = {"ranks": p, "stopped": f"killed {a.timeout + 600} s after the start", "reached": {}}
        os.unlink(tmp)
        rows.append(row)
        print(f"{p} rank(s): {row.get('cells', '?')} cells at t = {row.get('time_h', 0):.1f} h in "
              f"{row.get('wall_s', 0):.0f} s" + (f" (stopped: {row['stopped']})" if row.get("stopped") else ""),
              flush=True)
    print("\n| ranks | " + " | ".join(f"wall s to {n} (t h)" for n in a.targets)
          + " | cells at stop | Newton its | cells per wall hour | peak RSS per rank (MB) |")
    print("|---|" + "---|" * len(a.targets) + "---|---|---|---|")
    for r in rows:
        cells = " | ".join(f"{v['wall_s']:.0f} ({v['time_h']:.1f})" if v else "not reached"
                           for v in (r["reached"].get(str(n)) for n in a.targets))
        print(f"| {r['ranks']} | {cells} | {r.get('cells', '-')} | {r.get('newton_its', '-')} | "
              f"{r.get('cells_per_wall_hour', 0):.0f} | {r.get('peak_rss_bytes_per_rank', 0) / 2**20:.0f} |")
    print("\n| ranks | cells | steps (rejected) | Newton its per step | per 0.5 h | first solve's | re-solves per step "
          "| wall s per step | ms per cell per simulated h |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        for b in r.get("bins", []):
            print(f"| {r['ranks']} | {b['bin'][0]:,}-{b['bin'][1]:,} | {b['steps']} ({b.get('rejected', '-')}) | "
                  f"{b['its_per_step']:.1f} | {b['its_per_half_hour']:.1f} | "
                  f"{b.get('first_solve_its', float('nan')):.1f} | "
                  f"{b.get('resolves_per_step', float('nan')):.2f} | {b['wall_per_step_s']:.2f} | "
                  f"{b['ms_per_cell_per_hour']:.1f} |")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps({"commit": git_commit(), "scene": a.scene, "targets": a.targets,
                                            "end": a.end, "overrides": a.set, "rows": rows}, indent=2) + "\n")
    if a.plot:
        plot(rows, a.plot)


if __name__ == "__main__":
    main()

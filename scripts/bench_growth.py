#!/usr/bin/env python3
"""Wall time to grow the cluster scene to N cells, on 1 and 2 ranks.

    .venv/bin/python scripts/bench_growth.py --targets 100 1000 10000 --json docs/data/bench_growth.json

For each rank count, one run of the cluster scene (its defaults, plus --set overrides)
under ``mpirun -n P`` that stops when the cluster first has at least the largest target
(or at the scene's end time, or after --timeout seconds, when it stops itself after
the step under way and reports what it reached); the wall time and simulated time at
which each target was first reached, cells per wall-clock hour, Newton iterations, and
the peak resident memory per rank (max over ranks).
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


def worker(a):
    import petsc4py
    petsc4py.init([sys.argv[0]])
    from mpi4py import MPI
    from hpccell.growing import GrowingClusterRun
    from hpccell.scene import load_scene
    comm = MPI.COMM_WORLD
    sc = load_scene("cluster", ["output.every=0"] + a.set)
    run = GrowingClusterRun(sc, comm)
    t0 = time.perf_counter()
    stopped = None

    def limit():  # the run stops after the step under way (its signal path, agreed over ranks)
        run._signal = "wall limit"
    timer = threading.Timer(a.timeout, limit)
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
    out = {"ranks": comm.size, "cells": run.n_cells_total, "time_h": rows[-1][0] if rows else 0.0, "wall_s": wall,
           "newton_its": int(sum(r[8] for r in rows)), "steps": len(rows), "peak_rss_bytes_per_rank": rss,
           "reached": reached, "stopped": stopped, "cells_per_wall_hour": run.n_cells_total / (wall / 3600.0)}
    run.destroy()
    if comm.rank == 0:
        Path(a.worker).write_text(json.dumps(out))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--targets", type=int, nargs="+", default=[100, 1000, 10000])
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--set", action="append", default=[], help="scene overrides")
    ap.add_argument("--timeout", type=int, default=3600,
                    help="seconds per run; the run then stops after its current step (killed 600 s later)")
    ap.add_argument("--json")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        return worker(a)
    sys.path.insert(0, str(HERE))
    from _benchlib import mpirun_cmd, mpirun_env
    env = mpirun_env()
    rows = []
    for p in a.ranks:
        with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
            tmp = f.name
        cmd = mpirun_cmd(p) + [sys.executable, str(Path(__file__).resolve()),
               "--worker", tmp, "--timeout", str(a.timeout), "--targets", *map(str, a.targets)] + \
            [x for s in a.set for x in ("--set", s)]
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
    print(f"\n| ranks | " + " | ".join(f"wall s to {n} (t h)" for n in a.targets)
          + " | cells at stop | Newton its | cells per wall hour | peak RSS per rank (MB) |")
    print("|---|" + "---|" * len(a.targets) + "---|---|---|---|")
    for r in rows:
        cells = " | ".join(f"{v['wall_s']:.0f} ({v['time_h']:.1f})" if v else "not reached"
                           for v in (r["reached"].get(str(n)) for n in a.targets))
        print(f"| {r['ranks']} | {cells} | {r.get('cells', '-')} | {r.get('newton_its', '-')} | "
              f"{r.get('cells_per_wall_hour', 0):.0f} | {r.get('peak_rss_bytes_per_rank', 0) / 2**20:.0f} |")
    if a.json:
        sys.path.insert(0, str(HERE))
        from _benchlib import git_commit
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps({"commit": git_commit(), "targets": a.targets, "overrides": a.set,
                                            "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()

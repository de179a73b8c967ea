#!/usr/bin/env python3
"""Growth against external pressure (MODEL.md §5's stress feedback): the cluster scene
under a pressure of 0, 5, 10 and 20 kPa on its exposed surface, with the life-cycle's
pressure rules switched on, and the fitted growth rate next to the reference levels.

    .venv/bin/python scripts/pressure_study.py --json docs/data/pressure_study.json

Each pressure is one serial run (in its own process, with a timeout) of the cluster scene
from one cell to ``--end`` hours, with quiescence above ``--p-q`` kPa and a death hazard
rising above ``--p-d``. The growth rate is the least-squares slope of ln N(t) over the
second half of the run (1/h); a run the solver refuses is reported with its reason and
the rate up to that point. Reference (MODEL.md §5): spheroid growth is inhibited by a
solid stress of about 6-16 kPa (Helmlinger et al. 1997) and strongly reduced by an
osmotic 10 kPa (Montel et al. 2011).
"""
import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))


def worker(a):
    import petsc4py
    petsc4py.init([sys.argv[0]])
    from mpi4py import MPI
    from hpccell.growing import GrowingClusterRun
    from hpccell.scene import load_scene
    sc = load_scene("cluster", [f"time.end={a.end}", f"confinement.external_pressure={a.pressure}",
                                f"lifecycle.quiescence_pressure={a.p_q}", f"lifecycle.death_pressure={a.p_d}",
                                f"lifecycle.death_slope={a.death_slope}", f"lifecycle.seed={a.seed}",
                                "output.every=0"] + a.set)
    run = GrowingClusterRun(sc, MPI.COMM_WORLD)
    t0 = time.perf_counter()
    stopped = None
    try:
        run.run(writers=False)
    except Exception as exc:  # noqa: BLE001 - a refusal is a result here
        stopped = f"{type(exc).__name__}: {exc}"
    rows = run.series_rows
    out = {"pressure_kPa": a.pressure, "seed": a.seed, "wall_s": time.perf_counter() - t0, "stopped": stopped,
           "time_h": [r[0] for r in rows], "n_cells": [r[1] for r in rows], "n_quiescent": [r[4] for r in rows],
           "n_deaths": [r[3] for r in rows], "mean_pressure_kPa": [r[6] for r in rows],
           "newton_its": int(sum(r[8] for r in rows))}
    run.destroy()
    Path(a.worker).write_text(json.dumps(out))


def growth_rate(t, n) -> float:
    t, n = np.asarray(t, float), np.asarray(n, float)
    if len(t) < 4:
        return float("nan")
    late = t >= t[-1] / 2
    return float(np.polyfit(t[late], np.log(n[late]), 1)[0])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pressures", type=float, nargs="+", default=[0.0, 5.0, 10.0, 20.0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1])
    ap.add_argument("--end", type=float, default=48.0, help="hours")
    ap.add_argument("--p-q", type=float, default=10.0, help="quiescence pressure (kPa)")
    ap.add_argument("--p-d", type=float, default=15.0, help="death pressure (kPa)")
    ap.add_argument("--death-slope", type=float, default=0.01, help="death hazard per kPa above p_d (1/(h kPa))")
    ap.add_argument("--set", action="append", default=[], help="more scene overrides")
    ap.add_argument("--timeout", type=int, default=1800, help="seconds per run")
    ap.add_argument("--json")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--pressure", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--seed", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        return worker(a)
    from _benchlib import git_commit, mpirun_env
    rows = []
    for p in a.pressures:
        for seed in a.seeds:
            with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
                tmp = f.name
            cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", tmp, "--pressure", str(p), "--seed",
                   str(seed), "--end", str(a.end), "--p-q", str(a.p_q), "--p-d", str(a.p_d), "--death-slope",
                   str(a.death_slope)] + [x for s in a.set for x in ("--set", s)]
            try:
                subprocess.run(cmd, env=mpirun_env(), check=True, timeout=a.timeout, capture_output=True)
                r = json.loads(Path(tmp).read_text())
            except subprocess.TimeoutExpired:
                r = {"pressure_kPa": p, "seed": seed, "stopped": f"timeout after {a.timeout} s", "time_h": [],
                     "n_cells": [], "n_quiescent": [], "n_deaths": [], "mean_pressure_kPa": []}
            except subprocess.CalledProcessError as exc:
                r = {"pressure_kPa": p, "seed": seed, "stopped": f"crashed: {exc.stderr.decode()[-400:]}",
                     "time_h": [], "n_cells": [], "n_quiescent": [], "n_deaths": [], "mean_pressure_kPa": []}
            Path(tmp).unlink(missing_ok=True)
            r["growth_rate_per_h"] = growth_rate(r["time_h"], r["n_cells"])
            rows.append(r)
            last = (lambda k: r[k][-1] if r[k] else None)
            print(f"p = {p:5.1f} kPa seed {seed}: {last('n_cells')} cells at t = {last('time_h')} h, "
                  f"rate {r['growth_rate_per_h']:.4f}/h, mean cell pressure {last('mean_pressure_kPa')} kPa"
                  + (f"  [{r['stopped']}]" if r["stopped"] else ""), flush=True)
    free = np.nanmean([r["growth_rate_per_h"] for r in rows if r["pressure_kPa"] == 0.0] or [np.nan])
    print("\n| external pressure (kPa) | cells at end | t end (h) | growth rate (1/h) | relative to 0 kPa "
          "| mean cell pressure (kPa) | quiescent at end | deaths | status |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        g = r["growth_rate_per_h"]
        last = (lambda k: r[k][-1] if r[k] else float("nan"))
        print(f"| {r['pressure_kPa']:g} | {last('n_cells')} | {last('time_h'):.1f} | {g:.4f} | {g / free:.2f} | "
              f"{last('mean_pressure_kPa'):.2f} | {last('n_quiescent')} | {last('n_deaths')} | "
              f"{'ok' if not r['stopped'] else r['stopped'][:80]} |")
    print(f"\nreference (MODEL.md §5): growth inhibited by 6-16 kPa solid stress (Helmlinger 1997), strongly "
          f"reduced by an osmotic 10 kPa (Montel 2011); here quiescence above p_q = {a.p_q:g} kPa, death rising "
          f"above p_d = {a.p_d:g} kPa")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps({"commit": git_commit(), "end_h": a.end, "p_q": a.p_q, "p_d": a.p_d,
                                            "death_slope": a.death_slope, "overrides": a.set, "rows": rows},
                                           indent=2) + "\n")


if __name__ == "__main__":
    main()

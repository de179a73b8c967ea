#!/usr/bin/env python3
"""Newton iterations of the two-cell run for several adhesion smoothing widths (and any
other --set variations), one rank.

    .venv/bin/python scripts/bench_two_cells.py --json docs/data/bench_two_cells.json

For each variant: whether the run finished, total and per-step Newton iterations, step
cuts, re-solves for nodes that left the neighbour-list skin, neighbour-list builds, wall time, and the step
at which it stopped if it did.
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

from hpccell.scene import load_scene  # noqa: E402
from hpccell.simulation import StepFailure  # noqa: E402
from hpccell.twocells import TwoCellRun  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--smoothing", type=float, nargs="+", default=[0.0, 0.1, 0.3])
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="extra scene overrides")
    ap.add_argument("--json")
    a = ap.parse_args()
    rows = []
    for w in a.smoothing:
        sc = load_scene("two_cells", a.overrides + [f"adhesion.smoothing={w}", "output.every=0"])
        run = TwoCellRun(sc, MPI.COMM_SELF)
        t0 = time.perf_counter()
        stopped = None
        try:
            run.run(writers=False)
        except StepFailure as exc:
            stopped = str(exc)
        wall = time.perf_counter() - t0
        s = run.summary()
        run.destroy()
        its = [r.newton_its for r in run.records]
        rows.append({"smoothing_um": w, "finished": stopped is None, "stopped": stopped,
                     "steps_done": len(its), "steps": sc.loading.steps, "newton_its": sum(its),
                     "max_its_per_step": max(its, default=0), "its_per_step": its, "step_cuts": s["step_cuts"],
                     "skin_resolves": s["skin_resolves"], "list_builds": s["neighbour_list_builds"],
                     "wall_s": wall})
    print(f"{'w (µm)':>7} {'finished':>8} {'steps':>9} {'Newton its':>10} {'max/step':>8} {'cuts':>5} "
          f"{'re-solves':>9} {'wall s':>7}")
    for r in rows:
        print(f"{r['smoothing_um']:7.2f} {str(r['finished']):>8} {r['steps_done']:4d}/{r['steps']:<4d} "
              f"{r['newton_its']:10d} {r['max_its_per_step']:8d} {r['step_cuts']:5d} {r['skin_resolves']:9d} "
              f"{r['wall_s']:7.1f}")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps({"overrides": a.overrides, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()

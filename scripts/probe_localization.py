#!/usr/bin/env python3
"""Where a growing cluster's Newton iterations go, cell by cell: every cell's residual
norm at every Newton iterate of a run continued from a checkpoint, on one rank.

    .venv/bin/python scripts/probe_localization.py out/cluster/checkpoints/ckpt_00000200.h5 \\
        --until 90.5 --json localization.json [--set contact.local_solves=8]

For each iterate: ‖F‖, how many cells hold 90 % of ‖F‖², how many cells' residual
exceeds 1 and 0.1 nN (docs/lifecycle.md#local-solves). Prints a table per solve and
writes them all as JSON.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv=None) -> int:
    from _benchlib import continuation_parser, continue_run
    a = continuation_parser(__doc__.split("\n\n")[0], "write the iterates' statistics here").parse_args(argv)
    from mpi4py import MPI
    if MPI.COMM_WORLD.size != 1:
        print("probe_localization: one rank only (the residual rows are read as the store's nodes)", file=sys.stderr)
        return 2
    from hpccell import cluster as C
    from hpccell import solver as S
    record, current = [], {}
    before = C.ClusterRun._before_solve
    function = S.NonlinearSolver._function

    def before_solve(self, x, guess):
        current["run"] = self
        record.append([])
        return before(self, x, guess)

    def residual(self, snes, X, F):
        function(self, snes, X, F)
        run = current.get("run")
        if run is None or run.solver is not self or not record:
            return  # a local solve's own subproblem
        f = F.getArray(readonly=True).reshape(-1, 3)
        ptr = run.store.node_ptr
        r = np.sqrt(np.add.reduceat(np.einsum("ij,ij->i", f, f), ptr[:-1]))
        s = np.sort(r)[::-1]
        total = float((s * s).sum())
        k90 = int(np.searchsorted(np.cumsum(s * s), 0.9 * total)) + 1
        record[-1].append({"norm": total ** 0.5, "cells": len(s), "hold_90": k90,
                           "above_1": int((s > 1).sum()), "above_0.1": int((s > 0.1).sum())})

    C.ClusterRun._before_solve = before_solve
    S.NonlinearSolver._function = residual
    status = continue_run(a)
    for k, solve in enumerate(record):
        print(f"\nstep {k + 1}: {len(solve)} residual evaluations (its solves one after the other)")
        print("| iterate | ‖F‖ (nN) | cells holding 90 % of ‖F‖² | above 1 nN | above 0.1 nN |")
        print("|---|---|---|---|---|")
        for i, e in enumerate(solve):
            print(f"| {i} | {e['norm']:.3g} | {e['hold_90']} of {e['cells']} | {e['above_1']} | {e['above_0.1']} |")
    if a.json:
        Path(a.json).write_text(json.dumps({"checkpoint": a.checkpoint, "until": a.until, "overrides": a.set,
                                            "steps": record}, indent=1))
    return status


if __name__ == "__main__":
    sys.exit(main())

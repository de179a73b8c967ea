#!/usr/bin/env python3
"""Every Newton solve of a run continued from a checkpoint, on any rank count: its
residual norms, each iteration's linear-solve exit, the Newton step's length before the
step bound, and how the residual is spread over the cells.

    mpirun -n 2 .venv/bin/python scripts/probe_solves.py OUT/checkpoints/ckpt_00000301.h5 \\
        --until 115.5 --json solves.json [--set contact.local_solves=0]

For each iterate of a global solve (those of the whole cluster, not the local ones):
‖F‖, the fewest cells holding 50 / 80 / 90 / 99 % of ‖F‖², and the cells whose residual
norm exceeds 1 % and 10 % of the largest cell's (docs/lifecycle.md#hot-share). Local
solves are listed by their size, iterations and residual norms. Prints a table per
global solve (rank 0) and writes every solve as JSON.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

SHARES = (0.5, 0.8, 0.9, 0.99)


def _spread(mpi, f: np.ndarray, dof_ptr: np.ndarray) -> list[int]:
    """Collective. The fewest cells holding each of SHARES of ‖F‖², and the cells above
    1 % and 10 % of the largest cell's residual norm."""
    r2 = np.add.reduceat(f * f, dof_ptr[:-1]) if len(dof_ptr) > 1 else np.zeros(0)
    every = np.sort(np.concatenate(mpi.allgather(r2)))[::-1]
    if not len(every) or every[0] <= 0.0:
        return [0] * (len(SHARES) + 2)
    c = np.cumsum(every) / every.sum()
    return [int(np.searchsorted(c, q)) + 1 for q in SHARES] + \
        [int((every > 1e-4 * every[0]).sum()), int((every > 1e-2 * every[0]).sum())]


def main(argv=None) -> int:
    from _benchlib import continuation_parser, continue_run
    a = continuation_parser(__doc__.split("\n\n")[0], "write every solve's record here").parse_args(argv)
    from mpi4py import MPI
    from petsc4py import PETSc

    from hpccell import cellpc, descent
    from hpccell import solver as S
    solves = []

    def solve(self, x_local, watch=True):
        rec = {"dofs": self.layout.n_global, "norms": [], "exits": [], "step": [], "spread": []}
        whole = self.cells is not None and self.cells.held_dofs is None

        def monitor(snes, its, fnorm):
            rec["norms"].append(float(fnorm))
            if whole:
                rec["spread"].append(_spread(self.mpi, snes.getFunction()[0].getArray(readonly=True),
                                             self.cells.dof_ptr))
        self.snes.cancelMonitor()
        self.snes.setMonitor(monitor)
        if self.cells is not None:
            self.system.krylov.probe_record = rec
        res = solve.inner(self, x_local, watch)
        rec["global"] = whole
        rec["reason"] = res.reason
        solves.append(rec)
        return res
    solve.inner = S.NonlinearSolver.solve
    S.NonlinearSolver.solve = solve

    def ksolve(self, ksp, b, x):
        before = dict(self.exits)
        ksolve.inner(self, ksp, b, x)
        rec = getattr(self, "probe_record", None)
        if rec is not None:
            rec["exits"].append("+".join(k for k in self.exits if self.exits[k] != before[k]))
    ksolve.inner = cellpc.TruncatedCG.solve
    cellpc.TruncatedCG.solve = ksolve

    def precheck(self, Y):
        rec = getattr(self.solver.system.krylov, "probe_record", None) if self.solver.cells is not None else None
        if rec is not None:
            rec["step"].append(float(Y.norm(PETSc.NormType.NORM_INFINITY)))
        return precheck.inner(self, Y)
    precheck.inner = descent.DescentGuard.precheck
    descent.DescentGuard.precheck = precheck

    comm = MPI.COMM_WORLD
    status = continue_run(a, comm)
    if comm.rank == 0:
        glob = [r for r in solves if r["global"]]
        print(f"{len(glob)} global solves ({sum(len(r['norms']) - 1 for r in glob)} Newton iterations), "
              f"{len(solves) - len(glob)} local ones ({sum(len(r['norms']) - 1 for r in solves if not r['global'])})")
        for r in glob:
            print(f"\nglobal solve, {r['dofs']} DOFs: {r['reason']}")
            print("| it | ‖F‖ (nN) | step (µm) | linear exit | cells for 50/80/90/99 % of ‖F‖² | above 1 % / 10 % |")
            print("|---|---|---|---|---|---|")
            for k, (n, s) in enumerate(zip(r["norms"], r["spread"])):
                step = f"{r['step'][k]:.3g}" if k < len(r["step"]) else ""
                ex = r["exits"][k] if k < len(r["exits"]) else ""
                print(f"| {k} | {n:.3g} | {step} | {ex} | {'/'.join(map(str, s[:4]))} | {s[4]} / {s[5]} |")
        if a.json:
            command = ["probe_solves.py", a.checkpoint, "--until", str(a.until)]
            for s in a.set:
                command += ["--set", s]
            Path(a.json).write_text(json.dumps({"command": " ".join(command), "ranks": comm.size,
                                                "solves": solves}, indent=0))
    return status


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""Where a cluster's memory goes: peak resident memory per rank and per cell, PETSc's
and numpy's shares, a table by structure and the peaks of each phase of a step.

    # a growing cluster continued from a checkpoint for K steps, on P ranks
    .venv/bin/python scripts/bench_memory.py --checkpoint OUT/checkpoints/ckpt_00000300.h5 --steps 3 --ranks 2
    # a pressed lattice of n³ cells, its first whole step (1 h)
    .venv/bin/python scripts/bench_memory.py --lattice 16 --ranks 1
    # a cluster grown from one cell: the ranks' peak resident memory when it first has N cells
    .venv/bin/python scripts/bench_memory.py --grow --targets 300 1000 3000 --ranks 2
    # any of them: --json docs/data/bench_memory_X.json, --set section.key=value

Per rank it reports the peak resident memory (VmHWM from /proc/self/status) before the
run is built and at the end, the Python/numpy share (``tracemalloc``: numpy registers its
buffers there), PETSc's own allocations (PetscMallocGetMaximumUsage: PETSc tracks them
under ``-malloc_debug``, which this benchmark sets), what glibc keeps without using it
(mallinfo2's free bytes in the heap), and

* a **table by structure**: every numpy array and PETSc matrix reachable from the run
  object, summed by what it is for (the Newton matrix, the preconditioner's matrix,
  their copies, the cell-block factors, the coarse space, the pattern and the terms'
  maps, the terms' other arrays, neighbour lists and contact candidates, the halo, the
  cell store, the series and lineage held in memory), at the moment of the largest
  Python memory during a Krylov solve (when every matrix of a Newton iteration is alive);
  a PETSc matrix counts its values and column indices (nonzeros allocated × 12 bytes,
  plus row pointers);
* the **phases**: for each phase of a step (the neighbour lists and the pattern, the
  Jacobian, the cell-block set-up, the Krylov solve with the preconditioner's set-up, a
  local solve, the life-cycle events, a checkpoint), its calls, the largest rise of the
  resident peak during one call, and the largest Python/numpy peak above the memory at
  its start.

The grow mode reports, for each target, the sum over the ranks of VmHWM when the
cluster first had that many cells, and that sum per cell; outputs are off as in
bench_growth.py. JSON (``--json``) and a table.
"""
from __future__ import annotations

import argparse
import ctypes
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

#: what each reachable array or matrix is for: the first pattern its attribute path
#: matches (the paths are those of the run object's attributes: a structure that is
#: renamed falls into "other", which the table lists by path)
CATEGORIES = [
    ("Newton matrix", r"solver\.(A\b|vals\b)|system\.(A\b|vals\b|A_op\b)|buffers\._bufs\['A'\]"),
    ("preconditioner matrix", r"solver\.(Pm\b|pvals\b)|system\.(Pm\b|pvals\b|P_op\b)|buffers\._bufs\['P'\]"),
    ("matrix copies without zeros", r"solver\._nonzero"),
    ("cell-block factors", r"blocks\.(factors|_buffers)|\.fine\.|\.factors\b"),
    ("coarse space", r"prolongation|coarse|_qex|\.Q\b"),
    ("pattern", r"\.pattern\b|pattern\.|ghost_plan|_zero_pos|_diag_pos|fixed_dofs|problem\.static|_candidates|"
                r"_fixed_mask"),
    ("terms' maps", r"kmap|_maps\b|_static_maps|bmap"),
    ("contact candidates and lists", r"terms\[\d+\]\.(cand_|pts|wts|areas|tris|edge_of|local|slave|_dep|_found|"
                                     r"_lower)|\.pairs\b|contact"),
    ("terms' other arrays", r"terms\[\d+\]|_terms\["),
    ("halo and ghost exchange", r"\.halo\b|\.ext\b|exchange|_topology|\.view\b|cell_of_ext"),
    ("cell store", r"\.store\b"),
    ("series, lineage and statistics", r"series_rows|\.pop\b|step_stats|records"),
    ("solver vectors and work", r"solver\.|krylov|guard"),
]


def vm() -> dict:
    """VmRSS and VmHWM of this process (bytes)."""
    out = {}
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(("VmRSS", "VmHWM")):
                k, v = line.split(":")
                out[k] = int(v.split()[0]) * 1024
    return out


class _Mallinfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                "fsmblks", "uordblks", "fordblks", "keepcost")]


def mallinfo() -> dict | None:
    """glibc's mallinfo2 (bytes): heap size, mmapped, in use, free in the heap."""
    try:
        f = ctypes.CDLL("libc.so.6").mallinfo2
    except (OSError, AttributeError):
        return None
    f.restype = _Mallinfo2
    m = f()
    return {"heap": m.arena, "mmapped": m.hblkhd, "in_use": m.uordblks + m.hblkhd, "free_in_heap": m.fordblks}


def petsc_malloc(PETSc) -> dict:
    lib = ctypes.CDLL(PETSc.__file__)
    cur, mx = ctypes.c_double(), ctypes.c_double()
    lib.PetscMallocGetCurrentUsage(ctypes.byref(cur))
    lib.PetscMallocGetMaximumUsage(ctypes.byref(mx))
    return {"current": cur.value, "max": mx.value}


def mat_bytes(A) -> int:
    """A PETSc matrix's values and column indices (and row pointers) as allocated."""
    import numpy as np
    from petsc4py import PETSc
    try:
        info = A.getInfo(PETSc.Mat.InfoType.LOCAL)  # local: the snapshot is per rank
        rows = A.getLocalSize()[0]
        isz = np.dtype(PETSc.IntType).itemsize
        bs = max(A.getBlockSize(), 1)
        if "baij" in A.getType():
            return int(info["nz_allocated"] * 8 + info["nz_allocated"] / (bs * bs) * isz + rows / bs * isz)
        return int(info["nz_allocated"] * (8 + isz) + rows * isz)
    except Exception:  # noqa: BLE001 - a shell or destroyed matrix: nothing of its own
        return 0


def walk(obj, PETSc, np):
    """Every numpy array (by its base buffer, once) and PETSc matrix reachable from obj
    through attributes, dicts, lists and tuples: [(path, bytes)], each under its
    shortest path (breadth first)."""
    from collections import deque
    out, seen = [], set()
    stack = deque([(obj, "run", 0)])
    while stack:
        o, path, depth = stack.popleft()
        if depth > 12 or isinstance(o, (int, float, str, bytes, bool, type(None), type)):
            continue
        if isinstance(o, np.ndarray):
            base = o
            while isinstance(base.base, np.ndarray):
                base = base.base
            if id(base) not in seen:
                seen.add(id(base))
                out.append((path, int(base.nbytes)))
            continue
        if id(o) in seen:
            continue
        seen.add(id(o))
        if isinstance(o, PETSc.Mat):
            out.append((path, mat_bytes(o)))
            continue
        if isinstance(o, PETSc.Object):
            continue
        if isinstance(o, dict):
            items = [(f"{path}[{k!r}]", v) for k, v in o.items()]
        elif isinstance(o, (list, tuple)):
            if len(o) > 64 and all(isinstance(v, tuple) for v in o[:8]):
                # a list of records (series rows, events): their size, not each one
                out.append((path, sum(sys.getsizeof(v) + sum(sys.getsizeof(w) for w in v) for v in o)
                            + sys.getsizeof(o)))
                continue
            items = [(f"{path}[{i}]", v) for i, v in enumerate(o)]
        elif hasattr(o, "__dict__") and type(o).__module__.split(".")[0] in ("hpccell", "decomposition"):
            # the project's own objects only (not numba's dispatchers, PETSc's or MPI's)
            items = [(f"{path}.{k}", v) for k, v in vars(o).items()]
        else:
            continue
        stack.extend((v, p, depth + 1) for p, v in items)
    return out


def categorise(items) -> tuple[dict, list]:
    by = {name: 0 for name, _ in CATEGORIES}
    by["other"] = 0
    other = []
    for path, b in items:
        for name, pat in CATEGORIES:
            if re.search(pat, path):
                by[name] += b
                break
        else:
            by["other"] += b
            other.append((path, b))
    other.sort(key=lambda r: -r[1])
    return by, other[:12]


# -- the worker (under mpirun) ------------------------------------------------------------
class Probe:
    """The phases' peaks and the snapshot by structure, for one rank."""

    def __init__(self, np, PETSc, tracemalloc):
        self.np, self.PETSc, self.tm = np, PETSc, tracemalloc
        self.phases: dict[str, list] = {}
        self.depth = 0
        self.run = None
        self.best = -1
        self.snapshot = None

    def wrap(self, owner, name: str, label: str) -> None:
        f = getattr(owner, name, None)
        if f is None:
            return
        probe = self

        def wrapped(*a, **k):
            hwm0, cur0 = vm()["VmHWM"], probe.tm.get_traced_memory()[0]
            if probe.depth == 0:
                probe.tm.reset_peak()
            probe.depth += 1
            try:
                return f(*a, **k)
            finally:
                probe.depth -= 1
                hwm1 = vm()["VmHWM"]
                peak = probe.tm.get_traced_memory()[1]
                s = probe.phases.setdefault(label, [0, 0, 0])
                s[0] += 1
                s[1] = max(s[1], hwm1 - hwm0)
                s[2] = max(s[2], peak - cur0)
        setattr(owner, name, wrapped)

    def maybe_snapshot(self) -> None:
        cur = self.tm.get_traced_memory()[0]
        if self.run is None or cur <= self.best:
            return
        self.best = cur
        self.snapshot = walk(self.run, self.PETSc, self.np)


def instrument(probe: Probe) -> None:
    """Wrap the phases of a step (those that exist in this tree: the benchmark measures
    trees before and after a change) and take the snapshot by structure after each
    Krylov solve."""
    import importlib
    phases = [("hpccell.cluster", "ClusterRun", "_refresh", "neighbour lists and pattern"),
              ("hpccell.solver", "NonlinearSolver", "_jacobian", "Jacobian"),
              ("hpccell.cellpc", "CellBlocks", "setUp", "cell-block set-up"),
              ("hpccell.cellpc", "TwoLevelPC", "setUp", "preconditioner set-up"),
              ("hpccell.cluster", None, "solve_region", "local solve"),
              ("hpccell.growing", "GrowingClusterRun", "_events", "life-cycle events"),
              ("hpccell.growing", "GrowingClusterRun", "write_checkpoint", "checkpoint")]
    for mod, cls, name, label in phases:
        m = importlib.import_module(mod)
        owner = m if cls is None else getattr(m, cls, None)
        if owner is not None:
            probe.wrap(owner, name, label)
    P = importlib.import_module("hpccell.cellpc")
    krylov = getattr(P, "TruncatedCG", None)
    if krylov is not None:
        orig = krylov.solve

        def solve(self, ksp, b, x):
            out = orig(self, ksp, b, x)
            probe.maybe_snapshot()
            return out
        krylov.solve = solve
        probe.wrap(krylov, "solve", "Krylov solve (with the PC set-up)")


def worker(a) -> None:
    if a.mmap_threshold:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, int(a.mmap_threshold))  # M_MMAP_THRESHOLD (fixed: no dynamic growth)
        libc.mallopt(-1, int(a.mmap_threshold))  # M_TRIM_THRESHOLD
    import tracemalloc
    tracemalloc.start()
    import petsc4py
    petsc4py.init([sys.argv[0], "-malloc_debug"])
    import numpy as np
    from mpi4py import MPI
    from petsc4py import PETSc
    comm = MPI.COMM_WORLD
    probe = Probe(np, PETSc, tracemalloc)
    instrument(probe)
    sets = ["output.every=0", "checkpoint.every=0", "checkpoint.minutes=0"] + a.set
    before = vm()
    reached = {}
    if a.lattice:
        from hpccell.lattice import LatticeRun
        from hpccell.scene import load_scene
        sc = load_scene("lattice", [f"lattice.n={a.lattice}"] + sets)
        run = LatticeRun(sc, comm)
        probe.run = run
        run.start(writers=False)
        for _ in range(a.steps):
            run.step()
    else:
        from hpccell.growing import GrowingClusterRun
        from hpccell.scene import load_scene
        if a.checkpoint:
            from hpccell import checkpoint as ckpt
            from hpccell.scene import load_stored_scene
            meta = ckpt.read_meta(a.checkpoint, comm)
            sc, _ = load_stored_scene(meta["scene"], str(a.checkpoint), sets)
            run = GrowingClusterRun.from_checkpoint(sc, comm, a.checkpoint)
        else:
            sc = load_scene(a.scene, sets + ([f"time.end={a.end}"] if a.end else []))
            run = GrowingClusterRun(sc, comm)
        probe.run = run
        run.start(writers=False)
        targets = sorted(a.targets or [])
        k = 0
        while not run.done and (k < a.steps if a.checkpoint else True):
            run.step()
            k += 1
            n = run.n_cells_total
            hwm = comm.allreduce(vm()["VmHWM"])
            for t in targets:
                if n >= t and str(t) not in reached:
                    reached[str(t)] = {"cells": n, "hwm_sum_bytes": hwm, "per_cell_bytes": hwm / n,
                                       "time_h": run.clock.t}
            if targets and n >= targets[-1]:
                break
    end = vm()
    by, other = categorise(probe.snapshot or [])
    cells_own = int(run.store.n_cells)
    rank = {"rank": comm.rank, "own_cells": cells_own, "vm_before": before, "vm_end": end,
            "tracemalloc_peak": tracemalloc.get_traced_memory()[1], "petsc_malloc": petsc_malloc(PETSc),
            "mallinfo": mallinfo(), "by_structure": by, "other_largest": other,
            "phases": {k: {"calls": v[0], "hwm_rise_bytes": v[1], "python_peak_bytes": v[2]}
                       for k, v in probe.phases.items()}}
    ranks = comm.gather(rank)
    cells = int(run.n_cells_total)
    run.destroy()
    if comm.rank == 0:
        Path(a.worker).write_text(json.dumps({"cells": cells, "ranks": ranks, "reached": reached}))


# -- the driver -----------------------------------------------------------------------------
def mb(b: float) -> str:
    return f"{b / 2**20:,.1f}"


def table(res: dict) -> None:
    ranks, cells = res["ranks"], res["cells"]
    hwm = sum(r["vm_end"]["VmHWM"] for r in ranks)
    base = sum(r["vm_before"]["VmHWM"] for r in ranks)
    print(f"\n{res['case']}: {cells:,} cells on {len(ranks)} rank(s); peak resident {mb(hwm)} MB in all "
          f"({hwm / cells / 1e3:,.0f} kB per cell; {(hwm - base) / cells / 1e3:,.0f} kB per cell above the "
          f"{mb(base)} MB of the processes before the run)")
    print("\n| rank | own cells | VmHWM MB | before the run | Python/numpy peak | PETSc max | glibc free in heap |")
    print("|---|---|---|---|---|---|---|")
    for r in ranks:
        mi = r["mallinfo"] or {}
        print(f"| {r['rank']} | {r['own_cells']} | {mb(r['vm_end']['VmHWM'])} | {mb(r['vm_before']['VmHWM'])} | "
              f"{mb(r['tracemalloc_peak'])} | {mb(r['petsc_malloc']['max'])} | {mb(mi.get('free_in_heap', 0))} |")
    print("\n| structure (at the largest Krylov-solve snapshot) | MB, all ranks | kB per cell |")
    print("|---|---|---|")
    names = list(ranks[0]["by_structure"])
    for name in names:
        b = sum(r["by_structure"].get(name, 0) for r in ranks)
        print(f"| {name} | {mb(b)} | {b / cells / 1e3:,.1f} |")
    tot = sum(sum(r["by_structure"].values()) for r in ranks)
    print(f"| **all reachable** | {mb(tot)} | {tot / cells / 1e3:,.1f} |")
    if ranks[0]["other_largest"]:
        print("\nlargest 'other' (rank 0): " + ", ".join(f"{p} {mb(b)} MB" for p, b in ranks[0]["other_largest"][:6]))
    print("\n| phase | calls (rank 0) | largest rise of VmHWM in one call, MB (max over ranks) | "
          "largest Python peak above its start, MB |")
    print("|---|---|---|---|")
    for name in ranks[0]["phases"]:
        ph = [r["phases"].get(name, {"calls": 0, "hwm_rise_bytes": 0, "python_peak_bytes": 0}) for r in ranks]
        print(f"| {name} | {ph[0]['calls']} | {mb(max(p['hwm_rise_bytes'] for p in ph))} | "
              f"{mb(max(p['python_peak_bytes'] for p in ph))} |")
    if res.get("reached"):
        print("\n| cells (first reached) | simulated h | VmHWM, all ranks (MB) | per cell (kB) |")
        print("|---|---|---|---|")
        for t, v in res["reached"].items():
            print(f"| {v['cells']:,} (target {t}) | {v['time_h']:.2f} | {mb(v['hwm_sum_bytes'])} | "
                  f"{v['per_cell_bytes'] / 1e3:,.0f} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--checkpoint", help="continue a growing cluster from this checkpoint")
    g.add_argument("--lattice", type=int, metavar="N", help="a pressed lattice of N³ cells")
    g.add_argument("--grow", action="store_true", help="grow the scene from one cell to the largest --targets")
    ap.add_argument("--scene", default="cluster_large", help="--grow: the scene (default cluster_large)")
    ap.add_argument("--end", type=float, help="--grow: time.end (h)")
    ap.add_argument("--targets", type=int, nargs="+", default=[300, 1000, 3000])
    ap.add_argument("--steps", type=int, default=1, help="steps (lattice: loading steps of 1 h; checkpoint: steps)")
    ap.add_argument("--ranks", type=int, default=1)
    ap.add_argument("--set", action="append", default=[], help="scene overrides section.key=value")
    ap.add_argument("--timeout", type=int, default=7200)
    ap.add_argument("--mmap-threshold", type=int, default=0,
                    help="glibc's M_MMAP_THRESHOLD and M_TRIM_THRESHOLD (bytes) set in each rank first (0: glibc's)")
    ap.add_argument("--json")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        worker(a)
        return 0
    sys.path.insert(0, str(HERE))
    from _benchlib import machine, mpirun_cmd, mpirun_env
    load0 = os.getloadavg()[0]
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
        tmp = f.name
    args = [x for s in a.set for x in ("--set", s)] + ["--steps", str(a.steps),
                                                       "--mmap-threshold", str(a.mmap_threshold)]
    if a.checkpoint:
        args += ["--checkpoint", a.checkpoint]
        case = f"checkpoint {a.checkpoint}, {a.steps} step(s)"
    elif a.lattice:
        args += ["--lattice", str(a.lattice)]
        case = f"lattice {a.lattice}³, {a.steps} step(s)"
    else:
        args += ["--grow", "--scene", a.scene, "--targets", *map(str, a.targets)] + \
            (["--end", str(a.end)] if a.end else [])
        case = f"{a.scene} grown from one cell to {max(a.targets)} cells"
    cmd = mpirun_cmd(a.ranks) + [sys.executable, str(Path(__file__).resolve()), "--worker", tmp] + args
    subprocess.run(cmd, env=mpirun_env(), check=True, timeout=a.timeout)
    res = json.loads(Path(tmp).read_text())
    os.unlink(tmp)
    res["case"] = case
    table(res)
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps({"machine": machine(load0), "case": case, "ranks": a.ranks,
                                            "set": a.set, **res}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""A matrix of numerically hard cases: does each converge, or is it cleanly refused?

    .venv/bin/python scripts/stress.py                    # all cases, 1 rank, docs/data/stress.json
    .venv/bin/python scripts/stress.py --ranks 2          # the same under mpirun -n 2
    .venv/bin/python scripts/stress.py --cases compression80 --json /tmp/s.json

Every case runs in its own process (``mpirun -n P`` with --ranks P > 1) under a wall-clock
limit (--timeout, seconds per case), so that a hang is reported as ``hang`` instead of
freezing the script. Outcomes:

* ``converged``: the run reached its end;
* ``refused``: it stopped with :class:`hpccell.simulation.StepFailure` (the step control
  ran out of cuts) or the scene was rejected by validation (:class:`hpccell.scene.SceneError`);
  the message is kept as ``reason``;
* ``crash``: any other exception (its type, message and the innermost traceback frames
  are kept) or a process that died without a result;
* ``hang``: no result within the time limit, and no step attempt finished in its last
  max(30 s, a quarter of the limit) (or none ever): stuck, or extremely slow (on an
  oversubscribed machine busy-waiting MPI ranks can slow a run 100-fold); the ranks'
  Python stacks, dumped 5 s before the kill, are in ``stderr_tail``;
* ``timeout``: no result within the time limit, but still taking steps: too slow;
* ``nan``: converged or refused, but some position is not finite.

Exit status 1 when any case crashed, hung, timed out or has a NaN (the JSON is written
all the same).

Per case: the number of step cuts (rejected step attempts), Newton iterations (all
attempts, and those of rejected attempts), the minimum tet Jacobian J = det F =
vol(x-tet)/vol(X-tet) over every tet at the end (or at the refusal: the last accepted
state), whether every position is finite, cells at the end, the simulated time reached,
the wall time of the run (and of the whole process).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

def _times(key: str, factor: float):
    """An override ``key=factor x the scene's own value`` (so the case follows the scene's defaults)."""
    def f(base):
        sec, k = key.split(".")
        return f"{key}={getattr(getattr(base, sec), k) * factor!r}"
    return f


#: name -> (scene, overrides (strings, or functions of the unmodified scene giving one),
#: PETSc options, what it is). The runs write no files (no output folder).
CASES: dict[str, tuple[str, list, list[str], str]] = {
    "dt10x": ("cluster", ["time.end=30", "cluster.initial_cells=2", _times("time.dt", 10), _times("time.dt_max", 10)],
              [], "cluster from 2 cells to t = 30 h, time.dt and time.dt_max 10x the scene's (5 h, 10 h); the steps "
                  "still end on the decision ticks (lifecycle.interval = 0.5 h), so they stay <= 0.5 h"),
    "dt10x_interval": ("cluster", ["time.end=30", "cluster.initial_cells=2", _times("time.dt", 10),
                                   _times("time.dt_max", 10), _times("lifecycle.interval", 10)],
                       [], "as dt10x, and lifecycle.interval 10x (5 h): the steps really are 10x longer"),
    "penalty1000x": ("lattice", ["lattice.n=2", _times("contact.penalty_factor", 1000)],
                     [], "lattice of 2^3 touching cells growing x1.33 in volume over 10 h (10 steps), contact "
                         "penalty factor 1000x the scene's (1e5 E/h)"),
    "penalty1000x_cluster": ("cluster", ["time.end=30", "cluster.initial_cells=2",
                                         _times("contact.penalty_factor", 1000)],
                             [], "cluster from 2 cells to t = 30 h, contact penalty factor 1000x the scene's "
                                 "(2e4 E/h)"),
    "dense": ("lattice", ["lattice.n=2", "lattice.spacing=0.8"],
              [], "lattice of 2^3 cells with centres 0.8 diameters apart: neighbours start overlapping by 1.1 µm "
                  "(0.2 diameters, about 3 skins)"),
    "dense_maxit300": ("lattice", ["lattice.n=2", "lattice.spacing=0.8"], ["-snes_max_it", "300"],
                       "dense, with the Newton iteration cap raised from 40 to 300 (-snes_max_it 300)"),
    "dense_limit": ("lattice", ["lattice.n=2", "lattice.spacing=0.5"],
                    [], "lattice spacing 0.5 diameters: at the documented limit (lattice.spacing > 0.5)"),
    "compression80": ("compression", ["loading.max_strain=0.8"],
                      [], "single coarse cell (43 nodes) pressed between plates to 80 % relative diameter change, "
                          "50 load steps over 1 h"),
    "compression80_1step": ("compression", ["loading.max_strain=0.8", "loading.steps=1"],
                            [], "as compression80 in one load step (0 -> 80 %)"),
    "compression80_fine": ("compression", ["loading.max_strain=0.8", "mesh.surface_level=3", "mesh.layers=4"],
                           [], "as compression80 on a finer mesh (surface level 3, 4 layers)"),
    "divisions": ("cluster", ["cluster.initial_cells=8", "lifecycle.min_age=0.1", "lifecycle.division_rate=1000",
                              "time.end=1.75"],
                  [], "8 touching cells in a row, a_min = 0.1 h, k_div = 1000/h: every cell divides at every tick, "
                      "8 -> 16 -> 32 -> 64 cells at t = 0.5, 1, 1.5 h, then one step of the 64 cells to 1.75 h"),
}


def case_spec(name: str) -> tuple[str, list[str], list[str], str]:
    """(scene, override strings, PETSc options, description) of a case."""
    from hpccell.scene import load_scene
    scene, overrides, petsc, what = CASES[name]
    base = None
    out = []
    for o in overrides:
        if callable(o):
            base = base or load_scene(scene)
            o = o(base)
        out.append(o)
    return scene, out, list(petsc), what


def cli_command(name: str, ranks: int = 1, extra_petsc=()) -> str:
    scene, overrides, petsc, _ = case_spec(name)
    pre = f"mpirun -n {ranks} --oversubscribe " if ranks > 1 else ""
    return (pre + f".venv/bin/hpccell run {scene} --out /tmp/stress-{name} " + " ".join(f"--set {o}" for o in overrides)
            + "".join(f" {p}" for p in petsc + list(extra_petsc)))


# -- one case, in its own process --------------------------------------------------------
def jacobians(X, x, tets):
    """det F of every linear tet: signed volume of the x-tet over that of the X-tet."""
    import numpy as np

    def vol(P):
        a, b, c = (P[tets[:, i]] - P[tets[:, 0]] for i in (1, 2, 3))
        return np.einsum("ij,ij->i", np.cross(a, b), c) / 6.0
    return vol(x) / vol(X)


def worker(a):
    import faulthandler
    if a.timeout > 10:  # where every rank is when the driver is about to kill the case
        faulthandler.dump_traceback_later(a.timeout - 5, exit=False)
    scene_name, overrides, petsc, _ = case_spec(a.worker_case)
    import petsc4py
    petsc4py.init([sys.argv[0]] + petsc + a.petsc.split())
    import numpy as np
    from mpi4py import MPI
    from hpccell.scene import SceneError, load_scene
    from hpccell.simulation import CompressionRun, StepFailure

    comm = MPI.COMM_WORLD
    # mpirun may start the ranks in process groups of their own: the driver kills them by pid
    Path(f"{a.worker}.pid{comm.rank}").write_text(str(os.getpid()))
    out = {"case": a.worker_case, "ranks": comm.size, "status": None, "reason": "", "refusal": None,
           "step_cuts": 0, "step_attempts": 0, "newton_its": 0, "newton_its_rejected": 0, "min_J": None,
           "min_J_run": None, "positions_finite": None, "cells": None, "time_reached_h": 0.0, "time_end_h": None,
           "wall_s": 0.0}
    min_j_run = [np.inf]  # over every accepted step's solution (a division resets J to 1 at its tick)

    def write():
        if comm.rank == 0:
            Path(a.worker).write_text(json.dumps(out))

    def progress(t1):  # rank 0's last attempt, for telling a hang from a slow run
        if comm.rank == 0:
            Path(a.worker + ".progress").write_text(json.dumps(
                {"attempts": out["step_attempts"], "t": float(t1), "wall_s": time.perf_counter() - t0}))

    try:
        sc = load_scene(scene_name, ["output.every=0", "output.plot=false"] + overrides)
    except SceneError as exc:  # a documented validation error: a clean refusal
        out.update(status="refused", refusal="validation", reason=str(exc))
        return write()
    run = None
    t0 = time.perf_counter()
    try:
        kind = sc.scene.kind
        if kind == "lattice":
            from hpccell.lattice import LatticeRun
            run = LatticeRun(sc, comm)
            out["time_end_h"] = sc.loading.duration
        elif kind == "cluster":
            from hpccell.growing import GrowingClusterRun
            run = GrowingClusterRun(sc, comm)
            out["time_end_h"] = sc.time.end
        elif kind == "compression":
            run = CompressionRun(sc, comm)
            out["time_end_h"] = sc.loading.duration
        else:  # pragma: no cover - no such case
            raise ValueError(kind)
        inner = run.try_step

        def counted(t0_, t1_):  # every attempt: accepted or rejected (a step cut)
            res, x_new = inner(t0_, t1_)
            out["step_attempts"] += 1
            out["newton_its"] += int(res.newton_its)
            if x_new is None:
                out["step_cuts"] += 1
                out["newton_its_rejected"] += int(res.newton_its)
            else:
                out["time_reached_h"] = float(t1_)
                st_ = run.store
                if len(st_.tets):
                    min_j_run[0] = min(min_j_run[0], float(jacobians(st_.X, x_new, st_.tets).min()))
            progress(t1_)
            return res, x_new
        run.try_step = counted
        try:
            run.run(writers=False)
            out["status"] = "converged"
        except StepFailure as exc:
            out.update(status="refused", refusal="StepFailure", reason=str(exc))
        out["wall_s"] = time.perf_counter() - t0
        st = run.store
        X, x = st.X, st.x
        mj = float(jacobians(X, x, st.tets).min()) if len(st.tets) else np.inf
        finite = bool(np.isfinite(x).all() and np.isfinite(X).all())
        out["min_J"] = comm.allreduce(mj, op=MPI.MIN)
        out["min_J_run"] = comm.allreduce(min(min_j_run[0], mj), op=MPI.MIN)
        out["positions_finite"] = bool(comm.allreduce(int(finite), op=MPI.MIN))
        out["cells"] = int(comm.allreduce(st.n_cells))
        if not out["positions_finite"] or not np.isfinite(out["min_J"]) or not np.isfinite(out["min_J_run"]):
            out["status"] = "nan"
        run.destroy()
    except Exception as exc:  # noqa: BLE001 - a crash is a result here
        tb = traceback.extract_tb(exc.__traceback__)
        info = {"case": a.worker_case, "ranks": comm.size, "rank": comm.rank, "status": "crash",
                "reason": f"{type(exc).__name__}: {exc}", "where": traceback.format_list(tb[-6:]),
                "where_hpccell": "".join(traceback.format_list([f for f in tb if "/hpccell/" in f.filename][-1:])),
                "wall_s": time.perf_counter() - t0}
        Path(f"{a.worker}.rank{comm.rank}").write_text(json.dumps(info))
        sys.stderr.write(traceback.format_exc())
        sys.stderr.flush()
        if comm.size > 1:
            comm.Abort(1)  # the other ranks would wait in a collective
        sys.exit(1)
    write()


# -- the driver ------------------------------------------------------------------------------
def run_case(name: str, ranks: int, timeout: float, petsc: str = "") -> dict:
    sys.path.insert(0, str(HERE))
    from _benchlib import mpirun_cmd, mpirun_env
    fd, tmp = tempfile.mkstemp(suffix=".json", prefix=f"stress-{name}-")
    os.close(fd)
    os.unlink(tmp)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", tmp, "--worker-case", name,
           "--petsc=" + petsc, "--timeout", str(timeout)]
    if ranks > 1:
        cmd = mpirun_cmd(ranks) + cmd
    env = mpirun_env()
    t0 = time.perf_counter()
    # its own process group, so that a timeout ends mpirun and every rank it started
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        _, err = p.communicate(timeout=timeout)
        hung = False
    except subprocess.TimeoutExpired:
        for f in Path(tmp).parent.glob(Path(tmp).name + ".pid*"):  # the ranks this case started
            try:
                os.kill(int(f.read_text()), signal.SIGKILL)
            except (ValueError, ProcessLookupError, PermissionError):
                pass
        os.killpg(p.pid, signal.SIGKILL)
        _, err = p.communicate()
        hung = True
    process_s = time.perf_counter() - t0
    prog_file = Path(tmp + ".progress")
    prog = json.loads(prog_file.read_text()) if prog_file.exists() else None
    prog_age = time.time() - prog_file.stat().st_mtime if prog is not None else None
    scene, overrides, case_petsc, what = case_spec(name)
    base = {"case": name, "scene": scene, "overrides": overrides, "petsc_options": case_petsc + petsc.split(),
            "description": what, "ranks": ranks, "command": cli_command(name, ranks, petsc.split())}
    crash_files = sorted(Path(tmp).parent.glob(Path(tmp).name + ".rank*"))
    if Path(tmp).exists() and not hung and p.returncode == 0:
        row = json.loads(Path(tmp).read_text())
    elif hung:
        # still taking steps when killed: too slow (timeout); else stuck: a hang
        if prog is not None and prog_age < max(STALL_S, timeout / 4):
            status, how = "timeout", f"still progressing (attempt {prog['attempts']} to t = {prog['t']:.4g} h ended " \
                                     f"{prog_age:.0f} s before the kill)"
        else:
            status = "hang"
            how = "no step attempt ever finished" if prog is None else \
                f"no step attempt finished in the last {prog_age:.0f} s (the last, {prog['attempts']}, at t = " \
                f"{prog['t']:.4g} h)"
        row = {"status": status, "reason": f"no result within {timeout:g} s, {how}; killed", "wall_s": process_s,
               "progress": prog}
    elif crash_files:
        row = json.loads(crash_files[0].read_text())
    else:
        tail = "\n".join((err or "").strip().splitlines()[-6:])
        row = {"status": "crash", "reason": f"process exited with status {p.returncode} and no result: {tail}",
               "wall_s": process_s}
    for f in [Path(tmp), prog_file] + crash_files + list(Path(tmp).parent.glob(Path(tmp).name + ".pid*")):
        f.unlink(missing_ok=True)
    out = {**base, **row}
    out["process_s"] = process_s
    if out["status"] in ("crash", "hang", "timeout"):
        out["stderr_tail"] = "\n".join((err or "").strip().splitlines()[-60:])
    return out


#: outcomes that are neither a converged run nor a clean refusal (exit status 1)
BAD = ("crash", "hang", "timeout", "nan")
#: a case killed at the time limit whose last step attempt ended longer ago than
#: max(STALL_S, timeout / 4) seconds is a hang
STALL_S = 30.0


def fmt(v, spec):
    return "-" if v is None else format(v, spec)


def table(rows) -> str:
    lines = ["| case | status | step cuts | min J end (run) | finite | Newton its (rejected) | cells "
             "| t reached / end (h) | wall s | reason |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        reason = r.get("reason", "") or ""
        fin = r.get("positions_finite")
        lines.append(
            f"| {r['case']} | {r['status']} | {r.get('step_cuts', '-')} | "
            f"{fmt(r.get('min_J'), '.3g')} ({fmt(r.get('min_J_run'), '.3g')}) | "
            f"{'-' if fin is None else ('yes' if fin else 'NO')} | {r.get('newton_its', '-')} "
            f"({r.get('newton_its_rejected', '-')}) | {fmt(r.get('cells'), 'd')} | "
            f"{fmt(r.get('time_reached_h'), '.3g')} / {fmt(r.get('time_end_h'), 'g')} | {r.get('wall_s', 0):.1f} | "
            f"{reason.replace('|', '/')} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", nargs="+", choices=list(CASES), default=list(CASES), help="which cases (default all)")
    ap.add_argument("--ranks", type=int, default=1, help="ranks per case (> 1: under mpirun)")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds per case before it counts as a hang")
    ap.add_argument("--petsc", default="", help="PETSc options added to every case, e.g. --petsc='-snes_max_it 100'")
    ap.add_argument("--json", default=str(HERE.parent / "docs" / "data" / "stress.json"))
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--worker-case", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        return worker(a)
    sys.path.insert(0, str(HERE))
    from _benchlib import git_commit, machine
    rows = []
    load0 = os.getloadavg()[0]
    for name in a.cases:
        r = run_case(name, a.ranks, a.timeout, a.petsc)
        rows.append(r)
        print(f"{name}: {r['status']} in {r.get('wall_s', 0):.1f} s ({r['process_s']:.1f} s process)"
              f"{': ' + r['reason'] if r.get('reason') else ''}", flush=True)
    print()
    print(table(rows))
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps({"commit": git_commit(), "ranks": a.ranks, "timeout_s": a.timeout,
                                        "petsc_options": a.petsc.split(), "machine": machine(load0),
                                        "rows": rows}, indent=2) + "\n")
    bad = [r["case"] for r in rows if r["status"] in BAD]
    if bad:
        print(f"\ncrash, hang, timeout or NaN in: {', '.join(bad)}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())

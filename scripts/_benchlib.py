"""Helpers shared by the benchmark scripts (run as `python scripts/bench_*.py`, which puts
this folder on sys.path)."""
from __future__ import annotations

import subprocess
from pathlib import Path


def git_commit() -> str | None:
    """Short HEAD commit of the checkout, '+dirty' when tracked files changed."""
    try:
        here = Path(__file__).resolve().parent.parent
        out = subprocess.run(["git", "-C", str(here), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=10)
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return out.stdout.strip() + ("+dirty" if dirty else "") if out.returncode == 0 else None
    except Exception:  # noqa: BLE001 - metadata only
        return None


def machine(load_start: float | None = None) -> dict:
    """What a benchmark's JSON records of where and how it ran: the command, date,
    commit, host, CPU, Python, numpy and PETSc versions (PETSc's when this process has
    imported petsc4py), the thread variables and the 1-minute load average at the start
    (``load_start``, if the script took it) and now."""
    import datetime
    import os
    import platform
    import sys
    out = {"command": " ".join([Path(sys.executable).name] + sys.argv),
           "date": datetime.datetime.now().isoformat(timespec="seconds"), "commit": git_commit(),
           "host": platform.node(), "machine": platform.machine(), "processor": platform.processor(),
           "cpu_count": os.cpu_count(), "python": platform.python_version(),
           "threads_env": {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                          "MKL_NUM_THREADS")},
           "loadavg_1min_start_end": [load_start, os.getloadavg()[0]]}
    if "numpy" in sys.modules:
        out["numpy"] = sys.modules["numpy"].__version__
    if "petsc4py.PETSc" in sys.modules:
        out["petsc"] = ".".join(map(str, sys.modules["petsc4py.PETSc"].Sys.getVersion()))
    return out


def mpirun_env() -> dict:
    """The environment for a child mpirun: one thread per rank, Open MPI's root permission
    when run as root (what scripts/_mpi_env.sh sets for the shell scripts), and none of
    the variables of this process's own MPI start (a test or benchmark that imported
    mpi4py is a singleton job, and its variables would make the child mpirun believe it
    runs inside that job)."""
    import os
    keep = ("OMPI_ALLOW_RUN_AS_ROOT", "OMPI_ALLOW_RUN_AS_ROOT_CONFIRM")
    env = {k: v for k, v in os.environ.items()
           if not (k.startswith(("OMPI_", "PMIX_", "OPAL_", "PRTE_")) and k not in keep)}
    env["OMP_NUM_THREADS"] = "1"
    if os.geteuid() == 0:
        env.update(OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    return env


def mpirun_cmd(ranks: int, bind: str | None = None) -> list[str]:
    """``mpirun -n ranks`` with the project's flags (scripts/mpirun.flags: oversubscription
    allowed, no binding, no single-copy warning), the binding replaced by ``bind``."""
    flags = (Path(__file__).resolve().parent / "mpirun.flags").read_text().split()
    if bind is not None:
        flags[flags.index("--bind-to") + 1] = bind
    return ["mpirun", "-n", str(ranks), *flags]


def continuation_parser(description: str, json_help: str):
    """The command line of a probe that continues a run from a checkpoint: CHECKPOINT,
    --until (its time.end), --set (more restart overrides), --json."""
    import argparse
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("checkpoint")
    ap.add_argument("--until", type=float, required=True, help="time.end of the continuation (h)")
    ap.add_argument("--set", action="append", default=[], help="more restart overrides (section.key=value)")
    ap.add_argument("--json", help=json_help)
    return ap


def continue_run(a, comm=None) -> int:
    """Collective on ``comm`` (default: one rank). ``hpccell run --restart`` of a
    :func:`continuation_parser` command line to its --until, quiet, without outputs or
    checkpoints, into a temporary folder removed afterwards; its exit status."""
    import shutil
    import tempfile

    from hpccell import cli
    rank0 = comm is None or comm.rank == 0
    tmp = tempfile.mkdtemp(prefix="hpccell_probe_") if rank0 else None
    if comm is not None:
        tmp = comm.bcast(tmp)
    args = ["run", "--out", tmp, "--restart", a.checkpoint, "--set", f"time.end={a.until}",
            "--set", "output.every=0", "--set", "checkpoint.every=0", "--quiet"]
    for item in a.set:
        args += ["--set", item]
    try:
        return cli.main(args)
    finally:
        if comm is not None:
            comm.Barrier()
        if rank0:
            shutil.rmtree(tmp, ignore_errors=True)

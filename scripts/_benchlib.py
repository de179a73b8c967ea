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


def mpirun_env() -> dict:
    """The environment for a benchmark's own mpirun: one thread per rank, and Open MPI's
    root permission when run as root (what scripts/_mpi_env.sh sets for the scripts)."""
    import os
    env = dict(os.environ, OMP_NUM_THREADS="1")
    if os.geteuid() == 0:
        env.update(OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    return env


def mpirun_cmd(ranks: int, bind: str = "none") -> list[str]:
    """``mpirun -n ranks`` with oversubscription allowed and the given binding."""
    return ["mpirun", "-n", str(ranks), "--oversubscribe", "--bind-to", bind, "--mca",
            "btl_vader_single_copy_mechanism", "none"]

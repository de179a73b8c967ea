"""MPI helpers: rank-0 side effects that never deadlock, rank-tagged quiet logging."""
from __future__ import annotations

import sys
import time

from mpi4py import MPI


def world():
    return MPI.COMM_WORLD


def on_root(comm, fn, *args, **kwargs):
    """Collective. Run fn on rank 0 and broadcast its result, or its exception, to all.

    One rank's error then surfaces on every rank instead of leaving the others blocked
    in the next collective.
    """
    result = exc = None
    if comm.rank == 0:
        try:
            result = fn(*args, **kwargs)
        except BaseException as e:  # noqa: BLE001 - re-raised on every rank
            exc = e
    exc = comm.bcast(exc, root=0)
    if exc is not None:
        raise exc
    return comm.bcast(result, root=0)


class Log:
    """Rank-tagged logger: rank 0 prints, the others only when ``all_ranks``."""

    def __init__(self, comm, stream=None, quiet: bool = False):
        self.comm = comm
        self.stream = stream or sys.stderr
        self.quiet = quiet
        self.t0 = time.perf_counter()

    def __call__(self, msg: str, all_ranks: bool = False) -> None:
        if self.quiet or (self.comm.rank != 0 and not all_ranks):
            return
        tag = f"[{self.comm.rank}/{self.comm.size}] " if all_ranks else ""
        print(f"{tag}{msg}", file=self.stream, flush=True)

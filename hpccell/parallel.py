"""MPI helpers: rank-0 side effects that never deadlock, rank-tagged quiet logging, and
the mark of an exception that every rank raised alike (:func:`agreed`)."""
from __future__ import annotations

import errno
import sys
import time

import numpy as np
from mpi4py import MPI


def world():
    return MPI.COMM_WORLD


def agreed(exc: BaseException) -> BaseException:
    """Mark ``exc`` as raised on every rank alike (a collective agreement: an
    :func:`on_root` broadcast, an allgathered error), and return it. Such an exception
    may be handled by collective clean-up (closing files, destroying PETSc objects); any
    other exception of a multi-rank run is one rank's alone, and the CLI's safety net
    aborts the job instead (the other ranks may be waiting in a collective)."""
    try:
        exc.hpccell_agreed = True
    except AttributeError:  # pragma: no cover - built-in exceptions take attributes
        pass
    return exc


def is_agreed(exc: BaseException, comm=None) -> bool:
    """Was ``exc`` raised on every rank alike (always so on one rank)?"""
    return (comm is not None and comm.size == 1) or bool(getattr(exc, "hpccell_agreed", False))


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
        raise agreed(exc)
    return comm.bcast(result, root=0)


def agreed_write(comm, write, path, kind: str, cleanup=None) -> None:
    """Collective. ``write()`` on rank 0 (an output file: a series row, a surface step,
    the summary, a plot); its OSError raised on every rank alike, as
    ``OSError(errno, strerror, path)`` marked :func:`agreed`, and any other exception of
    it likewise (rank 0 raising alone left the others waiting in the next collective).
    ``cleanup()`` runs on rank 0 after a failed write (remove what it left half-written).
    ``kind`` names the write for the test hook HPCCELL_TEST_DISK_FULL (hpccell.testhooks)."""
    from hpccell.testhooks import disk_full
    err = None
    if comm.rank == 0:
        try:
            if disk_full(kind):
                raise OSError(errno.ENOSPC, "No space left on device (HPCCELL_TEST_DISK_FULL)", str(path))
            write()
        except Exception as exc:  # noqa: BLE001 - raised on every rank below
            err = (exc.errno, exc.strerror or str(exc), str(path)) if isinstance(exc, OSError) else exc
            if cleanup is not None:
                try:
                    cleanup()
                except OSError:
                    pass
    if comm.size > 1:
        err = comm.bcast(err, root=0)
    if isinstance(err, tuple):  # rank 0's path names the file
        raise agreed(OSError(*err))
    if err is not None:
        raise agreed(err)


def alltoall_rows(mpi, rows, dest, with_plan: bool = False):
    """Collective. The rows of the int64 array ``rows`` (n, k) sent to the ranks ``dest``
    (n,); returns the rows this rank received, by source rank, each source's in their
    order there: what concatenating ``mpi.alltoall([rows[dest == q] for q in ranks])``
    gives, in one Alltoall of counts and one Alltoallv of the values instead of pickled
    arrays. ``with_plan``: also (order, send counts, receive counts), the plan that sends
    values of the same rows the same way later (petsc.GhostRowPlan)."""
    rows = np.ascontiguousarray(rows, dtype=np.int64)
    k = rows.shape[1]
    order = np.argsort(dest, kind="stable")
    send = np.ascontiguousarray(rows[order])
    send_counts = np.bincount(dest, minlength=mpi.size).astype(np.int64)
    recv_counts = np.empty(mpi.size, np.int64)
    mpi.Alltoall([send_counts, MPI.INT64_T], [recv_counts, MPI.INT64_T])
    out = np.empty((int(recv_counts.sum()), k), np.int64)
    mpi.Alltoallv([send, (send_counts * k, None), MPI.INT64_T], [out, (recv_counts * k, None), MPI.INT64_T])
    return (out, order, send_counts, recv_counts) if with_plan else out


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

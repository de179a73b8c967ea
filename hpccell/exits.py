"""How ``hpccell run`` ends: its exit statuses, the ``OUT/exit_status`` file job scripts
read, the safety net for an error that nothing handled (one line, a traceback file,
MPI_Abort on several ranks) and the warning for PETSc options nothing read
(docs/checkpoints.md#faults)."""
from __future__ import annotations

import sys
from pathlib import Path

EXIT_INPUT = 2  # bad input: a scene value, a file, an option, a checkpoint, a busy --out
EXIT_STEP = 3  # a step the solver could not take (what was done is kept)
EXIT_SIGNAL = 4  # stopped on SIGTERM / SIGINT / SIGUSR1 after a checkpoint
EXIT_IO = 5  # an output could not be written (full disk, quota, I/O error); earlier checkpoints stay valid
EXIT_INTERNAL = 6  # an unexpected error (a bug, a failed allocation): the safety net

#: the output folder of the run under way (the safety net writes its traceback there)
RUN_OUT: list[Path] = []


#: the exit statuses of ``hpccell run`` (docs/checkpoints.md#faults)
EXIT_MEANINGS = {0: "done", EXIT_INPUT: "bad input", EXIT_STEP: "a step could not be taken",
                 EXIT_SIGNAL: "stopped on a signal after a checkpoint: continue with --restart latest",
                 EXIT_IO: "an output could not be written", EXIT_INTERNAL: "an unexpected error"}


def write_exit_status(out: Path, status: int, what: str | None = None) -> None:
    """``OUT/exit_status``: the run's exit status and what it means, one line, for job
    scripts. mpirun returns 1 when it was itself sent SIGTERM or SIGINT, whatever the
    ranks returned (docs/checkpoints.md#signals), so the scripts in jobs/ take the ranks'
    status from this file. Best effort (a full disk may refuse it too)."""
    try:
        (out / "exit_status").write_text(f"{status} {what or EXIT_MEANINGS.get(status, '')}\n", encoding="utf-8")
    except OSError:
        pass


def unexpected(exc: BaseException) -> int:
    """The safety net's line, traceback file and abort (hpccell.cli.main)."""
    import traceback

    from hpccell.parallel import is_agreed
    comm = None
    if "mpi4py.MPI" in sys.modules:
        comm = sys.modules["mpi4py.MPI"].COMM_WORLD
    rank, size = (comm.rank, comm.size) if comm is not None else (0, 1)
    status = EXIT_INTERNAL
    if isinstance(exc, KeyboardInterrupt):  # outside a run's own handlers (they checkpoint first)
        what, status = "interrupted (KeyboardInterrupt)", 130
    else:
        what = f"unexpected {type(exc).__name__}: {exc}"
    text = "".join(traceback.format_exception(exc))
    where = ""
    if RUN_OUT:
        out = RUN_OUT[-1]
        crash = out / f"crash-rank{rank}.txt"
        try:
            crash.write_text(text, encoding="utf-8")
            where = f"; traceback in {crash}"
        except OSError:
            pass
        try:
            from hpccell import checkpoint as ckpt
            last = ckpt.latest(out / "checkpoints")
        except Exception:  # noqa: BLE001 - the net must not fail itself
            last = None
        where += f"; the last valid checkpoint is {last}" if last else "; no valid checkpoint"
    if not where:
        sys.stderr.write(text)
    else:
        write_exit_status(RUN_OUT[-1], status, f"rank {rank} of {size}: {what}")
    who = f"rank {rank} of {size}: " if size > 1 else ""
    if rank == 0 or size > 1 and not is_agreed(exc):
        print(f"hpccell: error: {who}{what}{where}", file=sys.stderr, flush=True)
    if size > 1 and not is_agreed(exc):
        comm.Abort(status)
    return status


def warn_unused(comm) -> None:
    """Rank 0: the PETSc options given that the run never read (misspelt, or for a solver
    part this run does not have), as a warning line."""
    from hpccell.petsc import unused_options
    left = unused_options()
    if left and comm.rank == 0:
        names = ", ".join(f"-{k}" + (f" {v}" if v else "") for k, v in left)
        print(f"hpccell: warning: PETSc option{'s' if len(left) > 1 else ''} never used: {names} "
              f"(misspelt, or for a solver part this run does not have)", file=sys.stderr)

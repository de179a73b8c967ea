"""Run pytest on every MPI rank; rank 0 reports, the others write to out/test-logs/.

Exits with the worst status over the ranks (so mpirun fails if any rank failed), and
treats "no tests collected" (pytest's 5) as a failure: an MPI stage that runs nothing
is a broken stage.
"""
import os
import sys

from mpi4py import MPI

import pytest

comm = MPI.COMM_WORLD
if comm.rank != 0:
    os.makedirs("out/test-logs", exist_ok=True)
    log = open(f"out/test-logs/np{comm.size}-rank{comm.rank}.log", "w")
    os.dup2(log.fileno(), 1)
    os.dup2(log.fileno(), 2)
args = sys.argv[1:] + ["-p", "no:cacheprovider", "--color=no"]
rc = int(pytest.main(args))
worst = comm.allreduce(rc, op=MPI.MAX)
sys.stdout.flush()
sys.exit(worst)

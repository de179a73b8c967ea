"""Shared fixtures. Every test runs under a watchdog: a test that hangs (e.g. one rank
left waiting in a collective) dumps its traceback and kills the process, so mpirun and
CI fail instead of freezing. HPCCELL_TEST_TIMEOUT (seconds) overrides the default."""
import faulthandler
import os
import sys
from pathlib import Path

import petsc4py

petsc4py.init([sys.argv[0]])

import pytest  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT = float(os.environ.get("HPCCELL_TEST_TIMEOUT", "600"))


@pytest.fixture(autouse=True)
def _watchdog():
    faulthandler.dump_traceback_later(TIMEOUT, exit=True)
    yield
    faulthandler.cancel_dump_traceback_later()


@pytest.fixture
def comm():
    from mpi4py import MPI
    return MPI.COMM_WORLD


@pytest.fixture(scope="session")
def reference_curve():
    from hpccell.cli import reference_curve as ref
    return ref()

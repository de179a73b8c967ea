"""The documented test hooks: faults on demand, for tests/test_faults.py and
scripts/faults.py (docs/checkpoints.md#faults). Both are read from the environment once,
at import; unset, they cost one comparison per call. Pass them to the ranks with
``mpirun -x NAME``.

* ``HPCCELL_TEST_DISK_FULL=KIND:N``: after N writes of KIND, the disk is full: a
  checkpoint's free-space check sees 0 bytes free; the N+1-th series row, ParaView
  surface step, summary or plot write raises ENOSPC (rank 0, which writes them). KIND is
  one of :data:`WRITE_KINDS`.
* ``HPCCELL_TEST_RAISE=RANK:STEP``: rank RANK raises :class:`InjectedFault` alone after
  accepted step STEP (an unexpected error on one rank: the CLI's safety net).
"""
from __future__ import annotations

import os

#: the kinds of output write (HPCCELL_TEST_DISK_FULL)
WRITE_KINDS = ("checkpoint", "series", "surfaces", "summary", "plot")


def _parse(name: str, first=str) -> tuple | None:
    value = os.environ.get(name)
    if not value:
        return None
    try:
        a, b = value.split(":")
        return first(a), int(b)
    except ValueError:
        raise ValueError(f"{name}={value!r}: expected {'KIND' if first is str else 'RANK'}:N") from None


_DISK_FULL = _parse("HPCCELL_TEST_DISK_FULL")
if _DISK_FULL is not None and _DISK_FULL[0] not in WRITE_KINDS:
    raise ValueError(f"HPCCELL_TEST_DISK_FULL={os.environ['HPCCELL_TEST_DISK_FULL']!r}: KIND is one of "
                     f"{', '.join(WRITE_KINDS)}")
_RAISE = _parse("HPCCELL_TEST_RAISE", int)
_WRITES = {k: 0 for k in WRITE_KINDS}


def disk_full(kind: str) -> bool:
    """Count one write of ``kind`` (on the rank that writes it); True when the hook says
    the disk is full for it."""
    n = _WRITES[kind]
    _WRITES[kind] = n + 1
    return _DISK_FULL is not None and _DISK_FULL[0] == kind and n >= _DISK_FULL[1]


class InjectedFault(RuntimeError):
    """The exception of HPCCELL_TEST_RAISE (one rank's alone)."""


def injected_fault(rank: int, step: int) -> None:
    """Raise InjectedFault when HPCCELL_TEST_RAISE names this rank and step."""
    if _RAISE is not None and _RAISE == (rank, step):
        raise InjectedFault(f"HPCCELL_TEST_RAISE: injected on rank {rank} after step {step}")

"""One output folder, one run: ``OUT/.hpccell.lock``, held by rank 0 for the run's lifetime.

The lock is a POSIX record lock (``fcntl.lockf``, exclusive, non-blocking) on that file,
so the operating system drops it when the process ends however it ends, kill -9
included: a lock file left by a killed run never blocks its restart. The file's text
names the holder (host, process id, start time, command line), which a refused second
run prints. Locks work on local file systems and on NFS with lock support; where the
file system refuses locks altogether the run goes on with a warning rather than not at
all.
"""
from __future__ import annotations

import datetime
import fcntl
import os
import socket
import sys
import time
from pathlib import Path

NAME = ".hpccell.lock"
#: how long a run waits for a held lock before it gives up: the ranks of a job whose
#: mpirun was killed (kill -9) go on for a few seconds until they notice, and a restart
#: started at once must wait for them, not write beside them
WAIT_S = 15.0

#: the lock this process holds (rank 0), kept open for the process's lifetime
_HELD: dict[str, "RunLock"] = {}


class RunLock:
    def __init__(self, folder: Path):
        self.path = Path(folder) / NAME
        self._fd: int | None = None

    def acquire(self, wait: float = 0.0) -> str | None:
        """Take the lock, trying for up to ``wait`` seconds: None when taken (or when the
        file system has no locks: a warning is printed), else who holds it."""
        deadline = time.monotonic() + wait
        while True:
            holder = self._try()
            if holder is None or time.monotonic() >= deadline:
                return holder
            time.sleep(0.25)

    def _try(self) -> str | None:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = ""
            try:
                holder = os.pread(fd, 4096, 0).decode("utf-8", "replace").strip()
            finally:
                os.close(fd)
            if exc.errno in (11, 13):  # EAGAIN / EACCES: somebody holds it
                return holder or "another process"
            print(f"hpccell: warning: {self.path}: the file system refuses locks ({exc.strerror}); "
                  "nothing stops a second run from writing into this folder", file=sys.stderr)
            return None
        os.ftruncate(fd, 0)
        who = (f"pid {os.getpid()} on {socket.gethostname()} since "
               f"{datetime.datetime.now().isoformat(timespec='seconds')}: {' '.join(sys.argv)}")
        os.pwrite(fd, (who + "\n").encode(), 0)
        os.fsync(fd)
        self._fd = fd
        return None

    def release(self) -> None:
        if self._fd is not None:
            os.ftruncate(self._fd, 0)
            os.close(self._fd)  # closing drops the lock
            self._fd = None


def lock_folder(folder: Path) -> str | None:
    """Take ``folder``'s run lock for the rest of this process (rank 0); None when taken,
    else who holds it."""
    key = str(Path(folder).resolve())
    if key in _HELD:
        return None
    lock = RunLock(folder)
    holder = lock.acquire(WAIT_S)
    if holder is None:
        _HELD[key] = lock
    return holder


def release_folder(folder: Path) -> None:
    lock = _HELD.pop(str(Path(folder).resolve()), None)
    if lock is not None:
        lock.release()

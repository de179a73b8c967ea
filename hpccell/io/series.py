"""Time series as CSV, written by rank 0 one flushed row at a time (nothing is lost
when a run dies: every finished step is on disk)."""
from __future__ import annotations

import math
from pathlib import Path

from hpccell.parallel import agreed_write


class CSVSeries:
    """Collective construction (rank 0 opens the file); ``append`` is called on all ranks
    with the same (already reduced) row and writes on rank 0 only. A write that fails there
    (a full disk) raises the same OSError, naming the file, on every rank: rank 0 alone
    raising would leave the others waiting in the next collective."""

    def __init__(self, comm, path: str | Path, columns, float_format: str = "{:.10g}"):
        self.comm = comm
        self.path = Path(path)
        self.columns = tuple(columns)
        self.fmt = float_format
        self.fh = None

        def start():
            self.fh = open(self.path, "w", encoding="utf-8", newline="")
            self.fh.write(",".join(self.columns) + "\n")
            self.fh.flush()
        self._agreed(start)

    def _agreed(self, write) -> None:
        """Collective. ``write`` on rank 0; its OSError raised on every rank alike."""
        agreed_write(self.comm, write, self.path, "series")

    def _cell(self, v) -> str:
        if isinstance(v, bool):
            return str(int(v))
        if isinstance(v, int):
            return str(v)
        if isinstance(v, float):
            if not math.isfinite(v):
                raise ValueError(f"{self.path.name}: refusing to write a non-finite value {v!r}")
            return self.fmt.format(v)
        return str(v)

    def append(self, row) -> None:
        """Collective. One row, written and flushed."""
        self.extend([row])

    def extend(self, rows) -> None:
        """Collective. Rows, written and flushed at once (a restart's rows so far)."""
        for row in rows:
            if len(row) != len(self.columns):
                raise ValueError(f"{self.path.name}: row of {len(row)} values for {len(self.columns)} columns")
        text = "".join(",".join(self._cell(v) for v in row) + "\n" for row in rows)

        def write():
            self.fh.write(text)
            self.fh.flush()
        self._agreed(write)

    def close(self) -> None:
        """Collective."""
        def close():
            if self.fh is not None:
                fh, self.fh = self.fh, None
                fh.close()
        self._agreed(close)


def read_csv(path: str | Path) -> dict[str, list[float]]:
    """Columns of a numeric CSV with a header line."""
    lines = Path(path).read_text(encoding="utf-8").strip().splitlines()
    header = [h.strip() for h in lines[0].split(",")]
    cols = {h: [] for h in header}
    for ln in lines[1:]:
        if not ln.strip():
            continue
        for h, v in zip(header, ln.split(",")):
            cols[h].append(float(v))
    return cols

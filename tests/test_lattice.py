"""The lattice scene from the command line, one rank: outputs and a pressed, grown state."""
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def test_cli_lattice_run_writes_its_outputs(tmp_path):
    out = tmp_path / "lat"
    r = subprocess.run([sys.executable, "-m", "hpccell.cli", "run", "lattice", "--out", str(out),
                        "--set", "lattice.n=2", "--set", "loading.steps=4", "--set", "growth.duration=4",
                        "--set", "loading.duration=4", "--set", "output.every=2"],
                       capture_output=True, text=True, timeout=300, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader((out / "lattice.csv").open()))
    assert len(rows) == 4 and all(int(row["n_cells"]) == 8 for row in rows)
    p = np.array([float(row["mean_pressure_kPa"]) for row in rows])
    assert p[-1] > 0 and p[-1] > p[0]  # grown into each other: compressed (drag-limited: free cells)
    s = json.loads((out / "summary.json").read_text())
    assert s["cells"] == 8 and s["neighbour_list_builds"] >= 1 and s["step_cuts"] == 0
    steps = sorted((out / "paraview").glob("cells_*.h5"))
    assert (out / "paraview" / "cells.xmf").exists() and len(steps) == 3
    with h5py.File(steps[0]) as a, h5py.File(steps[-1]) as b:
        span0 = np.ptp(a["geometry"][()], axis=0)
        span1 = np.ptp(b["geometry"][()], axis=0)
    assert (span1 > span0 * 1.01).all()  # the cells grew and pushed each other apart

"""Calibration recovers known constants from a curve the same mesh produced, and the CLI
reads a target file, fits and writes its report."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from mpi4py import MPI

from hpccell.calibrate import calibrate, compression_curve
from hpccell.scene import load_scene
from hpccell.simulation import CompressionRun

ROOT = Path(__file__).resolve().parents[1]
OV = ["loading.steps=5", "loading.max_strain=0.4"]


def test_recovers_the_constants_that_made_the_target():
    sc = load_scene("compression", OV)
    run = CompressionRun(sc, MPI.COMM_SELF)
    e, f = compression_curve(run, 30.0, 5.5)
    run.destroy()
    res = calibrate(sc, MPI.COMM_SELF, e, f, log=lambda *_: None)  # starts from 40.3, 4.48
    assert res["lambda"] == pytest.approx(30.0, rel=1e-3) and res["mu"] == pytest.approx(5.5, rel=1e-3)
    assert res["rms_rel"] < 1e-5 and res["optimizer"]["status"] > 0 and not res["warnings"]


def test_cli_calibrate_writes_report(tmp_path):
    sc = load_scene("compression", OV)
    run = CompressionRun(sc, MPI.COMM_SELF)
    e, f = compression_curve(run, 35.0, 4.0)
    run.destroy()
    target = tmp_path / "target.csv"
    target.write_text("relative_diameter_change,force_nN\n" + "".join(f"{a},{b}\n" for a, b in zip(e, f)))
    r = subprocess.run([sys.executable, "-m", "hpccell.cli", "calibrate", "--target", str(target),
                        "--out", str(tmp_path / "cal")] + sum((["--set", o] for o in OV), []),
                       capture_output=True, text=True, timeout=600, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "cal" / "calibration.json").read_text())
    assert rep["lambda"] == pytest.approx(35.0, rel=1e-3) and rep["mu"] == pytest.approx(4.0, rel=1e-3)
    assert rep["target_file"] == str(target) and (tmp_path / "cal" / "calibration.png").exists()
    bad = tmp_path / "bad.csv"
    bad.write_text("strain,force\n0.1,3\n")
    r = subprocess.run([sys.executable, "-m", "hpccell.cli", "calibrate", "--target", str(bad)],
                       capture_output=True, text=True, timeout=120, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 2 and "relative_diameter_change,force_nN" in r.stderr and "Traceback" not in r.stderr

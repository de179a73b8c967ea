"""The compression scene against Hertz, the independent reference curve, mesh
convergence, the drag default, and the stress cases (one rank)."""
import csv
import re
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI

from hpccell.analytic import hertz_force
from hpccell.scene import load_scene
from hpccell.simulation import CompressionRun, StepFailure

ROOT = Path(__file__).resolve().parents[1]


def curve(overrides, comm=MPI.COMM_SELF):
    run = CompressionRun(load_scene("compression", overrides), comm)
    try:
        recs = run.run(writers=False)
    finally:
        run.destroy()
    return np.array([r.strain for r in recs]), np.array([r.force for r in recs]), run


def test_shipped_reference_is_the_documented_curve(reference_curve):
    """The shipped FEBio curve (hpccell/data) is the one hpccell/data/README.md describes:
    0.05 to 0.5 relative diameter change, force rising, 1.10x Hertz at 5 % and 2.1x at
    50 % (the sphere of 2520 µm³, λ = 40.3, μ = 4.48 kPa)."""
    strain, force = reference_curve
    assert strain[0] == pytest.approx(0.05) and strain[-1] == pytest.approx(0.5)
    assert np.all(np.diff(strain) > 0) and np.all(np.diff(force) > 0)
    radius = (3.0 * 2520.0 / (4.0 * np.pi)) ** (1.0 / 3.0)
    ratio = force / hertz_force(strain, radius, 40.3, 4.48)
    assert ratio[0] == pytest.approx(1.10, abs=0.01) and ratio[-1] == pytest.approx(2.1, abs=0.1)


def test_cli_writes_the_outputs(tmp_path):
    out = tmp_path / "c"
    r = subprocess.run([sys.executable, "-m", "hpccell.cli", "run", "compression", "--out", str(out),
                        "--set", "loading.steps=10", "-snes_converged_reason"],
                       capture_output=True, text=True, timeout=300, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 0, r.stderr
    assert re.search(r"Nonlinear +solve converged", r.stdout)  # the PETSc option reached SNES unchanged
    rows = list(csv.reader((out / "compression.csv").open()))
    assert rows[0] == ["relative_diameter_change", "force_nN", "newton_its"]
    data = np.array(rows[1:], float)
    assert len(data) == 10 and np.isclose(data[-1, 0], 0.5) and (np.diff(data[:, 1]) > 0).all()
    assert (out / "compression.png").stat().st_size > 10_000
    assert load_scene(str(out / "scene.toml")).loading.steps == 10
    assert (out / "steps.csv").exists() and (out / "summary.json").exists()


def test_coarse_curve_near_the_reference(reference_curve):
    e, f, _ = curve(["loading.steps=10"])
    ref = dict(zip(np.round(reference_curve[0], 2), reference_curve[1]))
    for k in (0.2, 0.3, 0.4, 0.5):
        i = int(np.argmin(abs(e - k)))
        assert abs(f[i] / ref[k] - 1) < 0.25  # the chapter's coarse mesh: within 25 %


def test_drag_default_changes_the_curve_by_less_than_0p1_percent():
    base = ["loading.steps=10", "mesh.surface_level=2", "mesh.layers=2"]
    _, f1, _ = curve(base)
    _, f2, _ = curve(base + ["drag.eta=1e-6"])
    assert np.abs(f1 / f2 - 1).max() < 1e-3


def test_penetration_is_small_and_shrinks_with_the_penalty():
    pens = []
    for fac in (30.0, 100.0, 300.0):
        _, f, run = curve(["loading.steps=5", "loading.max_strain=0.3", f"plates.penalty_factor={fac}"])
        pens.append(max(r.penetration for r in run.records))
    assert pens[0] > pens[1] > pens[2]
    assert pens[1] < 0.01 * 0.3 * 2 * 8.44  # < 1 % of the plate travel at the default


@pytest.mark.slow
def test_hertz_limit_on_a_fine_mesh():
    """F/F_Hertz falls toward 1 as the strain shrinks (independent FE: 1.10 at 5 %)."""
    e, f, run = curve(["mesh.surface_level=4", "mesh.layers=8", "mesh.pole_refinement=2",
                       "loading.max_strain=0.05", "loading.steps=5"])
    ratio = f / hertz_force(e, run.R, 40.3, 4.48)
    print("\nstrain  F/F_Hertz:", " ".join(f"{a:.3f}:{b:.4f}" for a, b in zip(e, ratio)))
    assert (ratio > 1.0).all()
    assert ratio[0] < ratio[-1]  # closer to Hertz at 1 % than at 5 %
    assert np.polyfit(e, ratio, 1)[0] > 0  # the trend over 1-5 % rises with strain
    assert 1.05 < ratio[-1] < 1.25  # independent FE code: 1.10 at 5 %


@pytest.mark.slow
def test_mesh_convergence_at_20_percent_toward_the_reference(reference_curve):
    ref20 = dict(zip(np.round(reference_curve[0], 2), reference_curve[1]))[0.2]
    levels = [(2, 2), (3, 4), (4, 8)]
    errs, hs = [], []
    for s, r in levels:
        e, f, run = curve([f"mesh.surface_level={s}", f"mesh.layers={r}", "loading.max_strain=0.2",
                           "loading.steps=4"])
        errs.append(abs(f[-1] / ref20 - 1))
        hs.append(run.h)
    orders = [math.log(errs[i] / errs[i + 1]) / math.log(hs[i] / hs[i + 1]) for i in range(len(errs) - 1)]
    print("\nforce error at 20 % vs reference:", ", ".join(f"s={s} r={r} h={h:.3f} µm: {100 * er:.2f} %"
                                                        for (s, r), h, er in zip(levels, hs, errs)),
          "; observed orders:", ", ".join(f"{o:.2f}" for o in orders))
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 0.05
    assert orders[-1] > 0.5  # the finest pair is in the asymptotic range (the coarsest is not)


def test_stress_80_percent_compression_converges_or_is_refused(tmp_path):
    sc = load_scene("compression", ["loading.max_strain=0.8", "loading.steps=16"])
    run = CompressionRun(sc, MPI.COMM_SELF, tmp_path)
    try:
        run.run()
        assert math.isclose(run.records[-1].strain, 0.8)
    except StepFailure as exc:
        assert "step" in str(exc) and "loading.max_cuts" in str(exc)
    finally:
        run.destroy()
    data = np.loadtxt(tmp_path / "compression.csv", delimiter=",", skiprows=1, ndmin=2)
    assert len(data) >= 1 and np.isfinite(data).all()
    assert (np.loadtxt(tmp_path / "steps.csv", delimiter=",", skiprows=1, ndmin=2)[:, 8] > 0).all()  # min J > 0


def test_stress_growth_steps_10x_larger(tmp_path):
    default = load_scene("growth_plates")
    sc = load_scene("growth_plates", [f"loading.steps={max(1, default.loading.steps // 10)}"])
    outs = []
    for s in (default, sc):
        run = CompressionRun(s, MPI.COMM_SELF, tmp_path)
        try:
            run.run()
            outs.append(run.records[-1].force)
        except StepFailure as exc:
            assert "loading.max_cuts" in str(exc)
            outs.append(None)
        finally:
            run.destroy()
        assert np.isfinite(np.loadtxt(tmp_path / "compression.csv", delimiter=",", skiprows=1, ndmin=2)).all()
    assert outs[0] is not None and outs[0] > 0
    if outs[1] is not None:  # same end state: the path-independence of the elastic problem
        assert outs[1] == pytest.approx(outs[0], rel=1e-3)


def test_step_control_refuses_cleanly(tmp_path):
    """A step that cannot be taken (no cuts allowed, an absurd penalty) stops cleanly."""
    r = subprocess.run([sys.executable, "-m", "hpccell.cli", "run", "compression", "--out", str(tmp_path / "o"),
                        "--set", "loading.steps=1", "--set", "loading.max_cuts=0", "--set", "plates.penalty=1e9",
                        "--set", "loading.max_strain=0.9", "-snes_max_it", "3"],
                       capture_output=True, text=True, timeout=300, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 3, r.stderr
    assert "run stopped: step 1" in r.stderr and "loading.max_cuts = 0" in r.stderr
    assert "Traceback" not in r.stderr
    assert (tmp_path / "o" / "FAILED").exists() and (tmp_path / "o" / "summary.json").exists()


def test_paraview_files_describe_the_surfaces(tmp_path):
    import xml.etree.ElementTree as ET

    from hpccell.io.xdmf import read_step
    sc = load_scene("compression", ["loading.steps=4", "output.every=2"])
    run = CompressionRun(sc, MPI.COMM_SELF, tmp_path)
    try:
        run.run()
    finally:
        run.destroy()
    pv = tmp_path / "paraview"
    steps = sorted(pv.glob("cells_*.h5"))
    assert [p.name for p in steps] == ["cells_00000.h5", "cells_00001.h5", "cells_00002.h5"]  # t=0, steps 2, 4
    root = ET.parse(pv / "cells.xmf").getroot()
    grids = root.findall(".//Grid[@GridType='Uniform']")
    assert [float(g.find("Time").get("Value")) for g in grids] == [0.0, 0.5, 1.0]
    last = read_step(steps[-1])
    assert last["geometry"].shape == (42, 3) and last["topology"].shape == (80, 3)
    assert np.allclose(last["geometry"][:, 2].max(), 8.44 * 0.5, atol=0.1)  # pressed to half the height
    assert last["node/pressure_kPa"].max() > 0 and np.isfinite(last["cell/pressure_kPa"]).all()
    for item in root.iter("DataItem"):  # every referenced dataset exists with the declared shape
        fname, dset = item.text.split(":")
        data = read_step(pv / fname)[dset.lstrip("/")]
        assert list(data.shape) == [int(d) for d in item.get("Dimensions").split()]

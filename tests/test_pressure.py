"""The external pressure (``confinement.pressure``): a soft spherical shell whose radius
is servo-controlled so that its force over its area is the target pressure.

* the shell holds the target within ``confinement.tolerance`` once the ramp is over, and
  the cell inside carries it: at rest (quiescent, so no drag), the cell's
  volume-integrated pressure equals the shell forces' virial,
  Σ_c p_c V_c = (1/3) Σ_a κ A_a π_a |x_a − c| (linear tets: Σ_a x_a·f_a = ∫ tr σ dv);
* a restart from a middle checkpoint continues bit for bit (the shell's radius and
  centre are part of the state);
* a scene with both a rigid shell and a pressure is refused, naming the key.
The study itself (growth against pressure) is scripts/pressure_study.py.
"""
import csv

import numpy as np
import pytest
from mpi4py import MPI

from hpccell import mesh as meshmod
from hpccell.growing import GrowingClusterRun
from hpccell.scene import SceneError, load_scene


def _run(overrides, out=None, restart=None):
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    sc = load_scene("cluster_pressure", ["output.every=0"] + overrides)
    run = GrowingClusterRun(sc, MPI.COMM_SELF, out_dir=out) if restart is None else \
        GrowingClusterRun.from_checkpoint(sc, MPI.COMM_SELF, restart, out_dir=out)
    run.run(writers=out is not None)
    return run


def test_the_shell_holds_the_pressure_and_the_cell_carries_it():
    run = _run(["confinement.pressure=10", "time.end=8", "checkpoint.every=0"])
    try:
        held = [r for r in run.servo.rows if r[0] >= 2.0]  # after the 2 h ramp
        assert held and all(abs(r[2] - 10.0) <= 0.05 * 10.0 for r in held)
        assert all(abs(r[1] - 10.0) < 1e-12 for r in held)
        ramp = [r for r in run.servo.rows if r[0] < 2.0]
        assert all(r[1] < 10.0 for r in ramp) and ramp[0][1] == pytest.approx(10.0 * ramp[0][0] / 2.0)
        st = run.store
        assert st.n_cells == 1 and st.phase[0] == 1  # one quiescent cell: p > p_q = 8 kPa
        _, cell_p = run.pressures()
        # p V = F d̄ / 3 = P (4/3)π d̄³: the cell carries P over the fill of its 42-node
        # mesh in the sphere it touches the shell on (0.87: 11.5 kPa)
        assert 10.0 < cell_p[0] < 13.0
        # the virial of the shell forces against the cell's integrated pressure
        sh = run.shell
        d = np.linalg.norm(st.x[sh.nodes] - sh.centre, axis=1)
        virial = float((sh.kappa * sh.areas * sh.penetration(st.x) * d).sum()) / 3.0
        V = meshmod.mesh_volume(st.x, st.tets)
        assert cell_p[0] * V == pytest.approx(virial, rel=2e-3)
    finally:
        run.destroy()


def test_restart_under_pressure_is_bit_for_bit(tmp_path):
    common = ["confinement.pressure=5", "time.end=9", "cluster.initial_cells=2", "lifecycle.min_age=3",
              "growth.duration=3", "checkpoint.every=6", "checkpoint.keep=10"]
    full = _run(common, out=tmp_path / "full")
    try:
        x_full, rows_full = full.store.x.copy(), list(full.servo.rows)
        events_full = list(full.pop.events)
        R_full = full.servo.radius
    finally:
        full.destroy()
    assert len(events_full) >= 1  # a division under pressure
    ckpts = sorted((tmp_path / "full" / "checkpoints").glob("ckpt_*.h5"))
    mid = ckpts[len(ckpts) // 2 - 1]
    again = _run(common, out=tmp_path / "again", restart=mid)
    try:
        assert again.servo.radius == R_full
        assert np.array_equal(again.store.x, x_full)
        def norm(events):  # daughters come back from the checkpoint as lists
            return [[list(v) if isinstance(v, (list, tuple)) else v for v in e] for e in events]
        assert norm(again.pop.events) == norm(events_full)
        assert [list(r) for r in again.servo.rows] == [list(r) for r in rows_full]
    finally:
        again.destroy()
    rows = list(csv.DictReader((tmp_path / "again" / "confinement.csv").open()))
    assert len(rows) == len(rows_full) and float(rows[-1]["shell_kPa"]) == pytest.approx(rows_full[-1][2])


def test_a_rigid_shell_and_a_pressure_together_are_refused():
    with pytest.raises(SceneError, match="confinement.pressure"):
        load_scene("cluster_pressure", ["confinement.shell_radius=8"])


def test_pressure_study_script_on_a_small_case(tmp_path):
    """scripts/pressure_study.py end to end on one cell: 0 and 10 kPa after 1 h of free
    growth. At 10 kPa the shell holds the pressure, the cell goes quiescent (8 kPa
    threshold); the JSON, the table and the plot are written."""
    import json
    import subprocess
    import sys
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    js, png = tmp_path / "study.json", tmp_path / "study.png"
    r = subprocess.run([sys.executable, str(root / "scripts" / "pressure_study.py"), "--pressures", "0", "10",
                        "--seeds", "1", "--start", "1", "--ramp", "1", "--end", "6", "--jobs", "1",
                        "--timeout", "200", "--json", str(js), "--plot", str(png)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    doc = json.loads(js.read_text())
    free, pressed = doc["summary"]
    assert free["pressure_kPa"] == 0 and free["shell_pressure_kPa"] == 0.0
    assert pressed["shell_pressure_kPa"] == pytest.approx(10.0, rel=0.05)
    # the cell passes p_q = 8 kPa during the ramp (a single cell carries ~1.15 P)
    assert pressed["quiescent_fraction"] > 0.3 and pressed["mean_cell_pressure_kPa"] > 7.0
    assert free["quiescent_fraction"] == 0.0
    assert png.stat().st_size > 10_000 and "P (kPa)" in r.stdout

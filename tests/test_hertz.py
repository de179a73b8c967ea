"""Sphere-sphere Hertz: two equal cells stacked between rigid plates, pressed lightly
(hpccell.hertz). The fine mesh (s=4, r=16, pole refinement 2; 25,363 nodes per cell)
is where F/F_Hertz comes within 10 %: the single sphere between plates converges in the
radial layers, 1.133 → 1.095 → 1.082 → 1.075 for r = 8, 12, 16, 24 at 1 % (docs/two_cells.md)."""
import numpy as np
import pytest
from mpi4py import MPI

from hpccell.hertz import PlateStackRun, hertz_sphere_sphere
from hpccell.scene import load_scene

STACK = ["growth.law=none", "adhesion.kappa=0", "constraints.fixed=[]", "output.every=0", "loading.duration=1.0"]


def stack(level, layers, c, strain, steps=1):
    sc = load_scene("two_cells", STACK + [f"mesh.surface_level={level}", f"mesh.layers={layers}",
                                          f"mesh.pole_refinement={c}"])
    R = sc.semi_axes()[2]
    # by symmetry each cell is a sphere between two flat surfaces: the plates travel twice
    # the sphere-sphere approach
    run = PlateStackRun(sc, MPI.COMM_SELF, max_travel=2 * strain * 2 * R)
    try:
        return run, run.run_stack(steps)
    finally:
        run.destroy()


def test_hertz_formula_is_the_plate_formula_at_half_the_approach():
    # two equal spheres at approach δ = one sphere on a rigid plane at δ/2 (the flat interface)
    E, nu, R, d = 12.99, 0.45, 2.8, 0.05
    plate = 4.0 / 3.0 * E / (1 - nu**2) * np.sqrt(R) * (d / 2) ** 1.5
    assert hertz_sphere_sphere(d, R, E, nu) == pytest.approx(plate, rel=1e-12)


def test_stack_is_in_equilibrium_and_symmetric_on_a_coarse_mesh():
    run, recs = stack(3, 4, 1, 0.01, steps=2)
    for q in recs:
        assert q.contact_force > 0 and q.newton_its > 0
        assert q.plate_forces[0] == pytest.approx(q.plate_forces[1], rel=1e-6)  # mirror symmetry
        assert q.contact_force == pytest.approx(q.plate_forces[0], rel=1e-3)  # drag only: equilibrium
        assert q.approach == pytest.approx(0.5 * q.plate_travel, rel=0.03)  # each cell takes half


def test_two_equal_spheres_pressed_lightly_agree_with_hertz_at_a_fine_mesh():
    run, (q,) = stack(4, 16, 2, 0.01)
    assert q.approach / (2 * run.R) == pytest.approx(0.01, rel=0.03)
    assert 0.9 < q.ratio < 1.1, f"F/F_Hertz = {q.ratio:.4f} at approach/diameter 1 %"

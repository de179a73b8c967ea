"""The two-cell scene: the expected contact/adhesion sequence, mirror symmetry, the
penalty sweep, and that a scene pays only for the terms it declares."""
import numpy as np
from mpi4py import MPI

from hpccell import mesh as M
from hpccell.scene import load_scene
from hpccell.simulation import CompressionRun
from hpccell.twocells import TwoCellRun

SELF = MPI.COMM_SELF


def run_two(overrides):
    run = TwoCellRun(load_scene("two_cells", overrides), SELF)
    try:
        recs = run.run(writers=False)
    finally:
        run.destroy()
    return run, recs


def test_two_cell_sequence_contact_then_adhesion_then_nothing():
    run, recs = run_two(["output.every=0"])
    t = np.array([r.time for r in recs])
    fc = np.array([r.contact for r in recs])
    fa = np.array([r.adhesion for r in recs])
    pulled = t > run.scene.pulling.start
    assert (fc[(t > 2.0) & ~pulled] > 0).all()  # pressed while growing
    assert fc[~pulled].max() > 10 * fa[~pulled].max()  # contact dominates while pressed
    k0 = int(np.argmax(pulled & (fc == 0)))  # first pulled step without contact
    assert pulled[k0] and fc[k0] == 0 and fa[k0] > 0  # adhesion holds the cells ...
    assert fc[-1] == 0 and fa[-1] == 0  # ... until the bonds pass δ0
    sep = recs[int(np.argmax(pulled & (fc == 0) & (fa == 0)))].distance
    assert sep > 2 * run.scene.semi_axes()[0] * run.scene.growth.final  # separated beyond the grown diameters


def test_mirror_symmetric_setup_gives_mirror_symmetric_result():
    run, recs = run_two(["loading.steps=6", "loading.duration=6.0", "output.every=0"])
    st = run.store
    d = run.distance_at(recs[-1].time)
    x1 = st.x[st.node_ptr[0]:st.node_ptr[1]]
    x2 = st.x[st.node_ptr[1]:st.node_ptr[2]].copy()
    x2[:, 2] = d - x2[:, 2]
    assert recs[-1].contact > 1.0
    assert np.abs(x1 - x2).max() < 1e-6 * np.abs(x1).max()


def test_penetration_shrinks_as_the_penalty_grows_and_newton_converges():
    pens = []
    for fac in (10.0, 100.0, 1000.0, 10000.0):
        run, recs = run_two([f"contact.penalty_factor={fac}", "loading.steps=5", "loading.duration=5.0",
                             "adhesion.kappa=0", "output.every=0"])
        pens.append(run.contact_term.penetration(run.store.x).max())
        assert len(recs) == 5  # finished (a StepFailure would have raised)
        assert sum(r.cuts for r in recs) <= 5  # stiff penalties cut the step where contact spreads
    assert all(a > 3 * b for a, b in zip(pens, pens[1:]))  # ~1/κ over three decades


def test_scene_pays_only_for_what_it_declares():
    one = CompressionRun(load_scene("compression", ["loading.steps=2"]), SELF)
    one.run(writers=False)
    assert set(one.problem.counts) == {"elastic", "drag", "plates"}  # no contact, adhesion, search
    assert not hasattr(one, "verlet")
    one.destroy()
    run, _ = run_two(["adhesion.kappa=0", "loading.steps=3", "loading.duration=3.0", "output.every=0"])
    assert "adhesion" not in run.problem.counts and not run.adhesions
    assert run.problem.counts["contact"]["residual"] > 0 and run.list_builds >= 1
    sc = load_scene("two_cells", ["loading.steps=2", "loading.duration=2.0", "output.every=0",
                                  "constraints.fixed=[]", "constraints.fixed_xy=[]"])
    lone = TwoCellRun(sc, SELF, meshes=[M.ellipsoid_mesh(sc.semi_axes(), 1, 1)])  # one cell: no search
    lone.run(writers=False)
    assert lone.list_builds == 0 and set(lone.problem.counts) == {"elastic", "drag"}
    lone.destroy()
    no_drag = CompressionRun(load_scene("compression", ["loading.steps=2", "drag.eta=0"]), SELF)
    assert "drag" not in no_drag.problem.counts
    no_drag.destroy()

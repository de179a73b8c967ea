"""Adhesion term: gradient of the energy, exact tangent (FD check), action-reaction."""
import numpy as np
import pytest

from hpccell import mesh as M
from hpccell.cells import CellStore
from hpccell.neighbours import triangle_pair_candidates
from hpccell.physics.adhesion import CORE, Adhesion, adhesion_tangent, adhesion_tangent_cs
from tests.test_terms import _check_term

RNG = np.random.default_rng(3)


def two_cells(gap=0.3, level=2):
    R = 2.8
    a = M.ellipsoid_mesh((R, R, R), level, 1, centre=(0.0, 0.0, 0.0))
    b = M.ellipsoid_mesh((R, R, R), level, 1, centre=(2 * R + gap, 0.0, 0.0))
    return CellStore.from_meshes([0, 1], [a, b], 40.3, 4.48)


def term_for(st, d0=1.0, w=0.0, kappa=2.0):
    ta = st.tris[st.tri_ptr[0]:st.tri_ptr[1]]
    tb = st.tris[st.tri_ptr[1]:st.tri_ptr[2]]
    pairs = triangle_pair_candidates(st.x, ta, tb, d0 + 0.5)
    return Adhesion(ta[pairs[:, 0]], tb[pairs[:, 1]], kappa, d0, w)


def _away_from_kinks(t, x, margin=2e-3):
    ci = x[t.tri_i].mean(axis=1)
    cj = x[t.tri_j].mean(axis=1)
    r = np.linalg.norm(cj - ci, axis=1)
    bad = (np.abs(r - t.d0) < margin) | ((t.w > 0) & (np.abs(r - (t.d0 - t.w)) < margin))
    return not bad.any()


@pytest.mark.parametrize("w", [0.0, 0.3])
def test_adhesion_gradient_and_tangent(w):
    st = two_cells()
    for seed in range(20):
        x = st.x + 0.05 * np.random.default_rng(seed).standard_normal(st.x.shape)
        t = term_for(st, w=w)
        if _away_from_kinks(t, x):
            break
    assert _away_from_kinks(t, x)
    ci, cj = x[t.tri_i].mean(axis=1), x[t.tri_j].mean(axis=1)
    assert (np.linalg.norm(cj - ci, axis=1) < t.d0).sum() > 10  # many bonds active
    _check_term(t, x, h=1e-7)


@pytest.mark.parametrize("w", [0.0, 0.1])
def test_analytic_hessian_is_the_complex_step_one(w):
    """The analytic pair Hessian against the complex-step one (exact to round-off) on
    random triangle pairs in every branch of φ: the core (r < 0.1 δ₀), the linear part,
    the smoothed cut-off and beyond δ₀ (nothing)."""
    rng = np.random.default_rng(11)
    d0 = 0.5
    ti, tj = np.array([[0, 1, 2]]), np.array([[3, 4, 5]])
    bmap = np.arange(36, dtype=np.int32).reshape(1, -1)  # the pair's 6 x 6 node blocks, in order
    remap = np.empty(0, np.int64)

    def dense(blocks):
        return blocks.reshape(6, 6, 3, 3).transpose(0, 2, 1, 3).reshape(-1)
    seen = set()
    for r_target in np.concatenate([rng.uniform(0.0, CORE * d0, 8), rng.uniform(CORE * d0, d0 - w, 8),
                                    rng.uniform(d0 - w, d0, 8 if w else 0), [1.2 * d0]]):
        x = 0.3 * rng.standard_normal((6, 3))
        u = rng.standard_normal(3)
        x[3:] += r_target * u / np.linalg.norm(u) - (x[3:].mean(axis=0) - x[:3].mean(axis=0))
        exact, cs = np.zeros((36, 3, 3)), np.zeros((36, 3, 3))
        adhesion_tangent(x, ti, tj, 2.0, d0, w, exact, bmap, remap)
        adhesion_tangent_cs(x, ti, tj, 2.0, d0, w, cs, bmap, remap)
        exact, cs = dense(exact), dense(cs)
        r = np.linalg.norm(x[3:].mean(axis=0) - x[:3].mean(axis=0))
        seen.add("core" if r < CORE * d0 else "linear" if r < d0 - w else "cutoff" if r < d0 else "beyond")
        np.testing.assert_allclose(exact, cs, rtol=0, atol=1e-12 * max(np.abs(cs).max(), 1.0))
        assert np.abs(exact - exact.reshape(18, 18).T.ravel()).max() <= 1e-12 * max(np.abs(exact).max(), 1.0)
    assert seen == ({"core", "linear", "cutoff", "beyond"} if w else {"core", "linear", "beyond"})


def test_action_reaction_per_pair_and_in_total():
    st = two_cells()
    t = term_for(st, w=0.2)
    x = st.x + 0.05 * RNG.standard_normal(st.x.shape)
    f = t.pair_forces(x)
    scale = np.abs(f).max()
    assert scale > 0
    assert np.abs(f.sum(axis=1)).max() <= 1e-12 * scale  # every pair balances
    r = np.zeros_like(x)
    t.add_residual(x, r)
    fa = -r[st.node_ptr[0]:st.node_ptr[1]].sum(axis=0)
    fb = -r[st.node_ptr[1]:st.node_ptr[2]].sum(axis=0)
    assert np.allclose(fa, -fb, rtol=0, atol=1e-12 * np.abs(fa).max())
    assert fa[0] > 0 and fb[0] < 0  # the cells pull toward each other along x


def test_constant_magnitude_inside_the_cutoff():
    """w = 0: each bond pulls with κ A_i A_j (the chapter's eq. 1.14), independent of r."""
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 0.4], [0, 1, 0.4], [1, 0, 0.4]], float)
    for dz in (0.4, 0.7):
        q = p.copy()
        q[3:, 2] = dz
        t = Adhesion(np.array([[0, 1, 2]]), np.array([[3, 4, 5]]), 2.0, 1.0, 0.0)
        r = np.zeros_like(q)
        t.add_residual(q, r)
        # translate the second triangle: the derivative of U wrt its rigid motion along z
        assert -r[3:, 2].sum() == pytest.approx(-2.0 * 0.5 * 0.5)
    q[3:, 2] = 1.2  # beyond δ0: nothing
    r = np.zeros_like(q)
    t.add_residual(q, r)
    assert t.energy(q) == 0.0 and not r.any()

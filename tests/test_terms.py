"""Every term: residual = gradient of the energy, tangent = derivative of the residual
(central finite differences, relative error < 1e-6 at perturbed states), and J <= 0
handled as a domain error, never a NaN. No MPI, no PETSc."""
import numpy as np
import pytest
import scipy.sparse as sp

from hpccell import assembly as asm
from hpccell import mesh as M
from hpccell.physics.base import Maps, TermContext
from hpccell.physics.drag import Drag
from hpccell.physics.elastic import NeoHookeanGrowth, min_jacobian
from hpccell.physics.growth import LAWS, growth_factor
from hpccell.physics.plates import Plates

#: the seed of each check's random directions: every check draws its own, so that a
#: check does not depend on which tests ran before it (a shared generator made the
#: contact checks fail when test_terms.py ran first)
SEED = 12345
RNG = np.random.default_rng(SEED)


def _maps(term, x):
    """The block structure of the term's elements at x (a dynamic term's active ones)
    and its maps into it."""
    el = term.active_elements(x) if term.dynamic else term.elements()
    pat, _ = asm.union(len(x), [el])
    return pat, Maps(pat.block_map(el), np.empty(0, np.int64))


def _tangent_matrix(term, x, psd=False):
    """The term's tangent (its semi-definite version with ``psd``) at x, scalar CSR."""
    pat, maps = _maps(term, x)
    vals = np.zeros((pat.nnz, 3, 3))
    (term.add_tangent_psd if psd else term.add_tangent)(x, vals, maps)
    indptr, cols, v = asm.scalar_csr(pat, vals, pat.n, 3 * np.arange(pat.n))
    n = 3 * pat.n
    return sp.csr_matrix((v, cols, indptr), shape=(n, n))


def _check_term(term, x, h=1e-6, n_dirs=3):
    r = np.zeros_like(x)
    assert term.add_residual(x, r)
    K = _tangent_matrix(term, x)
    assert abs(K - K.T).max() <= 1e-12 * abs(K).max()  # Hessian of an energy
    scale = np.abs(x).max()
    rng = np.random.default_rng(SEED)
    for _ in range(n_dirs):
        v = rng.standard_normal(x.shape)
        v /= np.linalg.norm(v)
        eps = h * scale
        # gradient: energy difference along v
        de = (term.energy(x + eps * v) - term.energy(x - eps * v)) / (2 * eps)
        assert de == pytest.approx(np.sum(r * v), rel=1e-6, abs=1e-9 * np.abs(r).max())
        rp, rm = np.zeros_like(x), np.zeros_like(x)
        assert term.add_residual(x + eps * v, rp) and term.add_residual(x - eps * v, rm)
        fd = ((rp - rm) / (2 * eps)).ravel()
        an = K @ v.ravel()
        assert np.linalg.norm(fd - an) <= 1e-6 * np.linalg.norm(an)


def _cell(s=2, r=2):
    return M.ellipsoid_mesh((5.0, 6.0, 7.0), s, r)


@pytest.mark.parametrize("g", [1.0, 1.17])
def test_elastic_tangent_and_gradient(g):
    m = _cell()
    t = NeoHookeanGrowth(m.nodes, m.tets, 40.3, 4.48)
    t.set_growth(np.full(len(m.tets), g))
    x = m.nodes * np.array([1.1, 0.9, 1.05]) * g + 0.15 * RNG.standard_normal(m.nodes.shape)
    assert min_jacobian(x, t.tets, t.G, t.g) > 0.2
    _check_term(t, x)


def test_elastic_heterogeneous_constants_and_growth():
    m = _cell(1, 2)
    nt = len(m.tets)
    t = NeoHookeanGrowth(m.nodes, m.tets, RNG.uniform(10, 50, nt), RNG.uniform(1, 8, nt))
    t.set_growth(RNG.uniform(1.0, 1.3, nt))
    x = m.nodes * 1.1 + 0.1 * RNG.standard_normal(m.nodes.shape)
    _check_term(t, x)


def test_drag_tangent():
    m = _cell()
    d = Drag(M.nodal_volumes(m.nodes, m.tets, m.n_nodes), eta=0.3)
    d.update(TermContext(time=1.0, dt=0.25, x_prev=m.nodes.copy()))
    _check_term(d, m.nodes + 0.2 * RNG.standard_normal(m.nodes.shape))


def test_plates_tangent_away_from_the_kink():
    m = _cell()
    surf = m.surface_nodes
    areas = M.nodal_areas(m.nodes, m.tris, m.n_nodes)[surf]
    pl = Plates(surf, areas, [(0, 0, -1), (0, 0, 1), (1, 0, 0)], [(0, 0, 6.0), (0, 0, -6.2), (-4.5, 0, 0)], 250.0)
    x = m.nodes + 0.05 * RNG.standard_normal(m.nodes.shape)
    # keep every node at least 1e-3 µm from every plate so the FD steps never cross the kink
    for k in range(len(pl.normals)):
        d = (x[surf] - pl.points[k]) @ pl.normals[k]
        near = np.abs(d) < 1e-3
        x[surf[near]] += 2e-3 * pl.normals[k]
    assert (pl.penetration(x) > 0).sum() >= 10
    _check_term(pl, x)
    # action-reaction: the plates' forces on the body sum to minus their reactions
    r = np.zeros_like(x)
    pl.add_residual(x, r)
    body_force = -r.sum(axis=0)  # residual = gradient; the force on the body is its negative
    assert np.allclose(body_force, (pl.forces(x)[:, None] * pl.normals).sum(axis=0), rtol=1e-12)


def test_inverted_tet_is_a_domain_error_not_a_nan():
    m = _cell(1, 1)
    t = NeoHookeanGrowth(m.nodes, m.tets, 40.3, 4.48)
    x = m.nodes.copy()
    x[m.node_sets["centre"][0]] = m.nodes[m.node_sets["top"][0]] * 1.5  # push the centre out
    assert t.energy(x) == np.inf
    r = np.zeros_like(x)
    assert t.add_residual(x, r) is False
    assert np.isfinite(r).all()
    assert min_jacobian(x, t.tets, t.G, t.g) <= 0
    pat, maps = _maps(t, x)
    with pytest.raises(FloatingPointError):
        t.add_tangent(x, np.zeros((pat.nnz, 3, 3)), maps)


@pytest.mark.parametrize("law", LAWS)
def test_growth_laws_are_monotone_from_1_to_G(law):
    a = np.linspace(0, 3, 301)
    g = growth_factor(law, a, 1.26, 2.0)
    assert g[0] == 1.0
    assert (np.diff(g) >= 0).all()
    assert np.isclose(g[-1], 1.0 if law == "none" else 1.26)
    if law == "smooth":  # zero rate at both ends
        assert abs(g[1] - g[0]) < 1e-3 * (1.26 - 1) and abs(g[-100] - g[-101]) < 1e-9
    with pytest.raises(ValueError):
        growth_factor("exponential", a, 1.2, 1.0)


def test_block_map_places_each_tets_node_blocks():
    m = _cell(0, 1)
    t = NeoHookeanGrowth(m.nodes, m.tets, 40.3, 4.48)
    pat, maps = _maps(t, m.nodes)
    e = 3
    for p in range(4):
        for q in range(4):
            pos = maps.bmap[e, 4 * p + q]
            row = m.tets[e, p]
            assert pat.ptr[row] <= pos < pat.ptr[row + 1]
            assert pat.cols[pos] == m.tets[e, q]
    lone, _ = asm.union(3, [np.array([[0, 1]])])
    with pytest.raises(ValueError):
        lone.block_map(np.array([[0, 2]]))


def test_shell_gradient_tangent_and_pressure():
    from hpccell.physics.shell import Shell
    m = _cell()
    surf = m.surface_nodes
    areas = M.nodal_areas(m.nodes, m.tris, len(m.nodes))[surf]
    sh = Shell(surf, areas, centre=(0.2, -0.1, 0.3), radius=6.0, penalty=50.0)
    x = m.nodes * 1.05 + 0.01 * RNG.standard_normal(m.nodes.shape)
    pen = sh.penetration(x)
    assert 0 < (pen > 0).sum() < len(surf)  # some nodes outside, some inside: the kink is crossed
    _check_term(sh, x, h=1e-7)
    assert sh.pressure(x) == pytest.approx(sh.force(x) / (4 * np.pi * 36.0))
    assert Shell(surf, areas, (0, 0, 0), 100.0, 50.0).energy(x) == 0.0  # a wide shell: no contact

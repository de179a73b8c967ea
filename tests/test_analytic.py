"""Exact checks of docs/model.md §6 through the full solver (PETSc SNES on one rank)."""
import numpy as np
import pytest
from mpi4py import MPI

from hpccell import mesh as M
from hpccell.analytic import confined_growth_stress, uniaxial_lateral_stretch
from hpccell.petsc import Layout
from hpccell.physics.base import TermContext
from hpccell.physics.dirichlet import Dirichlet
from hpccell.physics.drag import Drag
from hpccell.physics.elastic import NeoHookeanGrowth
from hpccell.problem import Problem
from hpccell.solver import NonlinearSolver

LAM, MU = 40.3, 4.48


def _solve_relaxed(X, tets, g, constraints, x0, n_steps=4, eta=1e-5):
    """Quasi-static solves with drag anchored at the previous solution (drag → 0)."""
    comm = MPI.COMM_SELF
    el = NeoHookeanGrowth(X, tets, LAM, MU)
    el.set_growth(np.full(len(tets), g))
    drag = Drag(M.nodal_volumes(X, tets, len(X)), eta)
    pb = Problem(len(X), [el, drag], constraints)
    from hpccell.petsc import options
    options()["analytic_snes_atol"] = 1e-10  # tighter than the default: these are exact checks
    solver = NonlinearSolver(pb, Layout(comm, len(X)), prefix="analytic_")
    x = x0.copy()
    for _ in range(n_steps):
        pb.update(TermContext(time=0.0, dt=1.0, x_prev=x.copy()))
        res = solver.solve(x)
        assert res.converged, res
    solver.destroy()
    return el, x


@pytest.mark.parametrize("s,r,g", [(1, 1, 1.2), (2, 3, 1.26), (3, 2, 1.1)])
def test_free_growth_is_stress_free_with_volume_g3_V0(s, r, g):
    m = M.ellipsoid_mesh((5.0, 6.0, 7.0), s, r)
    V0 = M.mesh_volume(m.nodes, m.tets)
    c = m.node_sets["centre"]
    # the centre held (translation); start from an affine guess away from the answer
    el, x = _solve_relaxed(m.nodes, m.tets, g, [Dirichlet(c, m.nodes[c])], m.nodes * np.array([1.0, 1.1, 0.95]))
    assert M.mesh_volume(x, m.tets) == pytest.approx(g**3 * V0, rel=1e-10)
    sigma = el.cauchy_stress(x)
    assert np.abs(sigma).max() < 1e-10 * MU


@pytest.mark.parametrize("s,r,g", [(1, 1, 1.2), (2, 3, 1.15), (3, 4, 1.26)])
def test_confined_growth_gives_the_homogeneous_stress(s, r, g):
    m = M.ellipsoid_mesh((5.0, 6.0, 7.0), s, r)
    surf = m.surface_nodes
    x0 = m.nodes + 0.05 * np.random.default_rng(1).standard_normal(m.nodes.shape)
    x0[surf] = m.nodes[surf]
    el, x = _solve_relaxed(m.nodes, m.tets, g, [Dirichlet(surf, m.nodes[surf])], x0)
    sigma = el.cauchy_stress(x)
    expect = confined_growth_stress(g, LAM, MU)
    assert expect < 0  # growth against a rigid boundary compresses
    assert np.allclose(sigma, expect * np.eye(3), rtol=0, atol=1e-8 * abs(expect))


def _box(n=3, L=(2.0, 3.0, 4.0)):
    """Structured box of tets (6 per hex, Kuhn split)."""
    g = np.stack(np.meshgrid(*[np.linspace(0, l, n + 1) for l in L], indexing="ij"), -1).reshape(-1, 3)
    idx = np.arange((n + 1) ** 3).reshape(n + 1, n + 1, n + 1)
    tets = []
    paths = [(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)]
    for i in range(n):
        for j in range(n):
            for k in range(n):
                for p in paths:
                    c = np.array([i, j, k])
                    v = [idx[tuple(c)]]
                    for ax in p:
                        c = c.copy()
                        c[ax] += 1
                        v.append(idx[tuple(c)])
                    tets.append(v)
    tets = np.array(tets)
    return g, M._orient_positive(g, tets)


@pytest.mark.parametrize("stretch", [1.3, 0.8])
def test_homogeneous_uniaxial_stretch(stretch):
    X, tets = _box()
    H = X[:, 2].max()
    bottom = np.nonzero(np.isclose(X[:, 2], 0))[0]
    top = np.nonzero(np.isclose(X[:, 2], H))[0]
    origin = np.nonzero(np.all(np.isclose(X, 0), axis=1))[0]
    # the node at (Lx, 0, 0) keeps y = 0: no rigid rotation about z (the exact solution obeys it)
    on_x = np.nonzero(np.isclose(X[:, 1], 0) & np.isclose(X[:, 2], 0) & np.isclose(X[:, 0], X[:, 0].max()))[0]
    xt = X[top].copy()
    xt[:, 2] = stretch * H
    cons = [Dirichlet(bottom, X[bottom], components=(2,)), Dirichlet(top, xt, components=(2,)),
            Dirichlet(origin, X[origin]), Dirichlet(on_x, X[on_x], components=(1,))]
    x0 = X.copy()
    x0[:, 2] *= stretch
    el, x = _solve_relaxed(X, tets, 1.0, cons, x0, n_steps=6)
    l2 = uniaxial_lateral_stretch(stretch, LAM, MU)
    F = np.linalg.lstsq(np.c_[X, np.ones(len(X))], x, rcond=None)[0][:3].T  # best affine fit
    assert np.allclose(np.diag(F), [l2, l2, stretch], rtol=1e-8)
    assert np.allclose(F - np.diag(np.diag(F)), 0, atol=1e-8)
    sigma = el.cauchy_stress(x)
    assert np.abs(sigma[:, :2, :2]).max() < 1e-8 * MU  # laterally free
    J = stretch * l2**2
    szz = (MU * (stretch**2 - 1) + LAM * np.log(J)) / J
    assert np.allclose(sigma[:, 2, 2], szz, rtol=1e-8)


def test_solver_reports_a_domain_error_instead_of_nan():
    """Starting inside the domain-error region: SNES stops with DIVERGED_FUNCTION_DOMAIN
    on the rank, through SNESSetFunctionDomainError (petsc4py 3.18 lacks the wrapper)."""
    m = M.ellipsoid_mesh((5.0, 5.0, 5.0), 1, 1)
    el = NeoHookeanGrowth(m.nodes, m.tets, LAM, MU)
    drag = Drag(M.nodal_volumes(m.nodes, m.tets, m.n_nodes), 1e-5)
    pb = Problem(m.n_nodes, [el, drag])
    solver = NonlinearSolver(pb, Layout(MPI.COMM_SELF, m.n_nodes), prefix="domain_")
    pb.update(TermContext(dt=1.0, x_prev=m.nodes.copy()))
    x = m.nodes.copy()
    x[m.node_sets["centre"][0]] = 2.0 * m.nodes[m.node_sets["top"][0]]
    res = solver.solve(x)
    assert not res.converged and res.domain_error and res.reason == "DIVERGED_FUNCTION_DOMAIN"
    assert np.isfinite(x).all()
    solver.destroy()


def test_energy_line_search_backs_off_an_inverting_step():
    """A load step whose full Newton step would invert tets still converges: the energy
    is +inf there and the backtracking line search shortens the step."""
    m = M.ellipsoid_mesh((5.0, 5.0, 5.0), 2, 2)
    el = NeoHookeanGrowth(m.nodes, m.tets, LAM, MU)
    infinite = []
    energy = el.energy
    el.energy = lambda x: infinite.append(energy(x)) or infinite[-1]
    drag = Drag(M.nodal_volumes(m.nodes, m.tets, m.n_nodes), 1e-3)
    c = m.node_sets["centre"]
    pb = Problem(m.n_nodes, [el, drag], [Dirichlet(c, m.nodes[c])])
    solver = NonlinearSolver(pb, Layout(MPI.COMM_SELF, m.n_nodes), prefix="backoff_")
    pb.update(TermContext(dt=1.0, x_prev=m.nodes.copy()))
    x = m.nodes * 2.5  # far from equilibrium: full Newton steps overshoot through J = 0
    res = solver.solve(x)
    assert res.converged, res
    assert np.inf in infinite  # some trial points were outside the domain ...
    assert np.allclose(x, m.nodes, atol=1e-4)  # ... and were backed off
    solver.destroy()


def _growing_cell_solver(prefix):
    m = M.ellipsoid_mesh((5.0, 5.0, 5.0), 2, 2)
    el = NeoHookeanGrowth(m.nodes, m.tets, LAM, MU)
    el.set_growth(np.full(len(m.tets), 1.2))
    drag = Drag(M.nodal_volumes(m.nodes, m.tets, m.n_nodes), 1e-3)
    c = m.node_sets["centre"]
    pb = Problem(m.n_nodes, [el, drag], [Dirichlet(c, m.nodes[c])])
    solver = NonlinearSolver(pb, Layout(MPI.COMM_SELF, m.n_nodes), prefix=prefix)
    pb.update(TermContext(dt=1.0, x_prev=m.nodes.copy()))
    return m, solver


def test_watch_stops_a_solve_where_its_state_goes_stale_and_changes_nothing_else():
    """NonlinearSolver.watch: a predicate that never fires leaves the solve as it was (the
    convergence test is PETSc's default, bit for bit); one that fires at the third
    iteration stops the solve there with the iterate written back (SolveResult.stale),
    and an unwatched solve from it ends where the uninterrupted one does."""
    m, plain = _growing_cell_solver("watch_plain_")
    x_plain = m.nodes.copy()
    r_plain = plain.solve(x_plain)
    assert r_plain.converged and r_plain.newton_its >= 4
    plain.destroy()

    m, quiet = _growing_cell_solver("watch_quiet_")
    seen = []
    quiet.watch(lambda x: seen.append(x.copy()) or False)
    x_quiet = m.nodes.copy()
    r_quiet = quiet.solve(x_quiet)
    assert (r_quiet.converged, r_quiet.newton_its, r_quiet.stale) == (True, r_plain.newton_its, False)
    assert np.array_equal(x_quiet, x_plain)
    assert len(seen) == r_plain.newton_its - 1 and seen[0].shape == m.nodes.shape  # iterations 1 ... last-1
    quiet.destroy()

    m, stopped = _growing_cell_solver("watch_stop_")
    calls = []
    stopped.watch(lambda x: calls.append(1) or len(calls) >= 3)
    x = m.nodes.copy()
    r1 = stopped.solve(x)
    assert r1.stale and not r1.converged and r1.newton_its == 3 and r1.reason == "STOPPED_STALE"
    assert not np.array_equal(x, m.nodes) and np.isfinite(x).all()  # the iterate, written back
    r2 = stopped.solve(x, watch=False)
    assert r2.converged and not r2.stale and len(calls) == 3  # unwatched: the predicate is not asked
    assert np.allclose(x, x_plain, atol=1e-6)
    stopped.destroy()

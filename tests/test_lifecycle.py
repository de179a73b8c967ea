"""The life-cycle rules (hpccell.lifecycle): counter-based randomness, the decision tree,
ids, Hertwig division geometry, and the population growth the hazards imply."""
import numpy as np
import pytest

from hpccell import lifecycle as lc
from hpccell import mesh as M


def test_random_numbers_depend_only_on_seed_id_step_purpose():
    a = lc.uniform(7, [3, 10, 42], 5, "divide")
    b = lc.uniform(7, [42, 3], 5, "divide")  # another order, a subset: same numbers per id
    assert a[0] == b[1] and a[2] == b[0]
    assert not np.isclose(a[0], lc.uniform(7, [3], 6, "divide")[0])  # another step
    assert not np.isclose(a[0], lc.uniform(7, [3], 5, "die")[0])  # another purpose
    assert not np.isclose(a[0], lc.uniform(8, [3], 5, "divide")[0])  # another seed
    u = lc.uniform(1, np.arange(4000), 3, "divide")
    assert abs(u.mean() - 0.5) < 0.02 and 0 <= u.min() and u.max() < 1


def test_decision_tree():
    r = lc.Rates(min_age=10.0, division_rate=50.0, quiescence_pressure=5.0, death_rate=0.0,
                 death_pressure=8.0, death_slope=100.0)
    ids = np.arange(4)
    age = np.array([5.0, 12.0, 12.0, 12.0])
    p = np.array([0.0, 0.0, 6.0, 9.0])
    d = lc.decide(r, ids, age, p, np.zeros(4, np.int8), step=1, dt=1.0)
    assert d.divide.tolist() == [False, True, False, False]  # too young; divides; quiescent; dies
    assert d.phase.tolist() == [lc.GROWING, lc.GROWING, lc.QUIESCENT, lc.QUIESCENT]
    assert d.die.tolist() == [False, False, False, True]
    back = lc.decide(r, ids, age, np.zeros(4), d.phase, step=2, dt=1.0)
    assert back.phase[2] == lc.GROWING  # the pressure dropped: growing again


def test_daughter_ids_follow_the_mothers_ids():
    ids, nxt = lc.assign_ids(10, [7, 3, 5])
    assert ids == {3: (10, 11), 5: (12, 13), 7: (14, 15)} and nxt == 16


def test_hertwig_division_halves_the_volume_across_the_longest_axis():
    rot = np.linalg.qr(np.random.default_rng(3).standard_normal((3, 3)))[0]
    rot *= np.sign(np.linalg.det(rot))
    m = M.ellipsoid_mesh((3.0, 2.0, 1.5), 2, 2, centre=(1.0, -2.0, 0.5), rotation=rot)
    vol, c, _, _ = lc.principal_axes(m.nodes, m.tets)
    halves, n = lc.daughter_ellipsoids(m.nodes, m.tets)
    assert abs(abs(n @ rot[:, 0]) - 1) < 1e-6  # the cut is normal to the longest axis
    fill = vol / (4 / 3 * np.pi * 3.0 * 2.0 * 1.5)  # the mesh's share of its ellipsoid
    assert fill < 0.98
    ext = []
    for axes, centre, R in lc.daughter_ellipsoids(m.nodes, m.tets, fill)[0]:
        d = M.ellipsoid_mesh(axes, 2, 2, centre=centre, rotation=R)
        # sized by the fill, the two daughter meshes hold the mother's mesh volume
        assert M.mesh_volume(d.nodes, d.tets) == pytest.approx(0.5 * vol, rel=0.01)
        assert fill * 4 / 3 * np.pi * np.prod(axes) == pytest.approx(0.5 * vol, rel=1e-12)
        s = (d.nodes - c) @ n
        ext.append((s.min(), s.max()))
    (lo1, hi1), (lo2, hi2) = sorted(ext)
    assert hi1 <= 1e-9 and lo2 >= -1e-9  # each on its side of the cut: no overlap
    assert hi1 > -0.05 and lo2 < 0.05  # and touching it


def _round_mother(perturb=0.0, seed=0):
    """A free-grown round mother: the 42-node icosphere cell, whose principal variances
    are equal (icosahedral symmetry), its nodes moved by perturb µm at random."""
    m = M.ellipsoid_mesh((2.8, 2.8, 2.8), 1, 1, centre=(1.0, 2.0, -0.5))
    x = m.nodes + perturb * np.random.default_rng(seed).standard_normal(m.nodes.shape)
    return x, m.tets


def test_a_round_mother_divides_along_a_keyed_random_axis_that_round_off_cannot_change():
    x, tets = _round_mother()
    _, _, w, _ = lc.principal_axes(x, tets)
    assert (w[-1] - w[0]) / w[-1] < 1e-12  # degenerate: eigh's eigenvector is round-off's choice
    a, n = lc.daughter_ellipsoids(x, tets, key=(5, 0, 21))
    for k in range(3):  # positions that differ by round-off (as between rank counts)
        b, m = lc.daughter_ellipsoids(*_round_mother(1e-13, k), key=(5, 0, 21))
        assert np.abs(n - m).max() < 1e-9
        for (ax1, c1, r1), (ax2, c2, r2) in zip(a, b):  # and the daughters' frames with it
            assert np.allclose(ax1, ax2, rtol=1e-9) and np.allclose(c1, c2, atol=1e-9)
            assert np.allclose(r1, r2, atol=1e-8) and np.linalg.det(r1) > 0
    assert np.abs(lc.daughter_ellipsoids(x, tets, key=(5, 0, 21))[1] - n).max() == 0  # reproducible
    assert abs(lc.daughter_ellipsoids(x, tets, key=(5, 0, 22))[1] @ n) < 0.999  # another tick: another axis
    # over many keys the axis is uniform on the sphere: mean 0, second moment I/3
    ns = np.array([lc.daughter_ellipsoids(x, tets, key=(1, i, 3))[1] for i in range(300)])
    assert np.abs(ns.mean(axis=0)).max() < 0.12
    assert np.abs(ns.T @ ns / len(ns) - np.eye(3) / 3).max() < 0.08


@pytest.mark.parametrize("stretch, random_axis", [(1.002, True), (1.02, False)])
def test_the_axis_tolerance_separates_round_from_elongated(stretch, random_axis):
    """Variances within lifecycle.axis_tolerance (1 %) of the largest count as equal: an
    axis 0.2 % longer (variance +0.4 %) is still round; 2 % longer (+4 %) is the cut's
    normal, with a keyed sign."""
    m = M.ellipsoid_mesh((2.8 * stretch, 2.8, 2.8), 1, 1)
    ns = np.array([lc.daughter_ellipsoids(m.nodes, m.tets, key=(1, i, 3))[1] for i in range(40)])
    along = np.abs(ns[:, 0])
    if random_axis:
        assert along.min() < 0.9
    else:
        assert np.allclose(along, 1.0, atol=1e-9)
        assert 5 < (ns[:, 0] > 0).sum() < 35  # both signs occur


def test_stable_frame_is_the_reference_inside_a_degenerate_eigenspace():
    rng = np.random.default_rng(2)
    Q = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    w = np.array([1.0, 4.0, 4.0])  # one short axis, two equal long ones (a hemisphere)
    ref = rng.standard_normal((3, 3))
    frames = []
    for k in range(4):
        C = Q @ np.diag(w) @ Q.T + 1e-14 * rng.standard_normal((3, 3))
        ww, vv = np.linalg.eigh(0.5 * (C + C.T))
        frames.append(lc.stable_frame(ww, vv, ref, 0.01))
    for F in frames:
        assert np.allclose(F, frames[0], atol=1e-10)
        assert np.allclose(F.T @ F, np.eye(3), atol=1e-12) and np.linalg.det(F) > 0
        assert abs(abs(F[:, 0] @ Q[:, 0]) - 1) < 1e-10  # the distinct axis is kept
        C = Q @ np.diag(w) @ Q.T
        assert np.allclose(F.T @ C @ F, np.diag(w), atol=1e-9)  # and it is an eigenframe


def test_keyed_normals_are_reproducible_standard_normals():
    z = lc.keyed_normals(3, 7, 11, "division_axis", (2, 3))
    assert np.array_equal(z, lc.keyed_normals(3, 7, 11, "division_axis", (2, 3)))
    assert not np.allclose(z, lc.keyed_normals(3, 7, 12, "division_axis", (2, 3)))
    big = np.concatenate([lc.keyed_normals(1, i, 0, "division_frame", (9,)) for i in range(2000)])
    assert abs(big.mean()) < 0.03 and abs(big.std() - 1) < 0.03


def simulate_population(rates, seed, t_end, interval):
    """The decision process alone (no mechanics): ages advance, cells divide."""
    r = lc.Rates(**{**rates.__dict__, "seed": seed})
    ids, age, nxt = np.array([0]), np.array([0.0]), 1
    counts = []
    for m in range(1, int(round(t_end / interval)) + 1):
        age = age + interval
        d = lc.decide(r, ids, np.round(age, 9), np.zeros(len(ids)), np.zeros(len(ids), np.int8), m, interval)
        kids, nxt = lc.assign_ids(nxt, ids[d.divide])
        keep = ~d.divide
        new = np.array([c for mo in sorted(kids) for c in kids[mo]], np.int64)
        ids = np.concatenate([ids[keep], new])
        age = np.concatenate([age[keep], np.zeros(len(new))])
        counts.append(len(ids))
    return np.arange(1, len(counts) + 1) * interval, np.array(counts)


@pytest.mark.parametrize("cycle", ["exponential", "gamma"])
def test_population_grows_at_the_rate_the_hazards_imply(cycle):
    """Over 6 seeds, the fitted exponential rate of ln N(t) in its late phase (N from 64
    to 2,000) matches the Euler-Lotka rate within 5 % (measured: +1.5 % exponential,
    +1.0 % gamma, the discrete 0.25 h ticks; seed-to-seed spread 1 %)."""
    rates = lc.Rates(min_age=8.0, division_rate=0.5, cycle=cycle, gamma_shape=6.0, gamma_mean=12.0)
    r_true = rates.growth_rate()
    fits = []
    for seed in range(6):
        t, n = simulate_population(rates, seed, 11 * np.log(2) / r_true, 0.25)
        late = (n >= 64) & (n <= 2000)
        fits.append(np.polyfit(t[late], np.log(n[late]), 1)[0])
    assert np.mean(fits) == pytest.approx(r_true, rel=0.05), (np.mean(fits), r_true, fits)
    assert np.std(fits) < 0.05 * r_true

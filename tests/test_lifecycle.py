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

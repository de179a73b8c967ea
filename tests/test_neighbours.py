"""Neighbour search: the k-d-tree broad and narrow phases agree with brute force, and
the Verlet list rebuilds exactly when a node has moved more than half the skin."""
import itertools

import numpy as np
import pytest

from hpccell import mesh as M
from hpccell.cells import CellStore
from hpccell.neighbours import (VerletList, bounding_spheres, candidate_pairs, cluster_triangle_pair_candidates,
                                node_triangle_candidates, triangle_pair_candidates)

RNG = np.random.default_rng(7)


def lattice(n_side, spacing=10.0, radius=5.2, level=1, jitter=0.5):
    meshes = []
    for idx in itertools.product(range(n_side), repeat=3):
        centre = np.array(idx, float) * spacing + RNG.uniform(-jitter, jitter, 3)
        meshes.append(M.ellipsoid_mesh((radius, radius * 0.9, radius * 1.1), level, 1, centre=centre))
    return CellStore.from_meshes(np.arange(len(meshes)), meshes, 40.3, 4.48)


def _brute_pairs(x, store, reach):
    out = []
    for i in range(store.n_cells):
        for j in range(i + 1, store.n_cells):
            a = np.unique(store.tris[store.tri_ptr[i]:store.tri_ptr[i + 1]])
            b = np.unique(store.tris[store.tri_ptr[j]:store.tri_ptr[j + 1]])
            d = np.linalg.norm(x[a][:, None] - x[b][None], axis=2).min()
            out.append((i, j, d))
    return out


def test_bounding_spheres_contain_every_surface_node():
    st = lattice(2)
    sph = bounding_spheres(st.x, st.tris, st.tri_ptr)
    for c in range(st.n_cells):
        nodes = np.unique(st.tris[st.tri_ptr[c]:st.tri_ptr[c + 1]])
        assert np.allclose(sph.centres[c], st.x[nodes].mean(axis=0))
        assert np.linalg.norm(st.x[nodes] - sph.centres[c], axis=1).max() == pytest.approx(sph.radii[c])


@pytest.mark.parametrize("reach", [0.0, 0.5, 3.0])
def test_candidate_pairs_contain_every_close_pair(reach):
    st = lattice(3)
    pairs = {tuple(p) for p in candidate_pairs(bounding_spheres(st.x, st.tris, st.tri_ptr), reach)}
    for i, j, d in _brute_pairs(st.x, st, reach):
        if d < reach:
            assert (i, j) in pairs  # never miss an interacting pair
    sph = bounding_spheres(st.x, st.tris, st.tri_ptr)
    for i, j in pairs:  # and every listed pair really overlaps as inflated spheres
        assert np.linalg.norm(sph.centres[i] - sph.centres[j]) < sph.radii[i] + sph.radii[j] + reach


def test_empty_and_single_cell():
    assert candidate_pairs(bounding_spheres(*(lambda s: (s.x, s.tris, s.tri_ptr))(lattice(1))), 1.0).shape == (0, 2)


def test_narrow_phase_against_brute_force():
    st = lattice(2, spacing=10.0, radius=5.3, level=2)
    reach = 0.8
    for i, j in candidate_pairs(bounding_spheres(st.x, st.tris, st.tri_ptr), reach):
        na = np.unique(st.tris[st.tri_ptr[i]:st.tri_ptr[i + 1]])
        tb = st.tris[st.tri_ptr[j]:st.tri_ptr[j + 1]]
        ni, ti = node_triangle_candidates(st.x, na, tb, reach)
        got = set(zip(ni.tolist(), ti.tolist()))
        # brute force: node-to-triangle distance bounded below by |x - c| - circumradius
        p = st.x[tb]
        c = p.mean(axis=1)
        circ = np.linalg.norm(p - c[:, None], axis=2).max(axis=1)
        for a in range(len(na)):
            d = np.linalg.norm(st.x[na[a]] - c, axis=1)
            for t in np.nonzero(d <= reach + circ)[0]:
                assert (a, int(t)) in got
        assert len(got) == int(sum(((np.linalg.norm(st.x[na][:, None] - c[None], axis=2)) <= reach + circ).ravel()))
        ta = st.tris[st.tri_ptr[i]:st.tri_ptr[i + 1]]
        tt = triangle_pair_candidates(st.x, ta, tb, 2.0)
        ca, cb = st.x[ta].mean(axis=1), st.x[tb].mean(axis=1)
        want = np.argwhere(np.linalg.norm(ca[:, None] - cb[None], axis=2) <= 2.0)
        assert np.array_equal(tt, want[np.lexsort((want[:, 1], want[:, 0]))])


def test_verlet_list_rebuilds_only_past_half_the_skin():
    st = lattice(2)
    v = VerletList(interaction_range=0.5, skin=1.0)
    assert v.update(st.x, st.tris, st.tri_ptr) and v.builds == 1
    x = st.x.copy()
    x[3] += [0.49, 0.0, 0.0]
    assert not v.update(x, st.tris, st.tri_ptr) and v.builds == 1
    x[3] += [0.02, 0.0, 0.0]
    assert v.update(x, st.tris, st.tri_ptr) and v.builds == 2
    with pytest.raises(ValueError):
        VerletList(0.5, 0.0)


def test_verlet_list_stays_valid_between_rebuilds():
    """Random motions below skin/2: no pair within range is ever missing from the list."""
    st = lattice(2, spacing=10.6)
    v = VerletList(interaction_range=0.3, skin=1.2)
    x = st.x.copy()
    for _ in range(6):
        x = x + RNG.uniform(-0.1, 0.1, x.shape)
        v.update(x, st.tris, st.tri_ptr)
        listed = {tuple(p) for p in v.pairs}
        for i, j, d in _brute_pairs(x, st, 0.3):
            if d < 0.3:
                assert (i, j) in listed


def test_cluster_narrow_phase_matches_per_pair_narrow_phase():
    from hpccell.neighbours import cluster_node_triangle_candidates
    st = lattice(2, spacing=10.0, radius=5.3, level=1)
    reach = 0.7
    nodes, tris = cluster_node_triangle_candidates(st.x, st.tris, st.tri_ptr, reach)
    got = set(zip(nodes.tolist(), tris.tolist()))
    want = set()
    for a in range(st.n_cells):
        na = np.unique(st.tris[st.tri_ptr[a]:st.tri_ptr[a + 1]])
        for b in range(st.n_cells):
            if a == b:
                continue
            ni, ti = node_triangle_candidates(st.x, na, st.tris[st.tri_ptr[b]:st.tri_ptr[b + 1]], reach)
            want |= set(zip(na[ni].tolist(), (ti + st.tri_ptr[b]).tolist()))
    assert got == want and len(got) > 0


def _stale(x0, x, skin):
    """ClusterRun._needs_rebuild on its own (one rank)."""
    from types import SimpleNamespace
    from mpi4py import MPI
    from hpccell.cluster import ClusterRun
    run = SimpleNamespace(_x_built=x0, layout=SimpleNamespace(mpi=MPI.COMM_SELF),
                          scene=SimpleNamespace(contact=SimpleNamespace(skin=skin)))
    return ClusterRun._needs_rebuild(run, x)


def test_cluster_lists_outlive_a_translation_and_an_expansion_but_not_a_contraction():
    """The cluster's staleness test takes out a translation and a dilation ε ≥ 0 (under
    which no two surfaces come closer): a cluster moved by 5 skins and grown by 10 % keeps
    its lists, one node moved by 0.6 skin against it does not, nor does a 10 %
    contraction (it brings surfaces together)."""
    rng = np.random.default_rng(4)
    x0 = rng.uniform(-20.0, 20.0, (500, 3))
    skin = 0.4
    c = x0.mean(axis=0)
    grown = c + 1.1 * (x0 - c) + np.array([2.0, -0.5, 1.0])
    assert not _stale(x0, x0.copy(), skin)
    assert not _stale(x0, grown, skin)
    moved = grown.copy()
    moved[17] += 0.6 * skin * np.array([0.0, 0.6, 0.8])
    assert _stale(x0, moved, skin)
    assert _stale(x0, c + 0.9 * (x0 - c), skin)
    assert _stale(None, x0, skin)


def test_cluster_lists_miss_no_pair_while_they_are_not_stale():
    """Random expansions and contractions, translations and motions of their own: whenever the lists are
    not stale, no two points came closer than their distance at the build less the skin
    (the guarantee a candidate list built with that skin needs)."""
    rng = np.random.default_rng(5)
    skin = 0.4
    checked = 0
    for trial in range(40):
        x0 = rng.uniform(-5.0, 5.0, (120, 3))
        c = x0.mean(axis=0)
        x = c + (1.0 + rng.uniform(-0.05, 0.2)) * (x0 - c) + rng.normal(0.0, 1.0, 3) \
            + rng.normal(0.0, rng.uniform(0.02, 0.2), x0.shape)
        if _stale(x0, x, skin):
            continue
        checked += 1
        d0 = np.linalg.norm(x0[:, None] - x0[None], axis=2)
        d = np.linalg.norm(x[:, None] - x[None], axis=2)
        assert (d >= d0 - skin - 1e-12).all()
    assert checked >= 10


def test_cluster_triangle_pairs_are_the_per_pair_lists_in_one_pass():
    """The adhesion candidates of many cell pairs from one k-d tree: the concatenation of
    the per-pair lists, pair after pair in the given order and orientation (a pair given
    as (j, i) lists j's triangles first)."""
    st = lattice(3, spacing=10.0, radius=5.3, level=1)
    reach = 1.4
    pairs = candidate_pairs(bounding_spheres(st.x, st.tris, st.tri_ptr), reach)
    assert len(pairs) >= 20
    pairs = np.array(pairs)[np.random.default_rng(3).permutation(len(pairs))]
    pairs[::3] = pairs[::3, ::-1]
    ta, tb = cluster_triangle_pair_candidates(st.x, st.tris, st.tri_ptr, pairs, reach)
    wa, wb = [], []
    for i, j in pairs:
        a = np.arange(st.tri_ptr[i], st.tri_ptr[i + 1])
        b = np.arange(st.tri_ptr[j], st.tri_ptr[j + 1])
        tt = triangle_pair_candidates(st.x, st.tris[a], st.tris[b], reach)
        wa.append(a[tt[:, 0]])
        wb.append(b[tt[:, 1]])
    assert len(ta) > 100
    assert np.array_equal(ta, np.concatenate(wa)) and np.array_equal(tb, np.concatenate(wb))


def test_pair_candidates_are_the_k_d_tree_ones_of_those_pairs():
    """The per-pair compiled narrow phase against the k-d tree over every point and
    triangle kept to the same cell pairs (both directions): the same (point, triangle)
    list, in the same order, for surface nodes and for points off the nodes (edge
    midpoints), with some cell pairs left out."""
    from hpccell.neighbours import cluster_point_triangle_candidates, pair_point_triangle_candidates
    st = lattice(2, spacing=5.2, radius=2.8, level=1)
    rng = np.random.default_rng(3)
    x = st.x + rng.uniform(-0.15, 0.15, st.x.shape)
    cell_of_node = np.repeat(np.arange(st.n_cells), np.diff(st.node_ptr))
    surf = np.unique(st.tris)
    e = np.unique(np.sort(st.tris[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    pts = np.concatenate([x[surf], 0.5 * (x[e[:, 0]] + x[e[:, 1]])])
    cell = np.concatenate([cell_of_node[surf], cell_of_node[e[:, 0]]])
    order = np.argsort(cell, kind="stable")
    pts, cell = pts[order], cell[order]
    n = st.n_cells
    every = np.array([(a, b) for a in range(n) for b in range(a + 1, n)])
    pairs = every[rng.random(len(every)) < 0.7]
    for reach in (0.4, 1.0):
        ni, ti = cluster_point_triangle_candidates(pts, cell, x, st.tris, st.tri_ptr, reach)
        ct = np.searchsorted(st.tri_ptr, ti, side="right") - 1
        key = np.minimum(cell[ni], ct) * n + np.maximum(cell[ni], ct)
        keep = np.isin(key, pairs[:, 0] * n + pairs[:, 1])
        got = pair_point_triangle_candidates(pts, cell, x, st.tris, st.tri_ptr, pairs[:, ::-1], reach)
        assert keep.sum() > 50
        assert np.array_equal(got[0], ni[keep]) and np.array_equal(got[1], ti[keep])

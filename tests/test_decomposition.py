"""decomposition/: the initial contiguous assignment and the imbalance metric."""
import numpy as np
import pytest

from decomposition import contiguous_partition, imbalance


def test_contiguous_partition_balances_and_keeps_order():
    w = np.array([3, 1, 1, 1, 2, 2, 1, 1], float)
    parts = contiguous_partition(w, 3)
    assert (np.diff(parts) >= 0).all() and parts.min() == 0 and parts.max() == 2
    assert imbalance(w, parts, 3) <= 1.5


def test_more_parts_than_cells_leaves_parts_empty():
    parts = contiguous_partition([5.0], 3)
    assert parts.tolist() == [1]  # one cell: one part owns it, the others own nothing
    assert imbalance([5.0], parts, 3) == pytest.approx(3.0)
    assert contiguous_partition([], 4).size == 0


def test_bad_input():
    with pytest.raises(ValueError):
        contiguous_partition([1.0], 0)
    with pytest.raises(ValueError):
        contiguous_partition([-1.0], 2)


# --- cell graph, METIS partition, relabelling, migration plans ------------------------

from decomposition import (  # noqa: E402
    cell_graph, diffuse, edge_cut, halo_stats, match_parts, migration_plan, part_weights, partition, repartition)
import decomposition.migration as migration  # noqa: E402

DOFS = 129  # 3 x 43 nodes of a coarse cell


def lattice_pairs(nx: int, ny: int, nz: int) -> np.ndarray:
    """6-neighbour pairs of an nx x ny x nz lattice, cell id = (x * ny + y) * nz + z."""
    idx = np.arange(nx * ny * nz).reshape(nx, ny, nz)
    return np.concatenate([np.stack([idx[:-1].ravel(), idx[1:].ravel()], 1),
                           np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], 1),
                           np.stack([idx[:, :, :-1].ravel(), idx[:, :, 1:].ravel()], 1)])


@pytest.fixture(scope="module")
def cube():
    return cell_graph(1000, lattice_pairs(10, 10, 10), np.full(2700, 40), np.full(1000, DOFS))


def grown(extra_rows: int, old_parts: np.ndarray):
    """The 10^3 cube plus extra_rows * 10 cells in an 11th x-layer, each new cell owned by
    the owner of its x-neighbour (as after divisions)."""
    n = 1000 + 10 * extra_rows
    pairs = lattice_pairs(11, 10, 10)
    pairs = pairs[(pairs < n).all(axis=1)]
    g = cell_graph(n, pairs, None, np.full(n, DOFS))
    return g, np.concatenate([old_parts, old_parts[900:900 + 10 * extra_rows]])


def test_cell_graph_is_symmetric_csr_with_merged_duplicates():
    g = cell_graph(4, [(0, 1), (1, 0), (2, 1), (2, 3)], [1, 2, 5, 1], [3, 1, 1, 1])
    assert g.n_cells == 4 and g.n_edges == 3
    assert g.xadj.tolist() == [0, 1, 3, 5, 6]
    assert g.adjncy.tolist() == [1, 0, 2, 1, 3, 2]
    assert g.eweights.tolist() == [3, 3, 5, 5, 1, 1]  # (0,1) and (1,0) merged: 1 + 2
    assert g.vweights.tolist() == [3, 1, 1, 1]
    d = cell_graph(3, [(0, 2)])
    assert d.eweights.tolist() == [1, 1] and d.vweights.tolist() == [1, 1, 1]
    assert cell_graph(0, []).n_cells == 0 and cell_graph(5, np.empty((0, 2), int)).n_edges == 0


def test_cell_graph_bad_input_names_the_problem():
    with pytest.raises(ValueError, match=r"pairs\[1\] = \(2, 2\) is a self-pair"):
        cell_graph(3, [(0, 1), (2, 2)])
    with pytest.raises(ValueError, match=r"pairs\[0\] = \(0, 3\).*out of range"):
        cell_graph(3, [(0, 3)])
    with pytest.raises(ValueError, match="out of range"):
        cell_graph(3, [(-1, 0)])
    with pytest.raises(ValueError, match=r"shape \(m, 2\)"):
        cell_graph(3, [0, 1, 2])
    with pytest.raises(ValueError, match="pair_weights must have length 1"):
        cell_graph(3, [(0, 1)], [1, 2])
    with pytest.raises(ValueError, match="pair_weights must be >= 1"):
        cell_graph(3, [(0, 1)], [0])
    with pytest.raises(ValueError, match="pair_weights must hold integers"):
        cell_graph(3, [(0, 1)], [1.5])
    with pytest.raises(ValueError, match="vertex_weights must have length 3"):
        cell_graph(3, [(0, 1)], None, [1, 1])
    with pytest.raises(ValueError, match="pairs.*integers"):
        cell_graph(3, [(0.5, 1)])
    with pytest.raises(ValueError, match="n_cells"):
        cell_graph(-1, [])


@pytest.mark.parametrize("k", [2, 3, 4, 7])
def test_metis_balances_the_lattice_and_beats_the_contiguous_cut(cube, k):
    parts = partition(cube, k)
    assert parts.dtype == np.int64 and parts.shape == (1000,)
    w = part_weights(cube, parts, k)
    assert (w > 0).all() and w.sum() == 1000 * DOFS
    assert imbalance(cube.vweights, parts, k) <= 1.05
    naive = contiguous_partition(cube.vweights, k)
    assert edge_cut(cube, parts) <= edge_cut(cube, naive)
    if k >= 4:  # slabs are optimal for a bisection and fair for 3; beyond, METIS is clearly better
        assert edge_cut(cube, parts) < 0.8 * edge_cut(cube, naive)


def test_partition_is_deterministic(cube):
    a, b = partition(cube, 7, seed=3), partition(cube, 7, seed=3)
    assert np.array_equal(a, b)
    assert np.array_equal(partition(cube, 64), partition(cube, 64))


def test_edge_cut_part_weights_and_halo_by_hand():
    # chain 0-1-2-3-4 with weights, parts [0 0 1 1 2], part 3 empty
    g = cell_graph(5, [(0, 1), (1, 2), (2, 3), (3, 4)], [1, 7, 1, 4], [1, 2, 3, 4, 5])
    parts = [0, 0, 1, 1, 2]
    assert edge_cut(g, parts) == 7 + 4
    assert part_weights(g, parts, 4).tolist() == [3, 7, 5, 0]
    h = halo_stats(g, parts, 4)
    assert h.halo_cells.tolist() == [1, 2, 1, 0]  # part 1 sees cells 1 and 4
    assert h.send_cells.tolist() == [1, 2, 1, 0]
    assert h.neighbours.tolist() == [1, 2, 1, 0]
    # star: centre 0 in part 0 sends its surface to two parts, but is one cell
    s = halo_stats(cell_graph(3, [(0, 1), (0, 2)]), [0, 1, 2], 3)
    assert s.send_cells.tolist() == [2, 1, 1] and s.halo_cells.tolist() == [2, 1, 1]
    with pytest.raises(ValueError, match=r"parts\[4\] = 2 is not in \[0, n_parts=2\)"):
        part_weights(g, parts, 2)
    with pytest.raises(ValueError, match="parts must have length 5"):
        edge_cut(g, [0, 1])


def test_partition_small_and_degenerate_graphs():
    assert partition(cell_graph(0, []), 4).shape == (0,)
    one = cell_graph(6, [(0, 1), (1, 2)])
    assert partition(one, 1).tolist() == [0] * 6
    few = cell_graph(3, [(0, 1), (1, 2)])
    p = partition(few, 5)  # fewer cells than parts: one cell each, parts 3 and 4 empty
    assert p.tolist() == [0, 1, 2]
    assert part_weights(few, p, 5).tolist() == [1, 1, 1, 0, 0]
    assert sorted(partition(cell_graph(4, [(0, 1)]), 4).tolist()) == [0, 1, 2, 3]
    # no edges: balanced by weight (the heavy cell alone)
    bare = cell_graph(6, [], None, [5, 1, 1, 1, 1, 1])
    assert part_weights(bare, partition(bare, 2), 2).tolist() == [5, 5]
    # two separate 5^3 blocks: METIS finds the components, nothing is cut
    pairs = lattice_pairs(5, 5, 5)
    two = cell_graph(250, np.concatenate([pairs, pairs + 125]))
    p = partition(two, 2)
    assert edge_cut(two, p) == 0 and part_weights(two, p, 2).tolist() == [125, 125]


def test_partition_bad_input(cube):
    for bad in (0, -2, 2.0, True):
        with pytest.raises(ValueError, match="n_parts"):
            partition(cube, bad)
    with pytest.raises(ValueError, match="imbalance_tol"):
        partition(cube, 2, imbalance_tol=1.0)
    with pytest.raises(ValueError, match="seed"):
        partition(cube, 2, seed=-1)
    with pytest.raises(ValueError, match="CellGraph"):
        partition([[1], [0]], 2)


def test_match_parts_undoes_a_permutation_of_labels(cube, monkeypatch):
    old = partition(cube, 7)
    perm = np.array([3, 6, 0, 5, 1, 2, 4])
    assert migration_plan(old, perm[old]).n_moves > 0.5 * 1000
    for limit in (migration.DENSE_MATCH_LIMIT, 0):  # Hungarian, then the greedy branch
        monkeypatch.setattr(migration, "DENSE_MATCH_LIMIT", limit)
        new = match_parts(old, perm[old], 7, cube.vweights)
        assert np.array_equal(new, old)
        assert migration_plan(old, new).n_moves == 0


def test_match_parts_is_optimal_not_greedy():
    # overlap old x new = [[3, 2], [2, 0]]: greedy keeps 3, the optimum keeps 2 + 2
    old = np.array([0, 0, 0, 0, 0, 1, 1])
    new = np.array([0, 0, 0, 1, 1, 0, 0])
    m = match_parts(old, new, 2)
    assert (m == old).sum() == 4 and m.tolist() == [1, 1, 1, 0, 0, 1, 1]
    # weights decide: one heavy cell of old part 1 outweighs two light ones of part 0
    assert match_parts([0, 0, 1], [0, 0, 0], 2).tolist() == [0, 0, 0]
    assert match_parts([0, 0, 1], [0, 0, 0], 2, [1, 1, 10]).tolist() == [1, 1, 1]
    # an old label beyond n_parts (fewer ranks now) cannot be kept; unmatched labels fill up
    assert match_parts([0, 5, 5], [1, 0, 0], 2).tolist() == [0, 1, 1]
    with pytest.raises(ValueError, match="new_parts must lie in"):
        match_parts([0, 1], [0, 2], 2)
    with pytest.raises(ValueError, match="old_parts must have length 2"):
        match_parts([0], [0, 1], 2)
    with pytest.raises(ValueError, match="weights"):
        match_parts([0, 1], [0, 1], 2, [1, -1])


def test_migration_plan_lists_moves_by_rank():
    plan = migration_plan([0, 0, 1, 1, 2, 2], [0, 1, 1, 2, 0, 2], [1, 2, 3, 4, 5, 6])
    assert plan.cell.tolist() == [1, 3, 4] and plan.src.tolist() == [0, 1, 2] and plan.dst.tolist() == [1, 2, 0]
    assert plan.n_moves == 3 and plan.moved_weight == 2 + 4 + 5
    assert {k: v.tolist() for k, v in plan.sends(0).items()} == {1: [1]}
    assert {k: v.tolist() for k, v in plan.receives(0).items()} == {2: [4]}
    assert plan.sends(3) == {} and plan.receives(3) == {}
    total_sent = sum(len(c) for r in range(3) for c in plan.sends(r).values())
    assert total_sent == sum(len(c) for r in range(3) for c in plan.receives(r).values()) == 3
    with pytest.raises(ValueError, match="new_parts must have length 6"):
        migration_plan([0] * 6, [0])


@pytest.mark.parametrize("method", ["auto", "diffuse", "scratch"])
def test_repartition_of_a_balanced_partition_moves_nothing(cube, method):
    old = partition(cube, 4)
    new, plan = repartition(cube, old, 4, method=method)
    assert plan.n_moves == 0 and plan.moved_weight == 0 and np.array_equal(new, old)
    # slabs of 260, 250, 250, 240 cells: within tolerance (1.04), so kept though improvable
    slabs = np.digitize(np.arange(1000), [260, 510, 760])
    new, plan = repartition(cube, slabs, 4, method=method)
    assert plan.n_moves == 0 and np.array_equal(new, slabs)
    assert repartition(cube, slabs, 4, method=method, imbalance_tol=1.02)[1].n_moves > 0
    # an unbalanced old partition does get a plan (the check is not vacuous)
    skew = np.digitize(np.arange(1000), [400, 600, 800])  # slabs of 400, 200, 200, 200 cells
    new, plan = repartition(cube, skew, 4, method=method)
    assert plan.n_moves > 0 and imbalance(cube.vweights, new, 4) <= 1.05
    assert np.array_equal(plan.cell, np.flatnonzero(new != skew))


def test_added_cells_move_only_a_small_fraction(cube):
    old = partition(cube, 7)
    g, owner = grown(5, old)  # 50 new cells, all on the ranks at x = 9
    assert imbalance(g.vweights, owner, 7) > 1.05
    new, plan = repartition(g, owner, 7, method="diffuse")
    assert imbalance(g.vweights, new, 7) <= 1.05
    assert 0 < plan.n_moves < 0.1 * g.n_cells
    assert edge_cut(g, new) < 1.25 * edge_cut(g, partition(g, 7))
    auto, plan_auto = repartition(g, owner, 7)  # the diffused cut is within 1.25x: auto keeps it
    assert np.array_equal(auto, new)
    # relabelling matters for a from-scratch partition: without it most cells would move
    scratch, plan_s = repartition(g, owner, 7, method="scratch")
    assert imbalance(g.vweights, scratch, 7) <= 1.05
    assert plan_s.n_moves < 0.5 * migration_plan(owner, partition(g, 7)).n_moves


def test_removed_cells_move_only_a_small_fraction(cube):
    old = partition(cube, 4)
    alive = np.ones(1000, bool)
    alive[np.flatnonzero(old == 2)[:50]] = False  # 50 cells of part 2 die
    ids = -np.ones(1000, int)
    ids[alive] = np.arange(alive.sum())
    pairs = lattice_pairs(10, 10, 10)
    pairs = ids[pairs[alive[pairs].all(axis=1)]]
    g = cell_graph(int(alive.sum()), pairs, None, np.full(alive.sum(), DOFS))
    before = old[alive]
    assert imbalance(g.vweights, before, 4) > 1.05
    new, plan = repartition(g, before, 4)
    assert imbalance(g.vweights, new, 4) <= 1.05
    assert 0 < plan.n_moves < 0.1 * g.n_cells
    assert set(plan.receives(2)) and not plan.sends(2)  # part 2 only receives


def test_empty_parts_in_old_and_new_partitions(cube):
    # old partition leaves part 3 empty: diffusion cannot reach it, METIS fills it
    old = np.minimum(partition(cube, 4), 2)
    assert part_weights(cube, old, 4)[3] == 0
    assert np.array_equal(diffuse(cube, old, 4), old)
    new, plan = repartition(cube, old, 4)
    assert (part_weights(cube, new, 4) > 0).all() and imbalance(cube.vweights, new, 4) <= 1.05
    assert plan.receives(3) and not plan.sends(3)
    # more ranks than cells: a three-cell graph on five ranks
    few = cell_graph(3, [(0, 1), (1, 2)])
    new, plan = repartition(few, [0, 0, 0], 5)
    assert sorted(new.tolist()) == [0, 1, 2] and plan.n_moves == 2
    # old labels out of range (fewer ranks after a restart) are always repartitioned
    new, plan = repartition(cube, partition(cube, 7), 4)
    assert new.max() < 4 and imbalance(cube.vweights, new, 4) <= 1.05
    assert set(plan.src.tolist()) >= {4, 5, 6}
    # zero cells
    new, plan = repartition(cell_graph(0, []), [], 3)
    assert new.size == 0 and plan.n_moves == 0


def test_repartition_bad_input(cube):
    with pytest.raises(ValueError, match="old_parts must have length 1000"):
        repartition(cube, [0, 1], 2)
    with pytest.raises(ValueError, match="method"):
        repartition(cube, np.zeros(1000, int), 2, method="magic")
    with pytest.raises(ValueError, match="old_parts must be >= 0"):
        repartition(cube, -np.ones(1000, int), 2)
    with pytest.raises(ValueError, match="n_parts"):
        repartition(cube, np.zeros(1000, int), 0)

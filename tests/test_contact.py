"""Node-to-surface contact: signed distance and inside test, gradient and exact tangent
(FD check), action-reaction, both directions, edge-midpoint slave points, the search."""
import numpy as np
import pytest

from hpccell import mesh as M
from hpccell.cells import CellStore
from hpccell.neighbours import node_triangle_candidates
from hpccell.physics.contact import (FACE, TIE, VERT0, SmoothContact, _face_distance_grad, closest_feature,
                                     edge_topology, face_distance_hessian, snap_feature)
from tests.test_terms import _check_term


def pressed_pair(overlap=0.4, level=2):
    R = 2.8
    a = M.ellipsoid_mesh((R, R, R), level, 1)
    b = M.ellipsoid_mesh((R, R * 0.9, R * 1.1), level, 1, centre=(2 * R - overlap, 0.2, -0.1))
    return CellStore.from_meshes([0, 1], [a, b], 40.3, 4.48)


def _node_candidates(st, a, b, reach):
    """Cell a's surface nodes as slave points against cell b's triangles within reach:
    (pts, wts, areas, cand_ptr, cand_tri in b's triangles)."""
    nodes = np.unique(st.tris[st.tri_ptr[a]:st.tri_ptr[a + 1]])
    tris = st.tris[st.tri_ptr[b]:st.tri_ptr[b + 1]]
    ni, ti = node_triangle_candidates(st.x, nodes, tris, reach)
    order = np.argsort(ni, kind="stable")
    ni, ti = ni[order], ti[order]
    ptr = np.zeros(len(nodes) + 1, dtype=np.int64)
    np.cumsum(np.bincount(ni, minlength=len(nodes)), out=ptr[1:])
    w = np.column_stack([np.ones(len(nodes)), np.zeros(len(nodes))])
    return np.column_stack([nodes, nodes]), w, st.reference_nodal_areas()[nodes], ptr, ti


def _edge_points(st, a):
    """Slave points of cell a as the cluster builds them: its surface nodes and edge midpoints."""
    tris = st.tris[st.tri_ptr[a]:st.tri_ptr[a + 1]]
    nodes = np.unique(tris)
    edges = np.unique(np.sort(tris[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    pts = np.vstack([np.column_stack([nodes, nodes]), edges])
    w = np.vstack([np.column_stack([np.ones(len(nodes)), np.zeros(len(nodes))]), np.full((len(edges), 2), 0.5)])
    return pts, w


def _edge_candidates(st, a, b, reach):
    """Cell a's nodes and edge midpoints (unit areas) against cell b's triangles within reach."""
    from scipy.spatial import cKDTree
    pts, w = _edge_points(st, a)
    px = w[:, :1] * st.x[pts[:, 0]] + w[:, 1:] * st.x[pts[:, 1]]
    tris = st.tris[st.tri_ptr[b]:st.tri_ptr[b + 1]]
    c = st.x[tris].mean(axis=1)
    circ = np.linalg.norm(st.x[tris] - c[:, None], axis=2).max()
    near = cKDTree(px).query_ball_point(c, reach + circ)
    ti = np.concatenate([np.full(len(n), k) for k, n in enumerate(near)]).astype(np.int64)
    ni = np.concatenate([np.asarray(n, np.int64) for n in near])
    order = np.lexsort((ti, ni))
    ni, ti = ni[order], ti[order]
    ptr = np.zeros(len(pts) + 1, dtype=np.int64)
    np.cumsum(np.bincount(ni, minlength=len(pts)), out=ptr[1:])
    return pts, w, np.ones(len(pts)), ptr, ti


def contact_of(st, *pairs, reach=0.6, kappa=300.0, points="nodes"):
    """The contact term of the directed cell pairs (a, b) (slave points of a against the
    surface of b; ``points`` "nodes": a's surface nodes, "edges": also its edge
    midpoints), every master surface once, as the cluster builds it."""
    pairs = pairs or ((0, 1),)
    make = _node_candidates if points == "nodes" else _edge_candidates
    masters = sorted({b for _, b in pairs})
    off, tris, edge_of, local, n_edges, n_verts = {}, [], [], [], 0, 0
    for b in masters:
        tb = st.tris[st.tri_ptr[b]:st.tri_ptr[b + 1]]
        ne, eo, verts, lo = edge_topology(tb)
        off[b] = sum(len(t) for t in tris)
        tris.append(tb)
        edge_of.append(eo + n_edges)
        local.append(lo + n_verts)
        n_edges += ne
        n_verts += len(verts)
    parts = [make(st, a, b, reach) + (b,) for a, b in pairs]
    cand_ptr = np.zeros(sum(len(p[0]) for p in parts) + 1, np.int64)
    np.cumsum(np.concatenate([np.diff(p[3]) for p in parts]), out=cand_ptr[1:])
    return SmoothContact(np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
                         np.concatenate([p[2] for p in parts]), cand_ptr,
                         np.concatenate([p[4] + off[p[5]] for p in parts]), np.concatenate(tris),
                         (n_edges, np.concatenate(edge_of), np.arange(n_verts), np.concatenate(local)), kappa)


def test_closest_feature_regions():
    a, b, c = np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0.0, 1, 0])
    f, p = closest_feature(np.array([0.2, 0.2, 0.5]), a, b, c)
    assert f == 0 and np.allclose(p, [0.2, 0.2, 0])
    f, p = closest_feature(np.array([-1.0, -1, 0.3]), a, b, c)
    assert f == 4 and np.allclose(p, a)
    f, p = closest_feature(np.array([0.5, -1, 0.0]), a, b, c)
    assert f == 1 and np.allclose(p, [0.5, 0, 0])
    f, p = closest_feature(np.array([1.0, 1, 0.0]), a, b, c)
    assert f == 2 and np.allclose(p, [0.5, 0.5, 0])


def test_snap_feature_gives_edges_and_vertices_one_answer_whatever_the_round_off():
    a, b, c = np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0.0, 1, 0])
    for eps in (-1e-13, 0.0, 1e-13):
        # right above edge ab (inside the face, or just outside it, by round-off)
        x = np.array([0.4, eps, -0.3])
        f, p = snap_feature(x, a, b, c, *closest_feature(x, a, b, c), TIE)
        assert f == 1 and np.allclose(p, [0.4, 0, 0], atol=1e-12)
        # right above vertex b, and on edge bc near its end
        x = np.array([1.0 + eps, eps, 0.2])
        f, p = snap_feature(x, a, b, c, *closest_feature(x, a, b, c), TIE)
        assert f == 5 and np.array_equal(p, b)
    x = np.array([0.4, 1e-6, -0.3])  # beyond the tie band: the face
    assert snap_feature(x, a, b, c, *closest_feature(x, a, b, c), TIE)[0] == 0


def test_a_point_equidistant_from_two_faces_takes_the_first_whatever_the_round_off():
    """A penetrating slave point below a ridge, the same depth under both faces (as in
    mirrored, aligned cells): the first triangle in the cell's order, for any round-off."""
    tris = np.array([[0, 1, 2], [0, 3, 1]])  # ridge 0-1 along x, faces sloping down to ±y
    found = set()
    for eps in (-1e-13, 0.0, 1e-13):
        x = np.array([[0.0, 0, 0], [2.0, 0, 0], [1.0, 1.0, -0.5], [1.0, -1.0, -0.5], [1.0, eps, -0.2]])
        t = SmoothContact([[4, 4]], [[1.0, 0.0]], [1.0], np.array([0, 2]), np.array([0, 1]), tris,
                          edge_topology(tris), 10.0)
        an, at, af = t.active(x)[:3]
        assert len(an) == 1  # inside: penetrating
        found.add((int(at[0]), int(af[0])))
    assert found == {(0, 0)}


def test_face_distance_hessian_is_the_complex_step_one():
    rng = np.random.default_rng(0)
    g = np.empty((4, 3), complex)
    for _ in range(50):
        p = rng.standard_normal((4, 3))
        H = np.empty((12, 12))
        face_distance_hessian(p, H, np.empty((14, 3, 3)))
        Hc = np.empty((12, 12))
        for col in range(12):
            pc = p.astype(complex)
            pc[col // 3, col % 3] += 1e-30j
            _face_distance_grad(pc, g)
            Hc[:, col] = g.ravel().imag / 1e-30
        assert np.abs(H - Hc).max() <= 1e-12 * np.abs(Hc).max()
        assert np.allclose(H, H.T, atol=1e-12 * np.abs(H).max())


def test_penetration_found_and_signed():
    st = pressed_pair()
    t = contact_of(st, (0, 1))
    pen = t.penetration(st.x)
    assert (pen > 0).sum() >= 3 and pen.max() < 0.4 + 1e-9
    far = pressed_pair(overlap=-0.5)  # a 0.5 µm gap: no contact
    assert not contact_of(far, (0, 1)).penetration(far.x).any()


@pytest.mark.parametrize("direction", [(0, 1), (1, 0)])
def test_contact_gradient_and_tangent(direction):
    st = pressed_pair()
    t = contact_of(st, direction)
    x = st.x + 0.01 * np.random.default_rng(5).standard_normal(st.x.shape)
    assert (t.penetration(x) > 0).sum() >= 3
    _check_term(t, x, h=1e-8)


def test_contact_action_reaction():
    st = pressed_pair()
    x = st.x
    r = np.zeros_like(x)
    for d in ((0, 1), (1, 0)):
        contact_of(st, d).add_residual(x, r)
    fa = -r[st.node_ptr[0]:st.node_ptr[1]].sum(axis=0)
    fb = -r[st.node_ptr[1]:st.node_ptr[2]].sum(axis=0)
    assert np.abs(fa).max() > 0
    assert np.allclose(fa, -fb, atol=1e-12 * np.abs(fa).max())
    assert fa[0] < 0 and fb[0] > 0  # pushed apart along x


def test_edge_point_contact_gradient_and_tangent():
    """Edge-midpoint slave points: the force splits onto the edge's two nodes; gradient
    and tangent by finite differences."""
    st = pressed_pair(overlap=0.8, level=1)
    t = contact_of(st, (1, 0), points="edges")
    x = st.x + 0.01 * np.random.default_rng(7).standard_normal(st.x.shape)
    pen = t.penetration(x)
    assert (pen[t.pts[:, 0] != t.pts[:, 1]] > 0).sum() >= 3  # edge points in contact
    _check_term(t, x, h=1e-7)


def _rotation(u, v):
    """The rotation taking unit vector u to unit vector v (Rodrigues)."""
    k = np.cross(u, v)
    s, c = np.linalg.norm(k), u @ v
    if s < 1e-12:
        return np.eye(3) if c > 0 else -np.eye(3)
    k /= s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


def test_an_edge_through_a_face_is_felt_only_with_edge_points():
    """Two icosahedral cells, an edge of one pushed 0.1 L through the middle of a face of
    the other, parallel to one of its sides: no node of either is inside the other (the
    nodes alone as slave points feel nothing), the edge midpoints do: why the cluster's
    slave points include them."""
    R = 3.0
    b = M.ellipsoid_mesh((R, R, R), 0, 1)
    a = M.ellipsoid_mesh((R, R, R), 0, 1)
    tb = b.tris[0]
    pb = b.nodes[tb]
    cf = pb.mean(axis=0)
    n = np.cross(pb[1] - pb[0], pb[2] - pb[0])
    n /= np.linalg.norm(n)
    n *= np.sign(n @ cf)  # outward
    side = (pb[1] - pb[0]) / np.linalg.norm(pb[1] - pb[0])
    ea = np.unique(np.sort(a.tris[:, :2], axis=1), axis=0)[0]
    m = a.nodes[ea].mean(axis=0)
    L = np.linalg.norm(a.nodes[ea[1]] - a.nodes[ea[0]])
    Q1 = _rotation(m / np.linalg.norm(m), -n)
    d = Q1 @ (a.nodes[ea[1]] - a.nodes[ea[0]])
    d /= np.linalg.norm(d)
    Q2 = _rotation(d, side)  # about n: d and side are both normal to n
    Q = Q2 @ Q1
    xa = a.nodes @ Q.T
    xa += (cf - 0.1 * L * n) - Q @ m
    a = M.Mesh(xa, a.tets, a.tris, a.node_sets)
    st = CellStore.from_meshes([0, 1], [a, b], 40.3, 4.48)
    nodes_only = contact_of(st, (0, 1), (1, 0), reach=1.0).energy(st.x)
    assert nodes_only == 0.0
    t = contact_of(st, (0, 1), reach=1.0, points="edges")
    pen = t.penetration(st.x)
    assert t.energy(st.x) > 0.0 and pen.max() == pytest.approx(0.1 * L, rel=1e-6)


def test_cluster_slave_points_cover_the_surface():
    """The cluster's slave points (surface nodes and edge midpoints) carry each cell's
    whole surface area, edge midpoints sit on their edges, and the two-cell run works."""
    from mpi4py import MPI
    from hpccell.scene import load_scene
    from hpccell.twocells import TwoCellRun
    run = TwoCellRun(load_scene("two_cells", ["loading.steps=4", "output.every=0"]), MPI.COMM_SELF)
    try:
        recs = run.run(writers=False)
        assert len(recs) == 4 and recs[0].contact > 0
        from hpccell.interactions import slave_points
        sp = slave_points(run.ext)
        st = run.store
        for c in range(st.n_cells):
            sel = sp["cell"] == c
            tris = st.tris[st.tri_ptr[c]:st.tri_ptr[c + 1]]
            assert sp["area"][sel].sum() == pytest.approx(M.triangle_areas(st.X, tris).sum(), rel=1e-12)
        edge = sp["i0"] != sp["i1"]
        assert edge.any() and np.all(sp["w0"][edge] == 0.5) and np.all(sp["w1"][edge] == 0.5)
    finally:
        run.destroy()


# -- the C¹ energy where the closest feature changes --------------------------------------

def dented_pair():
    """The pressed level-1 pair with a pit in cell 1's surface (its node nearest to cell 2
    pushed 0.6 µm in): cell 2's nearest node is put 0.05 µm under the pit's vertex, its
    next 0.02 µm under a reflex edge of the pit, so that their closest features are a
    vertex and an edge (inside a convex surface every closest point is on a face)."""
    from hpccell.physics.contact import EDGE01, EDGE20
    st = pressed_pair(overlap=0.8, level=1)
    x = st.x
    c0, c1 = (x[st.node_ptr[i]:st.node_ptr[i + 1]].mean(axis=0) for i in (0, 1))
    tris0 = st.tris[st.tri_ptr[0]:st.tri_ptr[1]]
    surf0 = np.unique(tris0)
    k = surf0[np.argmin(np.linalg.norm(x[surf0] - c1, axis=1))]
    u = (c0 - x[k]) / np.linalg.norm(c0 - x[k])
    x[k] += 0.6 * u
    surf1 = np.unique(st.tris[st.tri_ptr[1]:st.tri_ptr[2]])
    s1, s2 = surf1[np.argsort(np.linalg.norm(x[surf1] - x[k], axis=1))[:2]]
    x[s1] = x[k] + 0.05 * u
    for j in np.unique(tris0[(tris0 == k).any(axis=1)]):
        if j == k:
            continue
        x[s2] = 0.5 * (x[k] + x[j]) + 0.02 * u
        act = contact_of(st, (1, 0)).active(x)
        f = act[2][np.isin(act[0], np.flatnonzero(np.unique(st.tris[st.tri_ptr[1]:st.tri_ptr[2]]) == s2))]
        if len(f) and EDGE01 <= f[0] <= EDGE20:
            return st
    raise AssertionError("no reflex edge found")  # pragma: no cover


@pytest.mark.parametrize("points", ["nodes", "edges"])
def test_smooth_contact_gradient_and_exact_tangent(points):
    """κ/2 Σ A d² to the closest point, both directions in one term: gradient and exact
    tangent by finite differences, at a state whose active set has face, edge and vertex
    features."""
    from hpccell.physics.contact import EDGE01, EDGE20, FACE, VERT0
    st = dented_pair()
    t = contact_of(st, (0, 1), (1, 0), points=points)
    x = st.x + 1e-4 * np.random.default_rng(11).standard_normal(st.x.shape)
    af = t.active(x)[2]
    assert (af == FACE).sum() >= 3 and ((af >= EDGE01) & (af <= EDGE20)).any() and (af >= VERT0).any()
    _check_term(t, x, h=1e-7)


def test_smooth_contact_is_c1_where_the_closest_feature_changes():
    """Cell 2's node under the pit's vertex walked sideways out of its vertex region over
    edge and face regions: the closest feature changes, and the force on the node stays
    Lipschitz with the constant κ A of ½ κ A d² (∇²(½d²) has norm ≤ 1 in the node's
    position): no step of the path changes it by more than κ A times the step, as a
    feature change would if the energy had a kink there; the positive semi-definite
    part is semi-definite."""
    from tests.test_terms import _tangent_matrix
    st = dented_pair()
    t = contact_of(st, (1, 0))
    x = st.x.copy()
    an, at, af, nr, tp = t.active(x)
    s = an[np.argmax(af >= VERT0)]
    node = t.pts[s, 0]
    side = np.cross(nr[np.argmax(af >= VERT0)], [0.3, 0.5, 0.8])
    side /= np.linalg.norm(side)
    feats, forces = [], []
    path = np.linspace(0.0, 0.6, 301)
    for a in path:
        y = x.copy()
        y[node] += a * side
        r = np.zeros_like(y)
        t.add_residual(y, r)
        forces.append(r[node].copy())
        act = t.active(y)
        k = np.flatnonzero(act[0] == s)
        feats.append(int(act[2][k[0]]) if len(k) else -1)
    assert len(set(feats) - {-1}) >= 2, feats  # the closest feature changed along the path
    jumps = np.linalg.norm(np.diff(np.array(forces), axis=0), axis=1)
    bound = t.kappa * t.areas[s] * (path[1] - path[0])
    assert jumps.min() > 0 and jumps.max() <= bound * (1 + 1e-9)
    K = _tangent_matrix(t, x, psd=True).toarray()
    assert abs(K - K.T).max() <= 1e-12 * abs(K).max()
    assert np.linalg.eigvalsh(K).min() >= -1e-9 * abs(K).max()


def _closest_by_brute_force(t, x):
    """find_active's answer the plain way: every candidate's closest feature (snapped),
    the first candidate within TIE of the nearest, the sign by its pseudo-normal."""
    from hpccell.physics.contact import EDGE01
    fn, en, vn = _pseudo_normals_of(t, x)
    out = []
    for k in range(len(t.pts)):
        xa = t.wts[k, 0] * x[t.pts[k, 0]] + t.wts[k, 1] * x[t.pts[k, 1]]
        found = []
        for q in range(t.cand_ptr[k], t.cand_ptr[k + 1]):
            tri = t.cand_tri[q]
            a, b, c = (x[i] for i in t.tris[tri])
            f, p = snap_feature(xa, a, b, c, *closest_feature(xa, a, b, c), TIE)
            scale = max(np.linalg.norm(b - a), np.linalg.norm(c - b), np.linalg.norm(a - c))
            found.append((np.linalg.norm(xa - p), scale, tri, f, p))
        if not found:
            continue
        best = min(d for d, *_ in found)
        d, _, tri, f, p = next(e for e in found if e[0] <= best + TIE * e[1])
        nrm = fn[tri] if f == FACE else vn[t.local[tri, f - VERT0]] if f >= VERT0 else en[t.edge_of[tri, f - EDGE01]]
        if (xa - p) @ nrm < 0.0:
            out.append((k, tri, f))
    return out


@pytest.mark.parametrize("points", ["nodes", "edges"])
def test_smooth_search_finds_what_a_brute_force_search_finds(points):
    """The compiled search (scalar screening, the nearest bounding sphere first, pruning,
    then the winner's exact feature) against the plain one, with many candidates per
    point (a 3 µm reach) on the dented pair, jittered: the same penetrating points, the
    same triangles and features."""
    st = dented_pair()
    for seed in range(3):
        # a fresh term each time: its next search would leave out the points that cannot
        # have touched since this one (test_bounded_search_...), and a 3 µm reach makes
        # points 3 µm from their candidates, farther than the lists' guarantee
        t = contact_of(st, (0, 1), (1, 0), reach=3.0, points=points)
        assert np.diff(t.cand_ptr).max() >= 20
        x = st.x + 0.05 * np.random.default_rng(seed).standard_normal(st.x.shape)
        an, at, af = t.active(x)[:3]
        assert len(an) >= 5
        assert list(zip(an.tolist(), at.tolist(), af.tolist())) == _closest_by_brute_force(t, x)


@pytest.mark.parametrize("points", ["nodes", "edges"])
def test_bounded_search_skips_points_that_cannot_touch_and_answers_as_the_full_one(points):
    """SmoothContact's search along a path of positions (each search leaves out the points
    whose distance bound, less twice their nodes' and candidates' motion, stays outside):
    at every position the full search's answer, points left out at small motions, every
    point searched again after a large one."""
    from hpccell.physics.contact import find_active
    st = pressed_pair(overlap=0.6, level=1)
    t = contact_of(st, (0, 1), (1, 0), reach=1.0, points=points)
    rng = np.random.default_rng(7)
    x = st.x.copy()
    c0, c1 = (st.x[st.node_ptr[i]:st.node_ptr[i + 1]].mean(axis=0) for i in (0, 1))
    towards = (c1 - c0) / np.linalg.norm(c1 - c0)
    skipped = 0
    for step in range(40):
        # small jitter, the cells pressed together and pulled apart, now and then a jump
        scale = 0.2 if step % 13 == 12 else 0.003
        x = x + scale * rng.standard_normal(x.shape)
        x[st.node_ptr[0]:st.node_ptr[1]] += 0.01 * np.sin(step / 3.0) * towards
        before = t._lower.copy() if t._found[0] is not None else None
        found = t.active(x)
        fn, en, vn = _pseudo_normals_of(t, x)
        full = find_active(x, t.pts, t.wts, t.cand_ptr, t.cand_tri, t.tris, t.local, fn, en, vn, t.edge_of)
        assert len(full[0]) >= 3
        for a, b in zip(found, full):
            assert np.array_equal(a, b), step
        if before is not None:
            # a point left out keeps a bound strictly below its old one, above the slack
            left = (t._lower > 0) & (t._lower < before)
            skipped += int(left.sum())
    assert skipped > 0.3 * 40 * len(t.pts) / 2  # most points were left out of most searches


def _pseudo_normals_of(t, x):
    from hpccell.physics.contact import _pseudo_normals
    return _pseudo_normals(x, t.tris, t.edge_of, t.local, t.n_edges, t.n_verts)


def test_edge_numbering_by_integer_keys_is_numpys_unique_rows():
    """edge_topology and the slave points' edges number the distinct edges by one integer
    key each (unique_pairs): the numbering of np.unique(..., axis=0)."""
    from hpccell.physics.contact import edge_topology, unique_pairs
    tris = M.ellipsoid_mesh((2.8, 2.6, 3.0), 1, 1).tris + 57
    n_edges, edge_of, verts, local = edge_topology(tris)
    key = np.sort(np.stack([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]], axis=1), axis=2).reshape(-1, 2)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    assert n_edges == len(uniq) and np.array_equal(edge_of, inv.reshape(-1, 3))
    assert np.array_equal(unique_pairs(key), uniq)

import numpy as np
import pytest

from hpccell import mesh as M


@pytest.mark.parametrize("level,count", [(0, 12), (1, 42), (2, 162), (3, 642), (4, 2562)])
def test_icosphere_counts_and_poles(level, count):
    ico = M.icosphere(level)
    assert len(ico.verts) == count == M.surface_node_count(level)
    assert np.allclose(np.linalg.norm(ico.verts, axis=1), 1.0)
    assert np.isclose(ico.verts[:, 2].max(), 1.0) and np.isclose(ico.verts[:, 2].min(), -1.0)
    # closed, outward: Euler characteristic 2 and positive enclosed volume
    edges = {tuple(sorted(e)) for t in ico.tris for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
    assert len(ico.verts) - len(edges) + len(ico.tris) == 2
    assert M.surface_volume(ico.verts, ico.tris) > 0


def test_coarse_mesh_is_the_chapters():
    m = M.ellipsoid_mesh((8.44, 8.44, 8.44), 1, 1)
    assert (m.n_nodes, len(m.tets)) == (43, 80)
    assert len(m.node_sets["centre"]) == 1 and len(m.surface_nodes) == 42


def _faces(tets):
    f = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 1]]])
    return np.sort(f, axis=1)


@pytest.mark.parametrize("s,r,c", [(1, 1, 1.0), (2, 2, 1.0), (2, 3, 1.0), (3, 4, 1.0), (3, 5, 2.0), (4, 3, 1.0)])
def test_mesh_is_conforming_and_positive(s, r, c):
    m = M.ellipsoid_mesh((5.0, 6.0, 7.0), s, r, pole_refinement=c)
    vol = M.tet_volumes(m.nodes, m.tets)
    assert (vol > 0).all()
    assert (m.n_nodes, len(m.tets)) == M.estimate_counts(s, r, c)
    # every interior face shared by exactly two tets; boundary faces are the surface triangles
    faces, counts = np.unique(_faces(m.tets), axis=0, return_counts=True)
    assert set(counts.tolist()) <= {1, 2}
    boundary = faces[counts == 1]
    assert len(boundary) == len(m.tris)
    assert {tuple(f) for f in boundary} == {tuple(f) for f in np.sort(m.tris, axis=1)}
    # the tets fill exactly the volume the surface encloses
    assert np.isclose(vol.sum(), M.surface_volume(m.nodes, m.tris), rtol=1e-12)
    assert np.isclose(M.nodal_areas(m.nodes, m.tris, m.n_nodes).sum(), M.triangle_areas(m.nodes, m.tris).sum())
    assert np.isclose(M.nodal_volumes(m.nodes, m.tets, m.n_nodes).sum(), vol.sum())


def test_surface_volume_converges_to_ellipsoid():
    a = (5.0, 6.0, 7.0)
    exact = 4.0 / 3.0 * np.pi * np.prod(a)
    errs = [abs(M.mesh_volume(*(lambda m: (m.nodes, m.tets))(M.ellipsoid_mesh(a, s, 1))) - exact) / exact
            for s in (1, 2, 3, 4)]
    assert all(e2 < e1 / 3.0 for e1, e2 in zip(errs, errs[1:]))  # second order: ~4x per level


def test_quality_report():
    m = M.ellipsoid_mesh((8.44,) * 3, 3, 4)
    q = M.quality(m.nodes, m.tets)
    assert q.n_nodes == m.n_nodes and q.n_tets == len(m.tets)
    assert 20.0 < q.min_dihedral_deg < 70.53 < q.max_dihedral_deg < 150.0
    assert 0.0 < q.volume_ratio <= 1.0
    assert "dihedral" in str(q)
    # a regular tet has all dihedral angles arccos(1/3)
    reg = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
    qr = M.quality(reg, np.array([[0, 1, 2, 3]]))
    assert np.isclose(qr.min_dihedral_deg, np.degrees(np.arccos(1 / 3))) and np.isclose(qr.volume_ratio, 1.0)


def test_shell_levels_coarsen_inward_one_level_at_a_time():
    for s in range(0, 6):
        for r in range(1, 12):
            lv = M.shell_levels(s, r)
            assert lv[-1] == s and len(lv) == r
            assert all(0 <= b - a <= 1 for a, b in zip(lv, lv[1:]))
            radii = M.shell_radii(s, r)
            assert np.isclose(radii[-1], 1.0) and (np.diff(radii) > 0).all() and radii[0] > 0


def test_node_sets_and_rotation():
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    m = M.ellipsoid_mesh((3.0, 4.0, 5.0), 2, 2, centre=(1.0, 2.0, 3.0), rotation=rot)
    assert np.allclose(m.nodes[m.node_sets["centre"][0]], (1.0, 2.0, 3.0))
    assert np.allclose(m.nodes[m.node_sets["top"][0]], (1.0, 2.0, 8.0))
    assert np.allclose(m.nodes[m.node_sets["bottom"][0]], (1.0, 2.0, -2.0))
    assert np.isclose(m.nodes[m.surface_nodes, 0].max() - 1.0, 4.0)  # the 4 µm axis now along x


def test_bad_arguments():
    with pytest.raises(ValueError):
        M.icosphere(-1)
    with pytest.raises(ValueError):
        M.shell_levels(2, 0)
    with pytest.raises(ValueError):
        M.ellipsoid_mesh((1, 1, 1), 1, 1, pole_refinement=0.5)

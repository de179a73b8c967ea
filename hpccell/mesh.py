"""Ellipsoid tetrahedral meshes built from icospheres (no MPI, no PETSc).

A cell mesh is set by a *surface level* ``s`` (icosphere subdivision: 12, 42, 162, 642,
2562, ... surface nodes) and a number of radial *layers* ``r``:

* ``r = 1``: every surface triangle plus the centre node is one tet (the chapter's coarse
  mesh for ``s = 1``: 43 nodes, 80 tets).
* ``r > 1``: concentric shells (uniform radii k/r, or graded so the outermost layer is as
  thick as the surface edge when r allows). The outer shell has level ``s``; inner shells
  coarsen (one icosphere level at a time, through a conforming transition layer) so that
  tangential and radial spacing stay alike, which keeps the tets shapely.

Shape convention: ``nodes`` (n, 3) float64, ``tets`` (m, 4) int64 positively oriented,
``tris`` (k, 3) int64 surface triangles oriented outward. All lengths in µm.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

#: tangential/radial spacing ratio above which an inner shell is coarsened
_ASPECT_TARGET = 1.2
#: icosahedron edge length over circumradius
_ICO_EDGE = 1.0514622242382672


@dataclass(frozen=True)
class Icosphere:
    verts: np.ndarray  # (n, 3) on the unit sphere; the first n_{l-1} are the level l-1 verts
    tris: np.ndarray  # (k, 3) outward
    #: for each triangle of level l-1, the level-l midpoints (m_ab, m_bc, m_ca); None at l=0
    mids: np.ndarray | None


def surface_node_count(level: int) -> int:
    return 10 * 4**level + 2


@lru_cache(maxsize=None)
def icosphere(level: int) -> Icosphere:
    """Unit icosphere of the given subdivision level, with vertices at both poles (±z)."""
    if level < 0:
        raise ValueError(f"icosphere level must be >= 0, got {level}")
    if level == 0:
        z = 1.0 / math.sqrt(5.0)
        rho = 2.0 / math.sqrt(5.0)
        v = [(0.0, 0.0, 1.0)]
        v += [(rho * math.cos(2 * math.pi * k / 5), rho * math.sin(2 * math.pi * k / 5), z) for k in range(5)]
        v += [(rho * math.cos(2 * math.pi * (k + 0.5) / 5), rho * math.sin(2 * math.pi * (k + 0.5) / 5), -z)
              for k in range(5)]
        v += [(0.0, 0.0, -1.0)]
        t = []
        for k in range(5):
            a, b = 1 + k, 1 + (k + 1) % 5
            c, d = 6 + k, 6 + (k + 1) % 5
            t.append((0, a, b))
            t.append((a, c, b))
            t.append((b, c, d))
            t.append((11, d, c))
        verts = np.array(v)
        tris = np.array(t, dtype=np.int64)
        return Icosphere(verts, _orient_outward(verts, tris), None)
    parent = icosphere(level - 1)
    verts = [row for row in parent.verts]
    cache: dict[tuple[int, int], int] = {}

    def mid(a: int, b: int) -> int:
        key = (a, b) if a < b else (b, a)
        idx = cache.get(key)
        if idx is None:
            m = verts[a] + verts[b]
            verts.append(m / np.linalg.norm(m))
            idx = cache[key] = len(verts) - 1
        return idx

    tris = []
    mids = []
    for a, b, c in parent.tris:
        ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
        mids.append((ab, bc, ca))
        tris += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
    return Icosphere(np.array(verts), np.array(tris, dtype=np.int64), np.array(mids, dtype=np.int64))


def _orient_outward(verts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    p = verts[tris]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    flip = np.einsum("ij,ij->i", n, p.sum(axis=1)) < 0
    tris = tris.copy()
    tris[flip] = tris[flip][:, [0, 2, 1]]
    return tris


def shell_radii(surface_level: int, layers: int, pole_refinement: float = 1.0) -> np.ndarray:
    """Radii (unit sphere) of shells k = 1..layers, innermost first.

    Uniform (k / layers) when that already makes the outer layer no thicker than the
    surface edge; otherwise graded geometrically so that the outermost layer is as thick
    as the surface edge and the layers thicken inward (contact stresses live near the
    surface, so that is where radial resolution pays).
    """
    if layers < 1:
        raise ValueError(f"mesh.layers must be >= 1, got {layers}")
    h = _ICO_EDGE / 2**surface_level / pole_refinement
    if layers == 1 or layers * h >= 1.0:
        return np.arange(1, layers + 1) / layers
    from scipy.optimize import brentq
    q = brentq(lambda q: h * (q**layers - 1.0) / (q - 1.0) - 1.0, 1.0 + 1e-12, 1.0 + 1.0 / h, xtol=1e-14)
    thick = h * q ** np.arange(layers)  # outermost first
    radii = 1.0 - np.concatenate([[0.0], np.cumsum(thick)[:-1]])
    return np.sort(radii)


def shell_levels(surface_level: int, layers: int, pole_refinement: float = 1.0) -> list[int]:
    """Icosphere level of each shell k = 1..layers (index 0 = innermost).

    The outer shell has the surface level; going inward a shell drops one level when its
    tangential spacing would otherwise be finer than _ASPECT_TARGET⁻¹ times the radial
    spacing below it.
    """
    radii = shell_radii(surface_level, layers, pole_refinement)
    levels = [surface_level]
    for k in range(layers - 2, -1, -1):
        below = radii[k] - (radii[k - 1] if k > 0 else 0.0)
        want = math.ceil(math.log2(max(radii[k] * _ICO_EDGE / (_ASPECT_TARGET * below), 1e-12)))
        levels.append(max(0, min(levels[-1], max(want, levels[-1] - 1))))
    return levels[::-1]


def estimate_counts(surface_level: int, layers: int, pole_refinement: float = 1.0) -> tuple[int, int]:
    """(nodes, tets) of a mesh, without building it."""
    levels = shell_levels(surface_level, layers, pole_refinement)
    nodes = 1 + sum(surface_node_count(l) for l in levels)
    tets = 20 * 4 ** levels[0]
    for inner, outer in zip(levels[:-1], levels[1:]):
        tets += 3 * 20 * 4**outer if inner == outer else 7 * 20 * 4**inner
    return nodes, tets


@dataclass(frozen=True)
class Mesh:
    nodes: np.ndarray
    tets: np.ndarray
    tris: np.ndarray
    node_sets: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def surface_nodes(self) -> np.ndarray:
        return self.node_sets["surface"]


def ellipsoid_mesh(semi_axes, surface_level: int, layers: int = 1, centre=(0.0, 0.0, 0.0),
                   rotation: np.ndarray | None = None, pole_refinement: float = 1.0) -> Mesh:
    """Tet mesh of an ellipsoid with the given semi-axes (µm), rotated then translated.

    ``pole_refinement`` c >= 1 moves nodes toward the ±z poles (polar angle θ → θ − β
    sin 2θ / 2, β = 1 − 1/c): spacing at the poles shrinks by c, at the equator it grows
    by 2 − 1/c; the outer layer thickness follows the pole spacing. Meant for contact at
    the poles (the compression test); 1 = uniform.

    Node sets: ``centre`` (the single centre node), ``surface`` (outer shell),
    ``top``/``bottom`` (surface nodes at the extreme ±z of the reference shape).
    """
    if pole_refinement < 1.0:
        raise ValueError(f"pole_refinement must be >= 1, got {pole_refinement}")
    levels = shell_levels(surface_level, layers, pole_refinement)
    radii = shell_radii(surface_level, layers, pole_refinement)
    nodes = [np.zeros((1, 3))]
    offsets = []
    n = 1
    for k, lev in enumerate(levels):
        ico = icosphere(lev)
        nodes.append(ico.verts * radii[k])
        offsets.append(n)
        n += len(ico.verts)
    nodes = np.concatenate(nodes)

    tets = []
    inner = icosphere(levels[0])
    tets.append(np.column_stack([np.zeros(len(inner.tris), dtype=np.int64), inner.tris + offsets[0]]))
    for k in range(1, len(levels)):
        li, lo = levels[k - 1], levels[k]
        oi, oo = offsets[k - 1], offsets[k]
        if li == lo:
            tets.append(_prism_tets(icosphere(lo).tris, oi, oo))
        else:
            tets.append(_transition_tets(icosphere(li).tris, icosphere(lo).mids, oi, oo, nodes))
    tets = np.concatenate(tets)
    surf = icosphere(levels[-1])
    tris = surf.tris + offsets[-1]
    surface = np.arange(offsets[-1], n, dtype=np.int64)

    if pole_refinement > 1.0:
        nodes = _refine_poles(nodes, 1.0 - 1.0 / pole_refinement)
    a = np.asarray(semi_axes, dtype=float)
    x = nodes * a
    if rotation is not None:
        x = x @ np.asarray(rotation, dtype=float).T
    x = x + np.asarray(centre, dtype=float)
    tets = _orient_positive(x, tets)
    zs = nodes[surface, 2]
    node_sets = {
        "centre": np.array([0], dtype=np.int64),
        "surface": surface,
        "top": surface[zs >= zs.max() - 1e-12],
        "bottom": surface[zs <= zs.min() + 1e-12],
    }
    return Mesh(x, tets, tris, node_sets)


def mirrored(m: Mesh, axis: int = 2, at: float = 0.0) -> Mesh:
    """The mirror image of a mesh through the plane x[axis] = at (orientations kept
    positive, node sets swapped where the mirror swaps them: top <-> bottom for z)."""
    x = m.nodes.copy()
    x[:, axis] = 2.0 * at - x[:, axis]
    sets = dict(m.node_sets)
    if axis == 2:
        sets["top"], sets["bottom"] = m.node_sets["bottom"], m.node_sets["top"]
    return Mesh(x, m.tets[:, [0, 2, 1, 3]].copy(), m.tris[:, [0, 2, 1]].copy(), sets)


def _refine_poles(p: np.ndarray, beta: float) -> np.ndarray:
    r = np.linalg.norm(p, axis=1)
    out = p.copy()
    ok = r > 0
    theta = np.arccos(np.clip(p[ok, 2] / r[ok], -1.0, 1.0))
    phi = np.arctan2(p[ok, 1], p[ok, 0])
    t2 = theta - 0.5 * beta * np.sin(2.0 * theta)
    out[ok] = r[ok, None] * np.column_stack([np.sin(t2) * np.cos(phi), np.sin(t2) * np.sin(phi), np.cos(t2)])
    return out


def _prism_tets(tris: np.ndarray, off_in: int, off_out: int) -> np.ndarray:
    """Split each prism (inner tri, outer tri) into 3 tets, consistently across faces.

    With the triangle's vertices sorted (a < b < c), each quad face is cut along the
    diagonal from the smaller vertex's inner node to the larger one's outer node, a rule
    that depends on the edge alone, so neighbouring prisms agree.
    """
    s = np.sort(tris, axis=1)
    a, b, c = s[:, 0], s[:, 1], s[:, 2]
    ai, bi, ci = a + off_in, b + off_in, c + off_in
    ao, bo, co = a + off_out, b + off_out, c + off_out
    return np.concatenate([
        np.column_stack([ai, bi, ci, co]),
        np.column_stack([ai, bi, bo, co]),
        np.column_stack([ai, ao, bo, co]),
    ])


def _transition_tets(coarse_tris, mids, off_in, off_out, nodes) -> np.ndarray:
    """Fill the layer between a level-l shell (inside) and a level-(l+1) shell (outside).

    Per coarse triangle (a, b, c): three corner tets under the fine corner triangles and
    an octahedron (a, b, c, m_ab, m_bc, m_ca) cut into four along its shortest diagonal.
    Lateral faces are cut symmetrically (a, a', m), (a, m, b), (b, m, b'), so neighbours
    agree.
    """
    out = []
    for (a, b, c), (mab, mbc, mca) in zip(coarse_tris, mids):
        A, B, C = a + off_in, b + off_in, c + off_in
        Ao, Bo, Co = a + off_out, b + off_out, c + off_out
        Mab, Mbc, Mca = mab + off_out, mbc + off_out, mca + off_out
        out += [(A, Ao, Mab, Mca), (B, Bo, Mbc, Mab), (C, Co, Mca, Mbc)]
        # three diagonals and the equator cycle around each
        options = [((A, Mbc), (B, C, Mca, Mab)), ((B, Mca), (A, Mab, Mbc, C)), ((C, Mab), (A, B, Mbc, Mca))]
        (p, q), eq = min(options, key=lambda o: np.linalg.norm(nodes[o[0][0]] - nodes[o[0][1]]))
        for i in range(4):
            out.append((p, q, eq[i], eq[(i + 1) % 4]))
    return np.array(out, dtype=np.int64)


def _orient_positive(x: np.ndarray, tets: np.ndarray) -> np.ndarray:
    vol = tet_volumes(x, tets)
    tets = tets.copy()
    neg = vol < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    return tets


def tet_volumes(x: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed tet volumes (m,)."""
    p = x[tets]
    return np.einsum("ij,ij->i", p[:, 1] - p[:, 0], np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0])) / 6.0


def mesh_volume(x: np.ndarray, tets: np.ndarray) -> float:
    return float(tet_volumes(x, tets).sum())


def surface_volume(x: np.ndarray, tris: np.ndarray) -> float:
    """Volume enclosed by a closed outward-oriented triangulation (divergence theorem)."""
    p = x[tris]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


def triangle_areas(x: np.ndarray, tris: np.ndarray) -> np.ndarray:
    p = x[tris]
    return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)


def nodal_areas(x: np.ndarray, tris: np.ndarray, n_nodes: int) -> np.ndarray:
    """Tributary surface area per node (a third of each adjacent triangle); 0 inside."""
    out = np.zeros(n_nodes)
    np.add.at(out, tris.ravel(), np.repeat(triangle_areas(x, tris) / 3.0, 3))
    return out


def nodal_volumes(x: np.ndarray, tets: np.ndarray, n_nodes: int) -> np.ndarray:
    """Tributary volume per node (a quarter of each adjacent tet)."""
    out = np.zeros(n_nodes)
    np.add.at(out, tets.ravel(), np.repeat(tet_volumes(x, tets) / 4.0, 4))
    return out


def mean_surface_edge(x: np.ndarray, tris: np.ndarray) -> float:
    p = x[tris]
    e = np.concatenate([p[:, 1] - p[:, 0], p[:, 2] - p[:, 1], p[:, 0] - p[:, 2]])
    return float(np.linalg.norm(e, axis=1).mean())


@dataclass(frozen=True)
class Quality:
    n_nodes: int
    n_tets: int
    min_dihedral_deg: float
    max_dihedral_deg: float
    volume_ratio: float  # min tet volume / max tet volume

    def __str__(self) -> str:
        return (f"{self.n_nodes} nodes, {self.n_tets} tets, dihedral angles "
                f"{self.min_dihedral_deg:.1f}-{self.max_dihedral_deg:.1f} deg, "
                f"min/max volume {self.volume_ratio:.3f}")


def quality(x: np.ndarray, tets: np.ndarray) -> Quality:
    """Mesh quality: extreme dihedral angles and the min/max tet volume ratio."""
    p = x[tets]
    faces = [(1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1)]  # face i is opposite vertex i
    normals = []
    for f in faces:
        n = np.cross(p[:, f[1]] - p[:, f[0]], p[:, f[2]] - p[:, f[0]])
        normals.append(n / np.linalg.norm(n, axis=1, keepdims=True))
    angles = []
    for i in range(4):
        for j in range(i + 1, 4):
            c = np.clip(-np.einsum("ij,ij->i", normals[i], normals[j]), -1.0, 1.0)
            angles.append(np.degrees(np.arccos(c)))
    angles = np.concatenate(angles)
    vol = tet_volumes(x, tets)
    return Quality(len(x), len(tets), float(angles.min()), float(angles.max()), float(vol.min() / vol.max()))


def sphere_radius(volume: float) -> float:
    return (3.0 * volume / (4.0 * math.pi)) ** (1.0 / 3.0)

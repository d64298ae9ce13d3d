"""3D descriptors (capabilities M4–M7, thesis §3.1) against closed forms.

Meshes are generated here: Platonic solids (Qhull triangulation of their
vertices, faces turned outward), icosphere (subdivided icosahedron; from
level 1 on it has vertices at the six axis poles), ellipsoids and spheroids
by scaling the icosphere.
"""

import functools

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from granjax.shape import descriptors3d as d3

PHI = (1 + 5 ** 0.5) / 2


def outward(vertices, faces):
    """Orient each face of a convex mesh counterclockwise seen from outside."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    flip = np.einsum("ij,ij->i", np.cross(b - a, c - a), a - vertices.mean(0)) < 0
    faces = faces.copy()
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return faces


def convex_mesh(points):
    points = np.asarray(points, float)
    return points, outward(points, ConvexHull(points).simplices)


def _cyclic(*triples):
    out = []
    for t in triples:
        for k in range(3):
            out.append(np.roll(t, k))
    return out


def signs(*v):
    """All sign combinations of the non-zero entries of v."""
    out = {tuple(v)}
    for i, x in enumerate(v):
        if x != 0:
            out |= {tuple(-y if j == i else y for j, y in enumerate(p)) for p in out}
    return [np.array(p) for p in out]


PLATONIC = {
    # name: (vertices, edge length, V / a³, A / a²)
    "tetrahedron": ([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], 2 * 2 ** 0.5,
                    1 / (6 * 2 ** 0.5), 3 ** 0.5),
    "cube": (signs(1, 1, 1), 2.0, 1.0, 6.0),
    "octahedron": ([s for v in _cyclic([1, 0, 0]) for s in signs(*v)], 2 ** 0.5,
                   2 ** 0.5 / 3, 2 * 3 ** 0.5),
    "dodecahedron": (signs(1, 1, 1) + [s for v in _cyclic([0, 1 / PHI, PHI]) for s in signs(*v)],
                     2 / PHI, (15 + 7 * 5 ** 0.5) / 4, 3 * (25 + 10 * 5 ** 0.5) ** 0.5),
    "icosahedron": ([s for v in _cyclic([0, 1, PHI]) for s in signs(*v)], 2.0,
                    5 * (3 + 5 ** 0.5) / 12, 5 * 3 ** 0.5),
}


@functools.cache
def icosphere(level):
    v, f = convex_mesh(PLATONIC["icosahedron"][0])
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(level):
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        mid = v[uniq[:, 0]] + v[uniq[:, 1]]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = inv.reshape(3, -1).T + len(v)  # midpoints of edges 01, 12, 20 of each face
        v = np.concatenate([v, mid])
        f = np.concatenate([np.stack([f[:, 0], m[:, 0], m[:, 2]], 1),
                            np.stack([f[:, 1], m[:, 1], m[:, 0]], 1),
                            np.stack([f[:, 2], m[:, 2], m[:, 1]], 1), m])
    return v, f


def ellipsoid_mesh(a, b, c, level):
    v, f = icosphere(level)
    return v * np.array([a, b, c]), f


def pole(vertices, axis=2):
    return int(np.argmax(vertices[:, axis]))


# ----------------------------------------------------------------------------- sphericity


@pytest.mark.parametrize("name", list(PLATONIC))
def test_sphericity_of_platonic_solids(name):
    pts, a, v_coef, a_coef = PLATONIC[name]
    v, f = convex_mesh(pts)
    vol, area = v_coef * a ** 3, a_coef * a ** 2
    assert d3.volume(v, f) == pytest.approx(vol, rel=1e-12)       # flat faces: exact
    assert d3.surface_area(v, f) == pytest.approx(area, rel=1e-12)
    psi = np.pi ** (1 / 3) * (6 * vol) ** (2 / 3) / area           # closed form, eq. 3.1
    assert d3.sphericity(v, f) == pytest.approx(psi, rel=1e-12)
    assert d3.convexity_3d(v, f) == pytest.approx(1.0, rel=1e-12)


def _spheroid_area(a, c):
    """Closed-form surface area of the spheroid x²/a² + y²/a² + z²/c² = 1."""
    if c == a:
        return 4 * np.pi * a * a
    if c > a:
        e = np.sqrt(1 - a * a / (c * c))
        return 2 * np.pi * a * a * (1 + c / (a * e) * np.arcsin(e))
    e = np.sqrt(1 - c * c / (a * a))
    return 2 * np.pi * a * a * (1 + (1 - e * e) / e * np.arctanh(e))


@pytest.mark.parametrize("a, c", [(1.0, 2.0), (1.0, 0.5), (2.0, 2.0)])
def test_sphericity_of_spheroids_converges_at_second_order(a, c):
    exact = np.pi ** (1 / 3) * (6 * 4 / 3 * np.pi * a * a * c) ** (2 / 3) / _spheroid_area(a, c)
    err = [abs(d3.sphericity(*ellipsoid_mesh(a, a, c, L)) / exact - 1) for L in (3, 4)]
    # V and A of an inscribed mesh converge as h² (h halves per level): the
    # error ratio is ≈ 4; the level-4 bound is 2× the measured error.
    assert err[0] / err[1] > 3.5
    assert err[1] < 6e-4


# ----------------------------------------------------------------------------- curvature


def test_sphere_curvatures_are_inverse_radius():
    r = 2.5
    v, f = icosphere(4)
    k_min, k_max = d3.principal_curvatures(r * v, f)
    assert np.all(k_min <= k_max)
    # Each chord curvature is exactly 1/r on a sphere; what is left is the
    # error of the fitted normal tilt (measured 1.2e-5 at level 4, 2562 vertices).
    np.testing.assert_allclose(k_min * r, 1.0, atol=1e-4)
    np.testing.assert_allclose(k_max * r, 1.0, atol=1e-4)
    for scale in (0.3 * r, 0.6 * r):  # and at larger length scales
        k_min, k_max = d3.principal_curvatures(r * v, f, scale=scale)
        np.testing.assert_allclose(np.stack([k_min, k_max]) * r, 1.0, atol=1e-4)


def test_ellipsoid_pole_curvatures():
    a, b, c = 2.0, 1.5, 1.0
    exact = np.array([c / a ** 2, c / b ** 2])  # at (0, 0, ±c): k1 = c/a², k2 = c/b²
    err = []
    for level in (4, 5):  # 2562 and 10242 vertices
        v, f = ellipsoid_mesh(a, b, c, level)
        k_min, k_max = d3.principal_curvatures(v, f)
        i = pole(v)
        err.append(np.max(np.abs(np.array([k_min[i], k_max[i]]) / exact - 1)))
    # 2-ring scale ~ 2 edge lengths: second-order bias (ratio ≈ 4 per level).
    # Measured 4.3e-3 (level 4) and 1.07e-3 (level 5) with the height-residual fit
    # (2.3e-3 / 5.8e-4 with the earlier curvature-residual fit, which weighted the
    # nearest points most and broke on marching-cubes meshes); bounds 1.5× that.
    assert err[0] < 6.5e-3 and err[1] < 1.6e-3
    assert err[0] / err[1] > 3.5


def test_curvature_statistics_and_roundness_of_sphere():
    v, f = icosphere(4)
    stats = d3.curvature_statistics(3.0 * v, f)
    # R̄: vertex half-extents along the (arbitrary, the tensor is isotropic)
    # principal axes; every direction is within about one edge angle θ of a
    # vertex, so r cos θ ≤ R̄ ≤ r.
    theta = np.max(np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1))
    assert 3.0 * np.cos(theta) <= stats.R_bar <= 3.0 * (1 + 1e-12)
    for mean in (stats.mean_min, stats.mean_max):
        # k·R̄ = R̄/r: the sphere-test error (1e-4) plus the R̄ deficit
        assert mean == pytest.approx(stats.R_bar / 3.0, abs=1e-4)
    assert stats.std_min < 1e-4 and stats.std_max < 1e-4
    assert d3.roundness_3d(3.0 * v, f) == pytest.approx(1.0, abs=1e-3)  # measured 2e-4


def test_curvature_statistics_of_ellipsoid_are_area_weighted():
    v, f = ellipsoid_mesh(2.0, 1.5, 1.0, 3)
    stats = d3.curvature_statistics(v, f)
    k_min, k_max = d3.principal_curvatures(v, f)
    w = d3.vertex_weights(v, f)
    assert w.sum() == pytest.approx(3 * d3.surface_area(v, f), rel=1e-12)
    assert stats.R_bar == pytest.approx(1.5, rel=1e-12)  # (2 + 1.5 + 1) / 3
    assert stats.mean_max == pytest.approx(np.sum(w * k_max) / w.sum() * 1.5, rel=1e-12)
    # k_min·R̄ ranges over [c/a² R̄, a/(bc)... ]: its mean lies between the
    # extreme closed-form normal curvatures of the ellipsoid, c/a² and a/c².
    assert 1.0 / 4 * 1.5 < stats.mean_min < stats.mean_max < 2.0 * 1.5
    assert stats.std_max > 0.05  # an ellipsoid's curvature varies


# ----------------------------------------------------------------------------- roundness on marching-cubes meshes


@functools.cache
def _sphere_template():
    from granjax.shape import sphere

    return sphere(1.0)  # Φ = |x| − 1 sampled at h = r/10, trilinear


def test_roundness_of_to_mesh_spheres_is_one():
    # issue 34 item 5: the project's own meshes (marching cubes of a template's Φ) raised
    # (the template grid, 3656 faces) or gave 0.938 (2,000 faces) with the earlier fit.
    from granjax.shape import to_mesh

    t = _sphere_template()
    for n_faces in (None, 4000, 10000):
        v, f = to_mesh(t, n_faces)
        # Measured 0.9889 (3656 faces, the template grid), 0.9896 (4004), 0.9894 (9992):
        # what is left is the faceting of the trilinear level set itself (cells of r/10,
        # half the D/10 scale), which biases k_max up. Bound: 2 %, ~1.8× the worst.
        assert d3.roundness_3d(v, f) == pytest.approx(1.0, abs=0.02), n_faces
    # The C¹ interpolant has no creases: measured 0.9984 at 9992 faces; bound 0.3 %.
    v, f = to_mesh(t, 10000, smooth=True)
    assert d3.roundness_3d(v, f) == pytest.approx(1.0, abs=3e-3)


def test_roundness_refuses_a_mesh_too_coarse_and_names_the_face_count():
    import re

    from granjax.shape import to_mesh

    t = _sphere_template()
    v, f = to_mesh(t, 2000)
    with pytest.raises(ValueError, match="too coarse") as err:
        d3.roundness_3d(v, f)
    need = int(re.search(r"n_faces=(\d+)", str(err.value)).group(1))
    # mean edge ≤ scale/2 needs F·(2·edge/scale)² faces (+10 %): 3,500 for a unit sphere
    assert 3000 <= need <= 4500
    v, f = to_mesh(t, need)  # the advice works: within the tolerance of the test above
    assert d3.roundness_3d(v, f) == pytest.approx(1.0, abs=0.02)
    # an icosphere at level 3 (edge 0.15 r > R̄/10) is refused too; level 4 passes (above)
    with pytest.raises(ValueError, match="too coarse"):
        d3.roundness_3d(*icosphere(3))


def test_roundness_of_to_mesh_ellipsoid_matches_icosphere():
    from granjax.shape import ellipsoid, to_mesh

    ref = d3.roundness_3d(*ellipsoid_mesh(2.0, 1.5, 1.0, 4))
    # the icosphere value converges: 0.69596 at level 4, 0.69610 at level 5 (2e-4 apart)
    assert ref == pytest.approx(0.696, abs=5e-4)
    t = ellipsoid(2.0, 1.5, 1.0)
    for n_faces in (None, 10000):
        v, f = to_mesh(t, n_faces)
        # measured 0.6942 (3844 faces, the template grid) and 0.6947 (10000): within
        # 0.27 % of the icosphere value; bound 0.6 %
        assert d3.roundness_3d(v, f) == pytest.approx(ref, rel=6e-3), n_faces


# ----------------------------------------------------------------------------- extents, convexity


def test_principal_extents_elongation_flatness_of_ellipsoid():
    a, b, c = 1.0, 3.0, 2.0
    v, f = ellipsoid_mesh(a, b, c, 2)
    rot = np.linalg.qr(np.random.default_rng(3).normal(size=(3, 3)))[0]
    R, axes = d3.principal_extents(v @ rot.T + 7.0, f)
    # the axis poles are vertices: half-extents are the semi-axes exactly
    np.testing.assert_allclose(R, [3.0, 2.0, 1.0], rtol=1e-12)
    np.testing.assert_allclose(np.abs(axes @ rot[:, 1]), [1, 0, 0], atol=1e-9)
    e, fl = d3.elongation_flatness(v, f)
    assert e == pytest.approx(2 / 3, rel=1e-12) and fl == pytest.approx(1 / 2, rel=1e-12)


def dented_cube(depth):
    """Unit cube with its top face pushed in to a pyramid of the given depth."""
    v, f = convex_mesh(signs(0.5, 0.5, 0.5))
    top = np.all(v[f][:, :, 2] > 0, axis=1)
    apex = len(v)
    v = np.concatenate([v, [[0.0, 0.0, 0.5 - depth]]])
    ring = [i for i in range(8) if v[i, 2] > 0]
    ring.sort(key=lambda i: np.arctan2(v[i, 1], v[i, 0]))  # CCW seen from above
    new = [[ring[k], ring[(k + 1) % 4], apex] for k in range(4)]
    return v, np.concatenate([f[~top], np.array(new)])


def test_convexity_3d_of_dented_cube():
    depth = 0.3
    v, f = dented_cube(depth)
    # V = 1 − depth/3 (the pyramid removed), V_hull = 1.
    assert d3.volume(v, f) == pytest.approx(1 - depth / 3, rel=1e-12)
    assert d3.convexity_3d(v, f) == pytest.approx(1 - depth / 3, rel=1e-12)


# ----------------------------------------------------------------------------- bad input


def test_bad_meshes_raise():
    v, f = icosphere(1)
    with pytest.raises(ValueError, match="watertight"):
        d3.sphericity(v, f[1:])
    with pytest.raises(ValueError, match="inverted"):
        d3.sphericity(v, f[:, ::-1])
    with pytest.raises(ValueError, match="oriented"):
        bad = f.copy()
        bad[0] = bad[0, ::-1]
        d3.volume(v, bad)
    with pytest.raises(ValueError, match="faces index"):
        d3.volume(v, f + 1000)
    with pytest.raises(ValueError, match="shape"):
        d3.volume(v[:, :2], f)
    with pytest.raises(ValueError, match="scale"):
        # octahedron: 4 neighbours per vertex, fewer than the 5 the fit needs
        d3.principal_curvatures(*convex_mesh(PLATONIC["octahedron"][0]), scale=1e-3)
    with pytest.raises(ValueError, match="scale"):
        d3.principal_curvatures(v, f, scale=-1.0)

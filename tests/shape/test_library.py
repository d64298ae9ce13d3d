"""Canonical shapes: mass properties against closed forms, exact Φ, nodes, validation."""

import numpy as np
import pytest
import shapely

from granjax.shape import (capsule, disk, ellipse, ellipse_outline, ellipse_sdf, ellipsoid,
                           ellipsoid_sdf, from_outline, icosphere, mesh_moments,
                           outline_of, polygon_moments, rounded_box, rounded_polygon,
                           rounded_polygon_outline, sphere, superellipse, superquadric,
                           three_disk_clump, three_disk_clump_outline)
from granjax.shape.canonical3d import ellipsoid_area
from granjax.shape.mesh_geometry import face_areas
from granjax.shape.outline import grid_axes

ROUND = 1e-12  # relative: closed forms vs exact constructions in float64 (round-off only)


def _grid_points(t):
    d = t.dim
    return grid_axes(np.asarray(t.origin[0]), float(t.spacing[0]),
                     np.asarray(t.grid_shape[0])).reshape(-1, d)


def _per_density(t):
    return float(t.volume[0]), np.asarray(t.inertia[0] / t.density[0])


# ----------------------------------------------------------------------------- 2D closed forms

def test_disk_and_ellipse_mass_properties():
    v, j = _per_density(disk(1.3))
    assert v == pytest.approx(np.pi * 1.3**2, rel=ROUND)
    assert j == pytest.approx(v * 1.3**2 / 2, rel=ROUND)
    t = ellipse(2.0, 0.8)
    v, j = _per_density(t)
    assert v == pytest.approx(np.pi * 1.6, rel=ROUND)
    assert j == pytest.approx(v * (4 + 0.64) / 4, rel=ROUND)
    # the exact ellipse agrees with from_outline of a fine inscribed polygon: chords of length
    # s cut Σ κ s³/12 = 2π s²/12 of area (6e-7 relative here), ≤ a² 2π s²/12 of inertia (2e-6)
    tp = from_outline(ellipse_outline(2.0, 0.8, 4000))
    assert float(tp.volume[0]) == pytest.approx(v, rel=1e-6)
    assert float(tp.inertia[0] / tp.density[0]) == pytest.approx(j, rel=3e-6)
    # nodes: on the ellipse, weights sum to the perimeter 4a E(m) (Ramanujan II to 1e-9 here)
    nodes = outline_of(t)
    assert abs((nodes[:, 0] / 2) ** 2 + (nodes[:, 1] / 0.8) ** 2 - 1).max() < 1e-12
    h = (2 - 0.8) ** 2 / (2 + 0.8) ** 2
    ramanujan = np.pi * 2.8 * (1 + 3 * h / (10 + np.sqrt(4 - 3 * h)))
    assert float(t.node_weight.sum()) == pytest.approx(ramanujan, rel=1e-8)
    # uniform in arc length: s(t) = a [E(t − π/2 | m) + E(m)] at the nodes' parameters
    from scipy.special import ellipe, ellipeinc
    m = 1 - 0.16
    tpar = np.unwrap(np.arctan2(nodes[:, 1] / 0.8, nodes[:, 0] / 2))
    arc = 2 * (ellipeinc(tpar - np.pi / 2, m) + ellipe(m))
    np.testing.assert_allclose(np.diff(arc), ramanujan / len(nodes), rtol=1e-8)


def test_ellipse_body_frame_puts_major_axis_on_x():
    t1, t2 = ellipse(0.8, 2.0), ellipse(2.0, 0.8)
    np.testing.assert_allclose(np.asarray(t1.phi), np.asarray(t2.phi), atol=1e-14)
    assert float(t1.radius[0]) == 2.0


def test_square_and_rounded_square():
    s, rho = 1.2, 0.3
    v, j = _per_density(rounded_polygon(4, s))
    assert v == pytest.approx(4 * s * s, rel=ROUND)
    assert j == pytest.approx(v * (2 * s) ** 2 / 6, rel=ROUND)
    v, j = _per_density(rounded_polygon(4, s, rho))
    assert v == pytest.approx(4 * s * s - (4 - np.pi) * rho**2, rel=ROUND)
    # square minus 4 corner pieces (ρ×ρ square minus a quarter disk centred at (e, e))
    e = s - rho
    piece = 2 * rho * (s**3 - e**3) / 3 - 2 * (e * e * np.pi * rho**2 / 4 + 2 * e * rho**3 / 3
                                                 + np.pi * rho**4 / 16)
    assert j == pytest.approx((2 * s) ** 4 / 6 - 4 * piece, rel=ROUND)


def test_rounded_polygon_phi_is_exact_distance():
    t = rounded_polygon(5, 1.0, 0.25)
    pts = _grid_points(t)
    poly = shapely.Polygon(rounded_polygon_outline(5, 1.0, 0.25, 20000))
    ref = shapely.distance(poly.exterior, shapely.points(pts))
    ref = np.where(shapely.contains_xy(poly, pts[:, 0], pts[:, 1]), -ref, ref)
    # the 20000-point reference polygon sags below the arcs by ≤ ρ(π·L/(20000·2πρ))²/2 < 1e-6
    np.testing.assert_allclose(np.asarray(t.phi[0]).ravel(), ref, atol=2e-6)
    # regular pentagon: isotropic second moments, the frame is the input frame
    assert float(t.radius[0]) == pytest.approx(0.75 / np.cos(np.pi / 5) + 0.25, rel=ROUND)


def test_capsule_mass_properties():
    L, r = 2.0, 0.5
    v, j = _per_density(capsule(L, r))
    half = np.pi * r * r / 2
    dc = 4 * r / (3 * np.pi)  # half-disk centroid from its flat side
    j_half = np.pi * r**4 / 4 - half * dc**2 + half * (L / 2 + dc) ** 2
    assert v == pytest.approx(2 * r * L + np.pi * r * r, rel=ROUND)
    assert j == pytest.approx(2 * r * L * (L * L + 4 * r * r) / 12 + 2 * j_half, rel=ROUND)


def test_three_disk_clump_geometry():
    r, off = 1.0, 0.8
    t = three_disk_clump(r, off)
    alphas = np.pi / 2 + 2 * np.pi * np.arange(3) / 3
    disks = [shapely.Point(off * np.cos(a), off * np.sin(a)).buffer(r, quad_segs=4096) for a in alphas]
    union = shapely.union_all(disks)
    # reference polygons with 16384 sides per circle: area low by (2π/16384)²/6 ≈ 2.5e-8
    area, _, J = polygon_moments(np.asarray(union.exterior.coords)[:-1])
    assert float(t.volume[0]) == pytest.approx(area, rel=1e-7)
    assert float(t.inertia[0] / t.density[0]) == pytest.approx(np.trace(J), rel=1e-7)
    assert float(t.volume[0]) / shapely.convex_hull(union).area < 0.96  # non-convex: 0.955
    pts = _grid_points(t)
    ref = shapely.distance(union.exterior, shapely.points(pts))
    ref = np.where(shapely.contains_xy(union, pts[:, 0], pts[:, 1]), -ref, ref)
    np.testing.assert_allclose(np.asarray(t.phi[0]).ravel(), ref, atol=1e-7)  # sagitta r(2π/16384)²/8
    assert float(t.node_weight.sum()) == pytest.approx(union.exterior.length, rel=1e-7)
    out = three_disk_clump_outline(r, off, 50)
    assert shapely.distance(union.exterior, shapely.points(out)).max() < 1e-7  # on the arcs


def test_superellipse_limits_and_closed_form():
    a, b = 1.5, 1.0
    v, j = _per_density(superellipse(a, b, 2.0))
    assert v == pytest.approx(np.pi * a * b, rel=ROUND)  # p = 2: the ellipse
    assert j == pytest.approx(v * (a * a + b * b) / 4, rel=ROUND)
    t = superellipse(a, b, 4.0)
    poly = np.asarray(outline_of(t))
    # closed form vs the template's own 4000-point polygon (nodes resample it: O(n⁻²))
    area4 = float(t.volume[0])
    assert area4 == pytest.approx(polygon_moments(poly)[0], rel=2e-3)
    assert area4 == pytest.approx(4 * a * b * 0.927037338650686, rel=1e-12)  # Γ(5/4)²/Γ(3/2)
    v, _ = _per_density(superellipse(a, b, 60.0))
    assert 0.98 * 4 * a * b < v < 4 * a * b  # → rectangle as p → ∞


def test_ellipse_sdf_exact_along_normals(rng):
    """x_s + t n(x_s) is at distance |t| for t > 0, and for −b²/a < t < 0 (inside the evolute)."""
    a, b = 2.0, 0.8
    th = rng.uniform(0, 2 * np.pi, 500)
    th[:4] = [0, np.pi / 2, np.pi, 3 * np.pi / 2]  # the axes: Eberly's special branches
    xs = np.stack([a * np.cos(th), b * np.sin(th)], 1)
    n = np.stack([np.cos(th) / a, np.sin(th) / b], 1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    tt = np.concatenate([rng.uniform(-0.95 * b * b / a, 3.0, 500)])
    got = ellipse_sdf(a, b, xs + tt[:, None] * n)
    np.testing.assert_allclose(got, tt, atol=1e-12)  # bisection to round-off
    assert ellipse_sdf(a, b, np.zeros((1, 2)))[0] == pytest.approx(-b, abs=1e-15)


def test_ellipsoid_sdf_exact_along_normals(rng):
    ax = np.array([2.0, 1.4, 0.9])
    u = rng.normal(size=(800, 3))
    u[:6] = np.vstack([np.eye(3), [[1, 1, 0], [0, 1, 1], [1, 0, 1.0]]])  # axes and coordinate planes
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    xs = u * ax
    n = xs / ax**2
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    tt = rng.uniform(-0.95 * ax[2] ** 2 / ax[0], 3.0, 800)
    got = ellipsoid_sdf(*ax, xs + tt[:, None] * n)
    np.testing.assert_allclose(got, tt, atol=1e-12)
    assert ellipsoid_sdf(*ax, np.zeros((1, 3)))[0] == pytest.approx(-0.9, abs=1e-15)
    # permuted semi-axes: the same solid with swapped coordinates
    p = rng.normal(size=(50, 3))
    np.testing.assert_allclose(ellipsoid_sdf(1.4, 0.9, 2.0, p), ellipsoid_sdf(2.0, 1.4, 0.9, p[:, [2, 0, 1]]),
                               atol=1e-13)


# ----------------------------------------------------------------------------- 3D closed forms

def test_sphere_and_ellipsoid_mass_properties():
    v, j = _per_density(sphere(0.7))
    assert v == pytest.approx(4 / 3 * np.pi * 0.343, rel=ROUND)
    np.testing.assert_allclose(j, 0.4 * v * 0.49, rtol=ROUND)
    t = ellipsoid(1.0, 2.0, 1.5)  # sorted: body x is the 2.0 axis
    v, j = _per_density(t)
    assert v == pytest.approx(4 * np.pi, rel=ROUND)
    np.testing.assert_allclose(j, v / 5 * np.array([1.5**2 + 1, 4 + 1, 4 + 1.5**2]), rtol=ROUND)
    pts = _grid_points(t)
    np.testing.assert_allclose(np.asarray(t.phi[0]).ravel(), ellipsoid_sdf(2.0, 1.5, 1.0, pts), atol=0)
    nodes = np.asarray(t.nodes[0])
    assert abs(np.sum((nodes / [2.0, 1.5, 1.0]) ** 2, axis=1) - 1).max() < 1e-12  # on the surface
    V, F = icosphere(5)
    mesh_area = face_areas(V * [2.0, 1.5, 1.0], F).sum()  # inscribed mesh: low by O(edge²)
    assert float(t.node_weight.sum()) == pytest.approx(mesh_area, rel=1e-3)


@pytest.mark.parametrize("a, c", [(2.0, 1.0), (1.0, 2.0)])
def test_ellipsoid_area_formula_matches_spheroid_closed_forms(a, c):
    """Spheroid a = b: oblate (c < a) and prolate (c > a) closed forms."""
    if c < a:
        e = np.sqrt(1 - c * c / a / a)
        ref = 2 * np.pi * a * a * (1 + (1 - e * e) / e * np.arctanh(e))
    else:
        e = np.sqrt(1 - a * a / c / c)
        ref = 2 * np.pi * a * a * (1 + c / (a * e) * np.arcsin(e))
    assert ellipsoid_area(a, a, c) == pytest.approx(ref, rel=1e-12)


def test_box_and_rounded_box():
    half = np.array([1.0, 0.8, 0.5])
    v, j = _per_density(rounded_box(half))
    assert v == pytest.approx(8 * np.prod(half), rel=ROUND)
    w = (2 * half) ** 2
    np.testing.assert_allclose(j, v / 12 * np.array([w[1] + w[2], w[0] + w[2], w[0] + w[1]]), rtol=ROUND)
    rho = 0.2
    t = rounded_box(half, rho)
    v, j = _per_density(t)
    E = half - rho
    vol = (8 * np.prod(E) + 8 * rho * (E[0] * E[1] + E[1] * E[2] + E[0] * E[2])
           + 2 * np.pi * rho**2 * E.sum() + 4 / 3 * np.pi * rho**3)
    assert v == pytest.approx(vol, rel=ROUND)
    area = 8 * (E[0] * E[1] + E[1] * E[2] + E[0] * E[2]) + 4 * np.pi * rho * E.sum() + 4 * np.pi * rho**2
    assert float(t.node_weight.sum()) == pytest.approx(area, rel=ROUND)
    # inertia: independent estimate from a marching-cubes mesh of Φ (O(h²) volume error)
    def sdf(x):
        q = np.abs(x) - E
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0) - rho
    from skimage.measure import marching_cubes
    hm = 0.02
    g = grid_axes(-half - 2 * hm, hm, np.ceil((2 * half + 4 * hm) / hm).astype(int) + 1)
    verts, faces, _, _ = marching_cubes(sdf(g.reshape(-1, 3)).reshape(g.shape[:3]), 0.0,
                                        spacing=(hm,) * 3)
    rv, _, rJ = mesh_moments(verts, faces)  # skimage winds an SDF's surface outward
    rj = np.trace(rJ) - np.diag(rJ)
    # marching cubes at h' = 0.02 cuts the rounded edges by O(h'²/ρ): measured 4e-4 relative
    assert v == pytest.approx(rv, rel=2e-3)
    np.testing.assert_allclose(j, rj, rtol=2e-3)


def test_superquadric_closed_form_and_mesh():
    t = superquadric(1.0, 0.8, 0.6, 2.0, level=3)
    v, j = _per_density(t)
    assert v == pytest.approx(4 / 3 * np.pi * 0.48, rel=ROUND)  # p = 2: the ellipsoid
    np.testing.assert_allclose(j, v / 5 * np.array([0.64 + 0.36, 1 + 0.36, 1 + 0.64]), rtol=ROUND)
    t4 = superquadric(1.0, 0.8, 0.6, 4.0, level=3)
    pts = _grid_points(t4)
    phi = np.asarray(t4.phi[0]).ravel()
    implicit = np.sum(np.abs(pts / [1.0, 0.8, 0.6]) ** 4, axis=1) - 1
    far = np.abs(implicit) > 0.2
    assert np.all(np.sign(phi[far]) == np.sign(implicit[far]))  # inside/outside agree


@pytest.mark.parametrize("call, match", [
    (lambda: ellipse(0.0, 1.0), "a must be"),
    (lambda: rounded_polygon(2, 1.0), "n_sides"),
    (lambda: rounded_polygon(4, 1.0, 1.0), "corner_radius"),
    (lambda: capsule(1.0, -1.0), "radius"),
    (lambda: three_disk_clump(1.0, 1.2), "offset"),
    (lambda: superellipse(1.0, 1.0, 0.5), "exponent"),
    (lambda: rounded_box([1.0, 1.0], 0.1), "half_extents"),
    (lambda: ellipse(1.0, 1.0, spacing=0.6), "too coarse"),
    (lambda: ellipse(2.0, 1.0, n_nodes=2), "n_nodes"),
    (lambda: rounded_box([1.0, 1.0, 1.0], n_nodes=3), "n_nodes"),
    (lambda: ellipsoid(1.0, 1.0, 0.3, spacing=0.2), "too coarse"),
])
def test_bad_shape_arguments_raise(call, match):
    with pytest.raises(ValueError, match=match):
        call()

"""from_mesh / from_implicit: exact mesh geometry, principal frame, signed distance, validation."""

import numpy as np
import pytest

from granjax.shape import from_implicit, from_mesh, icosphere, mesh_moments, mesh_sdf
from granjax.shape.mesh import quaternion_to_rotation
from granjax.shape.mesh_distance import closest_on_triangle
from granjax.shape.mesh_geometry import face_areas, surface_nodes, validate_mesh
from granjax.shape.outline import grid_axes

ROUND = 1e-12  # relative: closed forms vs exact mesh formulas in float64


def _box_mesh(half):
    """Closed box [−h, h] as 12 outward-wound triangles."""
    V = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * half
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return V, F


def _box_sdf(p, half):
    q = np.abs(p) - half
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)


def _grid_points(t):
    return grid_axes(np.asarray(t.origin[0]), float(t.spacing[0]),
                     np.asarray(t.grid_shape[0])).reshape(-1, 3)


def test_box_mesh_mass_properties_and_exact_phi():
    half = np.array([0.6, 1.0, 0.4])  # body frame sorts axes: x = 1.0, y = 0.6, z = 0.4
    V, F = _box_mesh(half)
    validate_mesh(V, F)
    t = from_mesh(V + [3.0, -1.0, 2.0], F, density=3.0)
    vol = 8 * np.prod(half)
    assert float(t.volume[0]) == pytest.approx(vol, rel=ROUND)
    assert float(t.mass[0]) == pytest.approx(3 * vol, rel=ROUND)
    w = (2 * np.array([1.0, 0.6, 0.4])) ** 2
    np.testing.assert_allclose(np.asarray(t.inertia[0]),
                               3 * vol / 12 * np.array([w[1] + w[2], w[0] + w[2], w[0] + w[1]]), rtol=ROUND)
    pts = _grid_points(t)
    np.testing.assert_allclose(np.asarray(t.phi[0]).ravel(), _box_sdf(pts, [1.0, 0.6, 0.4]), atol=1e-12)
    assert float(t.node_weight.sum()) == pytest.approx(face_areas(V, F).sum(), rel=ROUND)
    assert float(t.radius[0]) == pytest.approx(np.linalg.norm(half), rel=ROUND)


def test_rotated_ellipsoid_mesh_pose_and_moments():
    V, F = icosphere(3)
    ax = np.array([2.0, 1.5, 1.0])
    R0 = quaternion_to_rotation([0.9, 0.2, -0.3, 0.1])
    shift = np.array([5.0, -2.0, 1.0])
    t, c, q = from_mesh((V * ax) @ R0.T + shift, F, return_pose=True)
    np.testing.assert_allclose(c, shift, atol=1e-12)  # centrally symmetric mesh
    R = quaternion_to_rotation(q)
    # principal axes recovered up to the ellipsoid's own symmetries (sign flips)
    np.testing.assert_allclose(np.abs(R.T @ R0), np.eye(3), atol=1e-9)
    vol, _, J = mesh_moments(V * ax, F)
    # independent volume: divergence theorem, V = Σ (centroid · n) A / 3 over faces
    W = V * ax
    a, b, cc = W[F[:, 0]], W[F[:, 1]], W[F[:, 2]]
    cross = np.cross(b - a, cc - a)
    assert vol == pytest.approx(np.sum(np.einsum("ij,ij->i", (a + b + cc) / 3, cross)) / 6, rel=ROUND)
    assert float(t.volume[0]) == pytest.approx(vol, rel=ROUND)
    np.testing.assert_allclose(np.asarray(t.inertia[0] / t.density[0]),
                               np.sort(np.trace(J) - np.diag(J)), rtol=1e-9)


def test_mesh_moments_converge_to_ellipsoid_at_second_order():
    ax = np.array([2.0, 1.5, 1.0])
    exact_v = 4 / 3 * np.pi * np.prod(ax)
    exact_j = exact_v / 5 * np.array([ax[1] ** 2 + ax[2] ** 2, ax[0] ** 2 + ax[2] ** 2, ax[0] ** 2 + ax[1] ** 2])
    errs = []
    for level in (2, 3, 4):
        V, F = icosphere(level)
        vol, _, J = mesh_moments(V * ax, F)
        errs.append([abs(vol / exact_v - 1), np.max(np.abs((np.trace(J) - np.diag(J)) / exact_j - 1))])
    errs = np.array(errs)
    order = np.log2(errs[:-1] / errs[1:])  # edge length halves per level
    assert np.all(order > 1.9)  # inscribed polyhedron: O(edge²) (measured ≈ 2.0)


def test_mesh_sdf_matches_brute_force_and_winding_number(rng):
    V, F = icosphere(2)
    V = V * [1.8, 1.0, 0.7] * (1 + 0.15 * np.sin(3 * V[:, :1]))  # non-convex bumps
    P = rng.uniform(-2.2, 2.2, (3000, 3))
    d = mesh_sdf(V, F, P)
    best = np.full(len(P), np.inf)
    for f in F:  # brute force: exact closest point on every triangle
        q, _ = closest_on_triangle(P, *(np.broadcast_to(V[f[k]], P.shape) for k in range(3)))
        best = np.minimum(best, np.linalg.norm(P - q, axis=1))
    np.testing.assert_allclose(np.abs(d), best, atol=1e-14)  # same formula on the same triangle
    # generalised winding number (van Oosterom–Strackee solid angles): 1 inside, 0 outside
    wind = np.zeros(len(P))
    for f in F:
        a, b, c = (V[f[k]] - P for k in range(3))
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        num = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", b, c) * la \
            + np.einsum("ij,ij->i", c, a) * lb
        wind += 2 * np.arctan2(num, den) / (4 * np.pi)
    assert np.all((d < 0) == (wind > 0.5))


def test_nodes_carry_the_surface_area():
    V, F = icosphere(3)  # 642 vertices
    area = face_areas(V, F).sum()
    for n in (100, 400, 2000):  # clustering down, and subdivision up
        nodes, w = surface_nodes(V, F, n)
        assert w.sum() == pytest.approx(area, rel=ROUND)
        assert abs(len(nodes) - n) <= 0.1 * n or len(nodes) == 642
        assert abs(np.linalg.norm(nodes, axis=1) - 1).max() < 0.02  # nodes are mesh vertices
    nodes, _ = surface_nodes(V, F, 2400)  # within 10 %: the subdivided vertices themselves
    assert len(nodes) == 2562  # one subdivision: 642 + 1920 edge midpoints


def test_from_implicit_sphere_converges():
    errs = []
    for res in (16, 32):
        t = from_implicit(lambda x: np.linalg.norm(x, axis=1) - 1.0, ([-1.2] * 3, [1.2] * 3),
                          resolution=res, n_nodes=100, spacing=0.25)
        errs.append(abs(float(t.volume[0]) / (4 / 3 * np.pi) - 1))
    assert errs[1] < 5e-3  # marching cubes of an exact SDF: O(h'²), measured 1.6e-3 at 32
    assert np.log2(errs[0] / errs[1]) > 1.5  # second order (measured ≈ 2)


def test_bad_meshes_raise():
    V, F = _box_mesh(np.ones(3))
    with pytest.raises(ValueError, match="not watertight"):
        from_mesh(V, F[1:])
    with pytest.raises(ValueError, match="inverted"):
        from_mesh(V, F[:, ::-1])
    Fb = F.copy()
    Fb[0] = Fb[0, ::-1]
    with pytest.raises(ValueError, match="inconsistently wound"):
        from_mesh(V, Fb)
    Fd = F.copy()
    Fd[0, 1] = Fd[0, 0]
    with pytest.raises(ValueError, match="degenerate"):
        from_mesh(V, Fd)
    with pytest.raises(ValueError, match="out of range|indices must be in"):
        from_mesh(V, F + 100)
    with pytest.raises(ValueError, match=r"\[n, 3\]"):
        from_mesh(V[:, :2], F)
    with pytest.raises(ValueError, match="too coarse"):
        # inscribed radius 1: 3.3 cells across (the check's bound on r_in is within h√3/8)
        from_mesh(V, F, spacing=0.6)


def test_two_closed_surfaces_are_not_one_grain_unless_asked():
    # issue 33 item 8: two disjoint closed surfaces were accepted as one grain
    V, F = icosphere(2)
    two = (np.concatenate([V, V + [3.0, 0.0, 0.0]]), np.concatenate([F, F + len(V)]))
    with pytest.raises(ValueError, match=r"2 separate closed surfaces \(faces per surface: 320, 320\)"):
        from_mesh(*two)
    t = from_mesh(*two, allow_disjoint=True)  # knowingly: one rigid body of two pieces
    assert float(t.volume[0]) == pytest.approx(2 * mesh_moments(V, F)[0], rel=ROUND)
    # a void inside: the inner surface wound inward (volume = outer − inner)
    void = (np.concatenate([V, 0.5 * V]), np.concatenate([F, F[:, ::-1] + len(V)]))
    with pytest.raises(ValueError, match="separate closed surfaces"):
        from_mesh(*void)
    assert float(from_mesh(*void, allow_disjoint=True).volume[0]) == pytest.approx(
        (1 - 0.125) * mesh_moments(V, F)[0], rel=ROUND)
    # and an implicit function with two pieces inside its bounds says so
    with pytest.raises(ValueError, match="implicit shape: .*2 separate closed surfaces"):
        from_implicit(lambda x: np.minimum(np.linalg.norm(x - [1.5, 0, 0], axis=1),
                                           np.linalg.norm(x + [1.5, 0, 0], axis=1)) - 1.0,
                      ([-3.0, -1.5, -1.5], [3.0, 1.5, 1.5]), resolution=24)


def test_negative_or_nan_mass_properties_are_refused():
    # issue 33 item 8: a negative mass ended in a ZeroDivisionError far from its cause
    from granjax.shape import sphere
    from granjax.shape.templates import make_template

    for bad in (-2650.0, 0.0, np.nan, np.inf):
        with pytest.raises(ValueError, match="density must be a finite number > 0"):
            sphere(1.0, density=bad)
        with pytest.raises(ValueError, match="density must be a finite number > 0"):
            from_mesh(*icosphere(2), density=bad)
    t = sphere(1.0)
    args = (np.asarray(t.phi[0]), np.asarray(t.origin[0]), float(t.spacing[0]),
            np.asarray(t.nodes[0]), np.asarray(t.node_weight[0]))
    with pytest.raises(ValueError, match="volume must be a finite number > 0"):
        make_template(*args, -4.19, np.full(3, 1.0))
    with pytest.raises(ValueError, match="moments of inertia must be finite and > 0"):
        make_template(*args, 4.19, np.array([1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="node_weight"):
        make_template(*args[:4], -args[4], 4.19, np.full(3, 1.0))


def test_grid_size_is_bounded_and_the_error_names_the_spacing():
    # issue 33 item 6: a thin but valid mesh made the thin-grain refinement ask for TiB
    import re

    from granjax.shape import sphere
    from granjax.shape.templates import MAX_GRID_POINTS, grid_around

    V, F = _box_mesh(np.array([1.0, 1.0, 0.002]))  # a 2 × 2 × 0.004 plate
    with pytest.raises(ValueError, match="too thin for a grid this size") as err:
        from_mesh(V, F)  # refined spacing 3.9e-5: 2.9e11 points (2 TiB) without the bound
    assert "GiB" in str(err.value) and f"{MAX_GRID_POINTS:,}" in str(err.value)
    # thicker (0.2): the default refinement (spacing 0.0212, 176,868 points) is over a bound
    # of 50,000, but spacings in a range fit; the error names it, and the range works
    V, F = _box_mesh(np.array([1.0, 1.0, 0.1]))
    with pytest.raises(ValueError, match="use spacing >=") as err:
        from_mesh(V, F, max_grid_points=50_000)
    lo, hi = (float(x) for x in re.search(r"use spacing >= ([\d.e-]+) \(and <= ([\d.e-]+)",
                                           str(err.value)).groups())
    # the upper end is half a lower bound on the inscribed radius 0.1 (a point that deep
    # exists), so the "4 cells across" check accepts it
    assert lo < hi <= 0.05
    t = from_mesh(V, F, spacing=0.5 * (lo + hi), max_grid_points=50_000)
    assert np.prod(np.asarray(t.grid_shape[0])) <= 50_000
    assert float(t.volume[0]) == pytest.approx(2 * 2 * 0.2, rel=ROUND)
    # an explicit spacing: the finest one that fits is named (4 significant digits)
    with pytest.raises(ValueError, match="use spacing >= ") as err:
        sphere(1.0, spacing=1e-3)
    h = float(re.search(r"use spacing >= ([\d.e-]+)", str(err.value)).group(1))
    step = 10 ** (np.floor(np.log10(h)) - 3)
    count = lambda s: np.prod(grid_around([-1.0] * 3, [1.0] * 3, s)[1].astype(float))
    assert count(h) <= MAX_GRID_POINTS < count(h - 2 * step)
    with pytest.raises(ValueError, match="use spacing >= "):
        from_mesh(*icosphere(2), spacing=1e-3)  # refused before the nodes (∝ 1/h²) are made


# ----------------------------------------------------------------------------- to_mesh (G4)

def test_to_mesh_hits_the_requested_face_count():
    from granjax.shape import sphere, to_mesh

    t = sphere(1.0)
    for target in (40, 150, 1000):  # §3.1: 30–60 (large scale) and 100–150 (small) elements
        V, F = to_mesh(t, target)
        validate_mesh(V, F)  # closed, consistently outward-wound
        assert abs(len(F) - target) <= 0.15 * target  # face count moves in steps with h'
        h2 = 2 * 4 * np.pi / len(F)  # h'² from faces ≈ 2 S / h'²
        # vertices are zeros of Φ interpolated linearly along grid edges: |x| − r = O(h'²/r);
        # measured 0.046 (44 faces) … 0.004 (2000); bound h'²/2
        assert np.max(np.abs(np.linalg.norm(V, axis=1) - 1)) < h2 / 2


def test_to_mesh_on_the_template_grid_and_offset_level():
    from granjax.shape import sphere, to_mesh

    t = sphere(1.0)
    h = float(t.spacing[0])
    V, F = to_mesh(t)
    validate_mesh(V, F)
    # linear zero along an edge of |x| − r: error ≤ h²/(8r) per edge (measured 1.1e-3); ×2 margin
    assert np.max(np.abs(np.linalg.norm(V, axis=1) - 1)) < h * h / 4
    V2, _ = to_mesh(t, level=0.2)
    assert np.max(np.abs(np.linalg.norm(V2, axis=1) - 1.2)) < h * h / 4
    with pytest.raises(ValueError, match="outside the range"):
        to_mesh(t, level=5.0)


def test_to_mesh_2d_polyline():
    from granjax.shape import ellipse, ellipse_sdf, to_mesh

    t = ellipse(2.0, 1.0)
    V, E = to_mesh(t, 50)
    assert V.shape == (50, 2)
    np.testing.assert_array_equal(E[:, 1], np.roll(E[:, 0], -1))  # closed loop
    h = float(t.spacing[0])
    # contour of the bilinear Φ, resampled on its own chords: within h²κ_max/8 + chord sagitta
    assert np.max(np.abs(ellipse_sdf(2.0, 1.0, V))) < h * h * 2 / 8 + 1e-3
    x, y = V[:, 0], V[:, 1]
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0  # counter-clockwise

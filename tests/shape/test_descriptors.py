"""2D descriptors (capabilities M1–M3, thesis §5.1) against closed forms.

Test shapes are generated here with numpy: ellipses (points uniform in the
parametric angle), squares with rounded corners (points uniform in arc
length), rectangles, a plus-shaped cross, random star-shaped polygons.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import ConvexHull

from granjax.shape import descriptors as d2


# ----------------------------------------------------------------------------- shapes


def ellipse(a, b, n):
    t = 2 * np.pi * np.arange(n) / n
    return np.stack([a * np.cos(t), b * np.sin(t)], axis=-1)


def rounded_square(s, rho, n):
    """n points uniform in arc length on a square of half side s, corner radius rho (CCW)."""
    straight = 2 * (s - rho)
    quarter = straight + 0.5 * np.pi * rho
    u = np.arange(n) * 4 * quarter / n
    k = (u // quarter).astype(int)
    r = u - k * quarter
    ang0 = k * np.pi / 2
    radial = np.stack([np.cos(ang0), np.sin(ang0)], -1)
    centre = (s - rho) * np.sign(np.stack([np.cos(ang0 + np.pi / 4), np.sin(ang0 + np.pi / 4)], -1))
    side = centre + rho * radial + (r - straight)[:, None] * np.stack([-np.sin(ang0), np.cos(ang0)], -1)
    ang = ang0 + (r - straight) / rho
    arc = centre + rho * np.stack([np.cos(ang), np.sin(ang)], -1)
    return np.where((r < straight)[:, None], side, arc)


def cross(w, L):
    """Plus sign: arms of half-width w reaching to ±L (12 vertices, CCW)."""
    return np.array([[w, -w], [L, -w], [L, w], [w, w], [w, L], [-w, L], [-w, w], [-L, w],
                     [-L, -w], [-w, -w], [-w, -L], [w, -L]], float)


def rectangle(W, L, n_per_side=5):
    """W × L rectangle with collinear points along its sides (CCW)."""
    t = np.arange(n_per_side) / n_per_side
    c = np.array([[-L / 2, -W / 2], [L / 2, -W / 2], [L / 2, W / 2], [-L / 2, W / 2]])
    return np.concatenate([c[i] + t[:, None] * (c[(i + 1) % 4] - c[i]) for i in range(4)])


def star(rng, n, spread=0.35):
    """Random star-shaped polygon (radius 1 ± spread, sorted angles): usually non-convex."""
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    r = 1 + spread * rng.uniform(-1, 1, n)
    return np.stack([r * np.cos(ang), r * np.sin(ang)], -1)


def blob(n, phase=0.3):
    """Smooth non-convex grain: r(θ) = 1 + 0.15 cos 3θ + 0.1 sin 5θ."""
    t = 2 * np.pi * np.arange(n) / n
    r = 1 + 0.15 * np.cos(3 * t + phase) + 0.1 * np.sin(5 * t)
    return np.stack([r * np.cos(t), r * np.sin(t)], -1)


def rotate(p, angle):
    c, s = np.cos(angle), np.sin(angle)
    return p @ np.array([[c, s], [-s, c]])


# ----------------------------------------------------------------------------- roundness


def test_disk_roundness_is_one_and_converges():
    # The interpolating cubic spline's curvature error on a circle is O(h²);
    # the rest is the corner radii clipped to r_max. 1e-3 at n = 64 and 1e-4
    # at n = 256 are 2× the measured 5.0e-4 / 1.4e-5; the ratio checks the order.
    err = {n: abs(float(d2.roundness(ellipse(2.0, 2.0, n))) - 1.0) for n in (64, 256)}
    assert err[64] < 1e-3
    assert err[256] < 1e-4
    assert err[256] < err[64] / 10  # O(h²) predicts 16


@pytest.mark.parametrize("ratio", [0.9, 0.5, 0.3])
def test_ellipse_roundness_is_axis_ratio(ratio):
    # Closed form: corners at the major-axis ends, radius b²/a; r_max = b; R = b/a.
    p = ellipse(1.5, 1.5 * ratio, 512)
    # Unsmoothed: only the spline's O(h²) curvature error remains, largest at
    # b/a = 0.3 (points uniform in parametric angle are sparse at the
    # major-axis ends): measured −6.1e-4 at n = 512, −2.2e-3 at n = 256.
    assert float(d2.roundness(p, smoothing=0.0)) == pytest.approx(ratio, rel=1e-3)
    # Default smoothing averages the curvature peak over ℓ = 0.01 r_eq, raising
    # the corner radius by O((ℓ/ρ)²): measured +0.3 % at b/a = 0.3.
    assert float(d2.roundness(p)) == pytest.approx(ratio, rel=1e-2)


@pytest.mark.parametrize("rho", [0.1, 0.2, 0.5, 0.8])
def test_rounded_square_roundness_is_corner_over_half_side(rho):
    # R ≈ ρ/s. At the junction of side and arc the curvature jumps from 0 to
    # 1/ρ; the interpolating spline overshoots there and the corner finder
    # takes the smallest radius, so R comes out low: measured ≤ 1.5 % at
    # n = 512 (the Gaussian smoothing removes most of the overshoot). 3 %.
    s = 1.3
    det = d2.roundness_details(rounded_square(s, rho * s, 512))
    assert float(det.R) == pytest.approx(rho, rel=3e-2)
    # r_max is the half side (the shrinking ball + compass search; 1e-4 is 5× the
    # measured error on these samples).
    assert float(det.r_max) == pytest.approx(s, rel=1e-4)
    # One corner per rounded corner at least, and none on the straight sides.
    corners = np.asarray(det.samples)[np.asarray(det.is_corner)]
    assert np.all(np.max(np.abs(corners), axis=1) > s * (1 - rho) - 1e-9)
    quadrants = {(bool(x > 0), bool(y > 0)) for x, y in corners}
    assert len(quadrants) == 4


def test_roundness_of_sharp_corner_shrinks_with_resolution():
    # A true square (sharp corners) has R → 0 as the outline is refined: the
    # spline can only round a corner over about one point spacing.
    values = [float(d2.roundness(rounded_square(1.0, 1e-9, n), smoothing=0.0))
              for n in (64, 256, 512)]
    assert values[0] > values[1] > values[2]
    assert values[2] < 0.03


def test_roundness_invariant_to_rotation_translation_start_orientation_scale(rng):
    base = [rounded_square(1.0, 0.3, 512), ellipse(1.0, 0.45, 256), blob(256)]
    for p in base:
        r0 = float(d2.roundness(p))
        variants = [rotate(p, 0.7) + np.array([3.0, -2.0]), np.roll(p, 37, axis=0),
                    p[::-1], 4.0 * p]
        for q in variants:
            # Only the positions of the 500 samples along the curve change, and
            # corner radii are read at samples: measured ≤ 0.7 % (rounded square).
            assert float(d2.roundness(q)) == pytest.approx(r0, rel=1.5e-2)
        # A pure scaling leaves the samples' relative positions unchanged: R
        # agrees to rounding.
        assert float(d2.roundness(2.0 * p)) == pytest.approx(r0, rel=1e-9)


def test_sparse_outline_is_measured_on_its_spline():
    # The GA's 8-point outlines: the thesis fits a spline through the points.
    # 8 points of a circle give a curve within 0.5 % of the circle, so R is
    # near 1 (measured 0.95: the curvature of an 8-knot spline varies ±5 %).
    r8 = float(d2.roundness(ellipse(1.0, 1.0, 8)))
    assert 0.9 < r8 <= 1.0
    # Refining the same circle moves R monotonically to 1.
    r16, r64 = (float(d2.roundness(ellipse(1.0, 1.0, n))) for n in (16, 64))
    assert r8 < r16 < r64 < 1.0


def test_roundness_float32_matches_float64():
    p = rounded_square(1.0, 0.3, 256)
    r64 = float(d2.roundness(p))
    r32 = d2.roundness(p.astype(np.float32))
    assert r32.dtype == jnp.float32
    # float32 carries 6e-8 relative; curvature takes two derivatives of the
    # spline (~1/h² amplification, h ≈ 1/64 of the size): 1e-3.
    assert float(r32) == pytest.approx(r64, rel=1e-3)


# ----------------------------------------------------------------------------- inscribed radius


@pytest.mark.parametrize("shape, exact", [
    (ellipse(1.0, 0.4, 256), None),           # r_max = b for b ≤ a (curvature radius a²/b ≥ b)
    (rounded_square(1.0, 0.25, 256), 1.0),
    (cross(0.3, 1.0), 0.3 * np.sqrt(2)),      # wedged between the 4 reflex vertices
    (ellipse(1.0, 1.0, 12), np.cos(np.pi / 12)),  # regular 12-gon: apothem
])
def test_inscribed_radius(shape, exact):
    if exact is None:
        # The inscribed polygon of the ellipse lies inside it: its inscribed
        # circle is b up to the chord sag at the minor vertex, ≤ b (1 − cos(π/n)).
        exact = 0.4 * np.cos(np.pi / 256)
    # Compass search on the exact edge distance from the best sampled ball:
    # measured ≤ 6e-6 relative; 1e-4.
    assert float(d2.inscribed_radius(shape)) == pytest.approx(exact, rel=1e-4)


# ----------------------------------------------------------------------------- convexity


def test_convexity_of_convex_shapes_is_one(rng):
    convex_pts = rng.normal(size=(40, 2))
    hull = convex_pts[ConvexHull(convex_pts).vertices]  # CCW convex polygon
    for p in (ellipse(1.0, 0.3, 64), rounded_square(1.0, 0.2, 200), rectangle(1.0, 3.0),
              hull, hull[::-1]):
        # exact for polygons, up to rounding of the area sums (~1e-15)
        assert float(d2.convexity(p)) == pytest.approx(1.0, abs=1e-12)


def test_convexity_of_cross_by_hand():
    w, L = 0.3, 1.0
    # Area: two 2L × 2w bars overlapping in a 2w × 2w square. Hull: the octagon
    # = 2L × 2L square minus four right triangles with legs L − w.
    exact = (8 * L * w - 4 * w * w) / (4 * L * L - 2 * (L - w) ** 2)
    assert float(d2.convexity(cross(w, L))) == pytest.approx(exact, rel=1e-12)
    assert float(d2.convexity(rotate(cross(w, L), 0.3)[::-1])) == pytest.approx(exact, rel=1e-12)


def test_hull_area_matches_qhull_on_random_stars(rng):
    stars = np.stack([star(rng, 48) for _ in range(20)])
    got = np.asarray(d2.convex_hull_area(stars))
    want = np.array([ConvexHull(p).volume for p in stars])
    np.testing.assert_allclose(got, want, rtol=1e-12)  # both exact up to rounding
    c = np.asarray(d2.convexity(stars))
    assert np.all(c < 1) and np.all(c > 0.5)


def test_hull_area_matches_qhull_on_point_clouds(rng):
    # Unordered point clouds of many sizes, scales and offsets (the hull
    # kernel is a point-set algorithm; the outline order is not used).
    for n in (3, 4, 7, 20, 125, 300):
        scale = rng.uniform(0.01, 100.0, (30, 1, 1))
        pts = rng.normal(size=(30, n, 2)) * scale + rng.normal(size=(30, 1, 2)) * 50
        got = np.asarray(d2.convex_hull_area(pts))
        want = np.array([ConvexHull(p).volume for p in pts])
        # Both exact up to rounding: relative 1e-11 covers thin random
        # triangles (n = 3), whose area is a difference of nearly equal products.
        np.testing.assert_allclose(got, want, rtol=1e-11)


def test_hull_area_with_collinear_and_duplicate_points(rng):
    # Integer grids: many points on every hull edge (collinear) and repeated points.
    pts = rng.integers(0, 6, size=(40, 60, 2)).astype(float)
    got = np.asarray(d2.convex_hull_area(pts))
    want = np.array([ConvexHull(p).volume for p in pts])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)  # areas are multiples of 1/2, ~10
    rect = rectangle(1.0, 3.0, n_per_side=30)
    for angle in (0.0, 0.3, np.pi / 4):
        for p in (rotate(rect, angle) + 5.0, np.concatenate([rect, rect[::3]])):
            assert float(d2.convex_hull_area(p)) == pytest.approx(3.0, rel=1e-13)


def test_hull_area_float32(rng):
    stars = np.stack([star(rng, 125) for _ in range(10)]).astype(np.float32)
    got = np.asarray(d2.convex_hull_area(jnp.asarray(stars)))
    assert got.dtype == np.float32
    want = np.array([ConvexHull(p.astype(np.float64)).volume for p in stars])
    # float32 shoelace over ~60 hull vertices of unit size: a few ulps (1.2e-7) each.
    np.testing.assert_allclose(got, want, rtol=2e-6)


# ----------------------------------------------------------------------------- aspect ratio


@pytest.mark.parametrize("n", [5, 16, 200])
def test_aspect_ratio_of_ellipse_polygon_is_exact(n):
    # The polygon of points at uniform parametric angle is the affine image
    # (x a, y b) of a regular n-gon, whose second-moment tensor is isotropic,
    # so sqrt(λ1/λ2) = b/a exactly for every n ≥ 3.
    a, b = 2.0, 0.7
    for angle in (0.0, 0.4):
        p = rotate(ellipse(a, b, n), angle) + 5.0
        assert float(d2.aspect_ratio(p)) == pytest.approx(b / a, rel=1e-12)


def test_aspect_ratio_of_rectangle_is_w_over_l():
    assert float(d2.aspect_ratio(rotate(rectangle(1.2, 4.0), 1.1))) == pytest.approx(0.3, rel=1e-12)
    # the cross has 4-fold symmetry: isotropic tensor
    assert float(d2.aspect_ratio(cross(0.2, 1.0))) == pytest.approx(1.0, rel=1e-12)


def test_polygon_moments_of_rectangle():
    W, L = 1.2, 4.0
    p = rectangle(W, L) + np.array([1.0, 2.0])
    assert float(d2.polygon_area(p[::-1])) == pytest.approx(W * L, rel=1e-12)
    np.testing.assert_allclose(d2.polygon_centroid(p), [1.0, 2.0], atol=1e-12)
    J = np.asarray(d2.polygon_second_moments(p[::-1]))
    np.testing.assert_allclose(J, [[W * L ** 3 / 12, 0.0], [0.0, L * W ** 3 / 12]], atol=1e-12)


# ----------------------------------------------------------------------------- self intersection


def test_self_intersects():
    bowtie = np.array([[0, 0], [1, 1], [1, 0], [0, 1]], float)
    touching = np.array([[0, 0], [2, 0], [2, 2], [1, 0], [0, 2]], float)  # vertex on an edge
    looped = ellipse(1.0, 1.0, 40)
    looped[[5, 25]] = looped[[25, 5]]
    assert bool(d2.self_intersects(bowtie))
    assert bool(d2.self_intersects(touching))
    assert bool(d2.self_intersects(looped))
    for simple in (cross(0.3, 1.0), ellipse(1.0, 0.2, 64), rectangle(1.0, 2.0)):
        assert not bool(d2.self_intersects(simple))
    batch = np.stack([ellipse(1.0, 1.0, 40), looped])
    np.testing.assert_array_equal(d2.self_intersects(batch), [False, True])


# ----------------------------------------------------------------------------- batching


def test_batched_equals_unbatched(rng):
    batch = np.stack([star(rng, 24, 0.25) for _ in range(6)] + [ellipse(1.0, 0.5, 24)])
    R, C, A = d2.descriptors_2d(batch)
    assert R.shape == C.shape == A.shape == (7,)
    for k, p in enumerate(batch):
        r, c, a = d2.descriptors_2d(p)
        # same kernels, vmapped or not: equal to rounding
        assert float(r) == pytest.approx(float(R[k]), rel=1e-12)
        assert float(c) == pytest.approx(float(C[k]), rel=1e-12)
        assert float(a) == pytest.approx(float(A[k]), rel=1e-12)
    # and inside a user's jit (traced input skips the host-side value checks)
    R_jit, _, _ = jax.jit(d2.descriptors_2d)(jnp.asarray(batch))
    np.testing.assert_allclose(R_jit, R, rtol=1e-12)


def test_roundness_details_for_ga_penalty(rng):
    det = d2.roundness_details(np.stack([star(rng, 16, 0.3) for _ in range(3)]))
    assert det.radius.shape == (3, 500) and det.is_corner.shape == (3, 500)
    for k in range(3):
        r = np.asarray(det.radius[k])[np.asarray(det.is_corner[k])]
        rmax = float(det.r_max[k])
        # R is the mean of the corner radii clipped to r_max, over r_max
        assert float(det.R[k]) == pytest.approx(np.mean(np.minimum(r, rmax)) / rmax, rel=1e-12)
        assert int(det.n_corners[k]) == r.size >= 1


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("bad, match", [
    (np.zeros((10, 3)), "shape"),
    (np.zeros((2, 2)), "at least 3"),
    (np.full((8, 2), np.nan), "NaN"),
])
def test_bad_outline_raises(bad, match):
    for fn in (d2.roundness, d2.convexity, d2.aspect_ratio, d2.self_intersects, d2.descriptors_2d):
        with pytest.raises(ValueError, match=match):
            fn(bad)


def test_bad_roundness_parameters_raise():
    p = ellipse(1.0, 0.5, 32)
    with pytest.raises(ValueError, match="window"):
        d2.roundness(p, n_samples=30, window=20)
    with pytest.raises(ValueError, match="smoothing"):
        d2.roundness(p, smoothing=-0.1)
    with pytest.raises(ValueError, match="max_corner_radius"):
        d2.roundness(p, max_corner_radius=0.5)

"""from_outline: exact polygon geometry, body frame, nodes, validation."""

import numpy as np
import pytest

from granjax.shape import from_outline, outline_of, polygon_moments, polygon_sdf
from granjax.shape.outline import grid_axes

ROUND = 1e-12  # relative: closed forms evaluated in float64, a few dozen operations deep


def _rot(a):
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def _box_sdf(points, half):
    q = np.abs(points) - half
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)


def _grid_points(t):
    return grid_axes(np.asarray(t.origin[0]), float(t.spacing[0]),
                     np.asarray(t.grid_shape[0])).reshape(-1, 2)


def test_square_mass_properties_phi_and_nodes():
    s = 1.5  # half side
    sq = np.array([[-s, -s], [s, -s], [s, s], [-s, s]]) @ _rot(0.3).T + [4.0, -2.0]
    t, c, angle = from_outline(sq, return_pose=True, density=2.0)
    area = 4 * s * s
    assert float(t.volume[0]) == pytest.approx(area, rel=ROUND)
    assert float(t.mass[0]) == pytest.approx(2.0 * area, rel=ROUND)
    assert float(t.inertia[0]) == pytest.approx(2.0 * area * (2 * s) ** 2 / 6, rel=ROUND)  # m a²/6
    np.testing.assert_allclose(c, [4.0, -2.0], atol=1e-12)
    # isotropic second moments: only translated, so the body square is still rotated by 0.3
    assert angle == 0.0
    pts = _grid_points(t)
    np.testing.assert_allclose(np.asarray(t.phi[0]).ravel(), _box_sdf(pts @ _rot(0.3), s), atol=1e-12)
    nodes = outline_of(t)
    assert abs(polygon_sdf(sq - [4.0, -2.0], nodes)).max() < 1e-12  # nodes lie on the outline
    assert float(t.node_weight.sum()) == pytest.approx(8 * s, rel=ROUND)  # = perimeter
    gaps = np.linalg.norm(np.roll(nodes, -1, 0) - nodes, axis=1)
    # uniform in arc length: chords equal the arc step except across a corner (shorter)
    assert gaps.max() == pytest.approx(8 * s / len(nodes), rel=1e-9)
    assert float(t.radius[0]) == pytest.approx(s * np.sqrt(2), rel=ROUND)


@pytest.mark.parametrize("n", [5, 12])
def test_affine_regular_polygon_against_closed_form(n):
    """Polygon with vertices at uniform parameter on an ellipse = affine image of a regular n-gon."""
    a, b, phi0 = 2.0, 0.7, 0.9
    th = 2 * np.pi * np.arange(n) / n
    poly = np.stack([a * np.cos(th), b * np.sin(th)], 1) @ _rot(phi0).T + [-1.0, 3.0]
    t, c, angle = from_outline(poly[::-1], return_pose=True)  # clockwise input
    area = n / 2 * a * b * np.sin(2 * np.pi / n)
    j_unit = n * np.sin(2 * np.pi / n) * (2 + np.cos(2 * np.pi / n)) / 12  # circumradius 1
    assert float(t.volume[0]) == pytest.approx(area, rel=ROUND)
    assert float(t.inertia[0] / t.density[0]) == pytest.approx(a * b * (a * a + b * b) * j_unit / 2,
                                                              rel=ROUND)
    np.testing.assert_allclose(c, [-1.0, 3.0], atol=1e-12)
    # major axis (a) back on x: the frame angle is the input rotation modulo π
    assert np.isclose(np.cos(2 * (angle - phi0)), 1.0, atol=1e-12)
    body = outline_of(t)
    _, cb, Jb = polygon_moments(body)
    assert abs(Jb[0, 1]) < 1e-3 * Jb[0, 0]  # nodes' polygon: principal axes on x, y
    assert Jb[0, 0] > Jb[1, 1]


def test_clockwise_and_repeated_point_give_the_same_template():
    th = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    poly = np.stack([np.cos(th) * (1 + 0.3 * np.cos(3 * th)), np.sin(th) * (1 + 0.3 * np.cos(3 * th))], 1)
    t1 = from_outline(poly, spacing=0.1, n_nodes=60)
    t2 = from_outline(np.vstack([poly[::-1], poly[-1:]]), spacing=0.1, n_nodes=60)
    np.testing.assert_allclose(np.asarray(t1.phi), np.asarray(t2.phi), atol=1e-12)
    assert float(t1.volume[0]) == pytest.approx(float(t2.volume[0]), rel=ROUND)


def test_spline_outline_converges_to_the_circle_at_fourth_order():
    """Periodic cubic spline through m points of a circle: area error O(m⁻⁴)."""
    errs = []
    for m in (8, 16):
        th = 2 * np.pi * np.arange(m) / m
        t = from_outline(np.stack([np.cos(th), np.sin(th)], 1), spline=True)
        errs.append(abs(float(t.volume[0]) - np.pi))
    order = np.log2(errs[0] / errs[1])
    # measured 3.8e-3 (m = 8) and 2.2e-4 (m = 16); the 4000-point sampling of the
    # spline adds only (2π/4000)² π / 6 ≈ 1.3e-6
    assert errs[1] < 3e-4
    assert order > 3.5  # cubic spline interpolation: 4th order in the point spacing (4.1 measured)


def test_default_spacing_and_node_count():
    t = from_outline(np.array([[0, 0], [4.0, 0], [4, 1], [0, 1]]))  # 4 × 1 rectangle
    # r_eq/10 = 0.113 but r_in/4 = 0.125 → r_eq/10 wins; nodes every 0.2π h
    assert float(t.spacing[0]) == pytest.approx(np.sqrt(4 / np.pi) / 10, rel=ROUND)
    assert t.n_nodes()[0] == round(10 / (0.2 * np.pi * float(t.spacing[0])))
    thin = from_outline(np.array([[0, 0], [10.0, 0], [10, 0.2], [0, 0.2]]))
    assert float(thin.spacing[0]) == pytest.approx(0.1 / 4, rel=1e-3)  # r_in/4 (shapely tol 1e-4)


@pytest.mark.parametrize("points, match", [
    (np.stack([np.cos(np.linspace(0, np.pi, 30)), np.sin(np.linspace(0, np.pi, 30))], 1), "open"),
    (np.array([[0, 0], [1, 1], [1, 0], [0, 1]]), "self-intersecting"),
    (np.array([[0, 0], [1, 1]]), "at least 3"),
    (np.array([[0, 0], [1, 1], [2, 2], [3, 3.0]]), "self-intersecting|zero area"),
    (np.array([[0, 0], [1, 0], [0.5, np.nan]]), "NaN"),
    (np.zeros((4, 3)), r"\[n, 2\]"),
])
def test_bad_outlines_raise(points, match):
    with pytest.raises(ValueError, match=match):
        from_outline(points)


def test_grid_too_coarse_raises():
    sq = np.array([[0, 0], [2.0, 0], [2, 2], [0, 2]])  # inscribed radius 1
    # limit r_in/2 = 0.5 (shapely's inscribed circle is found to 1e-4 √A, so stay just below)
    from_outline(sq, spacing=0.49)
    with pytest.raises(ValueError, match="too coarse"):
        from_outline(sq, spacing=0.55)

"""Canonical 2D grain shapes (capabilities G6) and their outlines.

`ellipse`, `rounded_polygon`, `capsule`, `superellipse` and `three_disk_clump`
each return a `GrainTemplates` (T = 1) in its body frame (centroid at the
origin, major principal axis along x); the ``*_outline`` functions give points
on the same curves, uniform in arc length. `disk` is in
`granjax.shape.templates`. Where the shape allows it the geometry is exact:

* Φ: exact signed distance everywhere — the ellipse by Eberly's bisection
  (`granjax.shape.exact.ellipse_sdf`), rounded polygon and capsule as the
  signed distance of the sharp core minus the rounding radius, the clump as
  the distance to its three boundary arcs. The superellipse has no
  closed-form distance: Φ is the exact distance to a dense polygon (4000
  points) of the true curve.
* Mass properties: closed forms (ellipse; superellipse: Dirichlet integrals)
  or Green's theorem on the exact line-and-arc boundary (rounded polygon,
  capsule, clump; Gauss–Legendre on each arc, exact to round-off).
* Nodes: uniform in arc length on the exact curve, weight = perimeter / n.
"""

from __future__ import annotations

import numpy as np
import shapely
from scipy.special import ellipe, ellipeinc, gammaln

from granjax.shape.exact import check_exponent, ellipse_sdf, positive
from granjax.shape.outline import (polygon_moments, polygon_sdf, resample_closed, segment_distance,
                                   template_2d)
from granjax.shape.templates import DEFAULT_DENSITY, GrainTemplates

__all__ = [
    "ellipse", "rounded_polygon", "capsule", "superellipse", "three_disk_clump", "ellipse_outline",
    "rounded_polygon_outline", "capsule_outline", "superellipse_outline",
    "three_disk_clump_outline",
]


def _node_count_2d(perimeter, h, n_nodes):
    """Node count: n_nodes, or perimeter / (0.2π h) (a node every ≈ 0.63 h, as from_outline)."""
    n = max(16, int(round(perimeter / (0.2 * np.pi * h)))) if n_nodes is None else int(n_nodes)
    if n < 3:
        raise ValueError(f"n_nodes must be >= 3, got {n}")
    return n


# ============================================================================ ellipse

def _ellipse_arclength_params(a, b, n):
    """Parameters t [n] of x = a cos t, y = b sin t at arc lengths k L / n (a ≥ b), and L."""
    m = 1 - (b / a) ** 2
    L = 4 * a * ellipe(m)
    s_of = lambda t: a * (ellipeinc(t - np.pi / 2, m) + ellipe(m))
    target = L * np.arange(n) / n
    tt = np.linspace(0, 2 * np.pi, 20 * n + 1)
    t = np.interp(target, s_of(tt), tt)
    for _ in range(4):  # Newton on s(t) = target; ds/dt = a √(1 − m cos² t) > 0
        t = t - (s_of(t) - target) / (a * np.sqrt(1 - m * np.cos(t) ** 2))
    return t, L


def ellipse_outline(a: float, b: float, n: int = 200) -> np.ndarray:
    """[n, 2] points on the ellipse x²/a² + y²/b² = 1, uniform in arc length, CCW from (a, 0)."""
    a, b = positive("a", a), positive("b", b)
    if a >= b:
        t, _ = _ellipse_arclength_params(a, b, n)
        return np.stack([a * np.cos(t), b * np.sin(t)], axis=1)
    t, _ = _ellipse_arclength_params(b, a, n)  # parametrise about the major axis (y)
    return np.stack([-a * np.sin(t), b * np.cos(t)], axis=1)


def ellipse(a: float, b: float, *, n_nodes: int | None = None, spacing: float | None = None,
            density: float = DEFAULT_DENSITY) -> GrainTemplates:
    """An ellipse with semi-axes a, b (length): exact Φ (Eberly), nodes uniform in arc length.

    Area πab, polar inertia m (a² + b²)/4 (closed forms); perimeter 4a E(1 − b²/a²)
    (complete elliptic integral) shared equally by the nodes. The body frame puts
    the major axis on x, so ellipse(a, b) and ellipse(b, a) are the same template.
    Default spacing min(√(ab)/10, min(a, b)/4).
    """
    a, b = positive("a", a), positive("b", b)
    a, b = max(a, b), min(a, b)
    area = np.pi * a * b
    J = np.diag([area * a * a / 4, area * b * b / 4])
    h = min(np.sqrt(a * b) / 10, b / 4) if spacing is None else spacing  # template_2d's default
    perimeter = 4 * a * ellipe(1 - (b / a) ** 2)
    n = _node_count_2d(perimeter, h, n_nodes)
    nodes = ellipse_outline(a, b, n)
    dense = ellipse_outline(a, b, 512)
    return template_2d(lambda x: ellipse_sdf(a, b, x), area, np.zeros(2), J, dense, r_in=b,
                       spacing=spacing, density=density, nodes_world=nodes,
                       node_weight=np.full(n, perimeter / n), radius=a)[0]


# ============================================================================ line-and-arc outlines

_GL_X, _GL_W = np.polynomial.legendre.leggauss(16)


class _Boundary:
    """A closed CCW boundary made of straight segments and circular arcs (exact geometry).

    pieces: list of ("seg", p0, p1) or ("arc", centre, radius, θ0, θ1) with θ1 > θ0
    (CCW, convex) — enough for rounded polygons, capsules and disk clumps.
    """

    def __init__(self, pieces):
        self.pieces = pieces
        self.lengths = np.array([np.linalg.norm(p[2] - p[1]) if p[0] == "seg" else p[2] * (p[4] - p[3])
                                 for p in pieces])

    @property
    def perimeter(self):
        return float(self.lengths.sum())

    def _point(self, piece, u):
        if piece[0] == "seg":
            return piece[1] + u[:, None] * (piece[2] - piece[1])
        _, c, r, t0, t1 = piece
        t = t0 + u * (t1 - t0)
        return c + r * np.stack([np.cos(t), np.sin(t)], axis=1)

    def sample(self, n: int, offset: float = 0.0):
        """n points uniform in arc length (ordered CCW), starting ``offset`` along the boundary."""
        s = (offset + self.perimeter * np.arange(n) / n) % self.perimeter
        starts = np.concatenate([[0.0], np.cumsum(self.lengths)])
        k = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(self.pieces) - 1)
        out = np.empty((n, 2))
        for i, piece in enumerate(self.pieces):
            sel = k == i
            if sel.any():
                out[sel] = self._point(piece, (s[sel] - starts[i]) / self.lengths[i])
        return out

    def moments(self):
        """(area, centroid [2], J [2, 2]) by Green's theorem, Gauss–Legendre on each piece.

        Arcs are split into sub-arcs of at most π/8, where 16-point Gauss–Legendre
        integrates the (trigonometric) integrands to round-off; segments exactly.
        """
        acc = np.zeros(6)  # ∫1, ∫x, ∫y, ∫x², ∫y², ∫xy over the area
        for piece in self.pieces:
            if piece[0] == "seg":
                subs = [(0.0, 1.0)]
            else:
                k = int(np.ceil((piece[4] - piece[3]) / (np.pi / 8)))
                subs = [(i / k, (i + 1) / k) for i in range(k)]
            for u0, u1 in subs:
                u = 0.5 * (u0 + u1) + 0.5 * (u1 - u0) * _GL_X
                w = 0.5 * (u1 - u0) * _GL_W
                p = self._point(piece, u)
                if piece[0] == "seg":
                    dp = np.broadcast_to(piece[2] - piece[1], p.shape)
                else:
                    _, c, r, t0, t1 = piece
                    t = t0 + u * (t1 - t0)
                    dp = r * (t1 - t0) * np.stack([-np.sin(t), np.cos(t)], axis=1)
                x, y, dx, dy = p[:, 0], p[:, 1], dp[:, 0], dp[:, 1]
                acc += np.array([
                    np.sum(w * 0.5 * (x * dy - y * dx)), np.sum(w * 0.5 * x * x * dy),
                    np.sum(w * -0.5 * y * y * dx), np.sum(w * x**3 / 3 * dy),
                    np.sum(w * -(y**3) / 3 * dx), np.sum(w * 0.5 * x * x * y * dy)])
        area = acc[0]
        c = acc[1:3] / area
        J = np.array([[acc[3], acc[5]], [acc[5], acc[4]]]) - area * np.outer(c, c)
        return area, c, J

    def distance(self, points):
        """[N] unsigned distance from points [N, 2] to the boundary."""
        points = np.asarray(points, dtype=np.float64)
        d = np.full(points.shape[0], np.inf)
        segs = [p for p in self.pieces if p[0] == "seg"]
        if segs:
            d = segment_distance(points, np.array([s[1] for s in segs]), np.array([s[2] for s in segs]))
        for piece in self.pieces:
            if piece[0] != "arc":
                continue
            _, c, r, t0, t1 = piece
            v = points - c
            ang = (np.arctan2(v[:, 1], v[:, 0]) - t0) % (2 * np.pi)
            on_arc = ang <= (t1 - t0)
            ends = c + r * np.array([[np.cos(t0), np.sin(t0)], [np.cos(t1), np.sin(t1)]])
            d_end = np.min(np.linalg.norm(points[:, None, :] - ends[None], axis=2), axis=1)
            d = np.minimum(d, np.where(on_arc, np.abs(np.linalg.norm(v, axis=1) - r), d_end))
        return d


def _rounded_convex_boundary(core, rho):
    """Boundary of a convex CCW polygon core [k ≥ 2, 2] dilated by a disk of radius rho > 0."""
    k = core.shape[0]
    pieces = []
    e = np.roll(core, -1, axis=0) - core
    normals = np.stack([e[:, 1], -e[:, 0]], axis=1) / np.linalg.norm(e, axis=1, keepdims=True)
    ang = np.arctan2(normals[:, 1], normals[:, 0])
    for i in range(k):
        t0 = ang[i - 1]
        t1 = t0 + (ang[i] - t0) % (2 * np.pi)
        if t1 - t0 < 1e-15:
            t1 = t0 + 2 * np.pi if k == 1 else t0
        if t1 > t0:
            pieces.append(("arc", core[i], rho, t0, t1))
        j = (i + 1) % k
        pieces.append(("seg", core[i] + rho * normals[i], core[j] + rho * normals[i]))
    return _Boundary(pieces)


def _regular_core(n_sides, apothem):
    """Vertices [n, 2] of a regular CCW n-gon of given apothem with its bottom side horizontal."""
    ang = -np.pi / 2 + 2 * np.pi * (np.arange(n_sides) + 0.5) / n_sides
    return apothem / np.cos(np.pi / n_sides) * np.stack([np.cos(ang), np.sin(ang)], axis=1)


def _check_polygon_args(n_sides, size, corner_radius):
    if int(n_sides) != n_sides or n_sides < 3:
        raise ValueError(f"n_sides must be an integer >= 3, got {n_sides}")
    size = positive("size", size)
    rho = float(corner_radius)
    if not (0 <= rho < size):
        raise ValueError(f"corner_radius must be in [0, size={size}), got {corner_radius}")
    return int(n_sides), size, rho


def rounded_polygon_outline(n_sides: int, size: float, corner_radius: float = 0.0,
                            n: int = 200) -> np.ndarray:
    """[n, 2] points uniform in arc length on a regular polygon with rounded corners (CCW).

    ``size`` is the apothem (centre-to-side distance; a square has side
    2·size); the corners are circular arcs of radius ``corner_radius`` tangent to
    the sides. corner_radius = 0 gives the sharp polygon (its corners included
    when n is a multiple of n_sides).
    """
    n_sides, size, rho = _check_polygon_args(n_sides, size, corner_radius)
    core = _regular_core(n_sides, size - rho)
    if rho == 0:
        return resample_closed(core, n)[0]
    return _rounded_convex_boundary(core, rho).sample(n)


def rounded_polygon(n_sides: int, size: float, corner_radius: float = 0.0, *,
                    n_nodes: int | None = None, spacing: float | None = None,
                    density: float = DEFAULT_DENSITY) -> GrainTemplates:
    """A regular n-gon of apothem ``size`` with corners rounded to ``corner_radius``.

    Φ = (exact signed distance of the sharp core polygon of apothem size − ρ) − ρ,
    exact for a convex core. Area and inertia exact (Green's theorem on the
    line-and-arc boundary; shoelace for ρ = 0). A square of half-side s is
    ``rounded_polygon(4, s)``. Default spacing min(r_eq/10, size/4).
    """
    n_sides, size, rho = _check_polygon_args(n_sides, size, corner_radius)
    core = _regular_core(n_sides, size - rho)
    radius = (size - rho) / np.cos(np.pi / n_sides) + rho
    if rho == 0:
        area, c, J = polygon_moments(core)
        return template_2d(lambda x: polygon_sdf(core, x), area, c, J, core, r_in=size,
                           spacing=spacing, n_nodes=n_nodes, density=density, radius=radius)[0]
    bnd = _rounded_convex_boundary(core, rho)
    area, c, J = bnd.moments()
    h = min(np.sqrt(area / np.pi) / 10, size / 4) if spacing is None else spacing
    n = _node_count_2d(bnd.perimeter, h, n_nodes)
    return template_2d(lambda x: polygon_sdf(core, x) - rho, area, c, J,
                       bnd.sample(max(512, 8 * n_sides)), r_in=size, spacing=spacing,
                       density=density, nodes_world=bnd.sample(n),
                       node_weight=np.full(n, bnd.perimeter / n), radius=radius)[0]


def _capsule_boundary(length, radius):
    return _rounded_convex_boundary(np.array([[-length / 2, 0.0], [length / 2, 0.0]]), radius)


def capsule_outline(length: float, radius: float, n: int = 200) -> np.ndarray:
    """[n, 2] points uniform in arc length on a capsule: segment of ``length`` along x dilated by ``radius``."""
    length, radius = positive("length", length), positive("radius", radius)
    return _capsule_boundary(length, radius).sample(n)


def capsule(length: float, radius: float, *, n_nodes: int | None = None,
            spacing: float | None = None, density: float = DEFAULT_DENSITY) -> GrainTemplates:
    """A capsule (rectangle with semicircular caps): a segment of ``length`` dilated by ``radius``.

    Total length ``length + 2 radius``, width ``2 radius``. Φ = distance to the
    segment − radius (exact). Area 2 r L + π r², inertia from Green's theorem
    (exact). Default spacing min(r_eq/10, radius/4).
    """
    length, radius = positive("length", length), positive("radius", radius)
    bnd = _capsule_boundary(length, radius)
    area, c, J = bnd.moments()
    a, b = np.array([[-length / 2, 0.0]]), np.array([[length / 2, 0.0]])
    h = min(np.sqrt(area / np.pi) / 10, radius / 4) if spacing is None else spacing
    n = _node_count_2d(bnd.perimeter, h, n_nodes)
    return template_2d(lambda x: segment_distance(x, a, b) - radius, area, c, J, bnd.sample(512),
                       r_in=radius, spacing=spacing, density=density, nodes_world=bnd.sample(n),
                       node_weight=np.full(n, bnd.perimeter / n), radius=length / 2 + radius)[0]


def _three_disk_boundary(radius, offset):
    alphas = np.pi / 2 + 2 * np.pi * np.arange(3) / 3
    centres = offset * np.stack([np.cos(alphas), np.sin(alphas)], axis=1)

    def outer_meet(i, j):
        m = 0.5 * (centres[i] + centres[j])
        half = np.sqrt(radius**2 - np.sum((centres[i] - centres[j]) ** 2) / 4)
        return m + half * m / np.linalg.norm(m)

    pieces = []
    for i in range(3):
        p_start, p_end = outer_meet(i, (i - 1) % 3), outer_meet(i, (i + 1) % 3)
        t0 = np.arctan2(*(p_start - centres[i])[::-1])
        t1 = t0 + (np.arctan2(*(p_end - centres[i])[::-1]) - t0) % (2 * np.pi)
        pieces.append(("arc", centres[i], radius, t0, t1))
    return _Boundary(pieces), centres


def _check_clump(radius, offset):
    radius = positive("radius", radius)
    offset = 0.8 * radius if offset is None else float(offset)
    if not (0 < offset < radius):
        raise ValueError(f"offset (centre-to-disk-centre distance) must be in (0, radius={radius}) "
                         f"so the disks overlap and cover the centre, got {offset}")
    return radius, offset


def three_disk_clump_outline(radius: float, offset: float | None = None, n: int = 200) -> np.ndarray:
    """[n, 2] points uniform in arc length on the union of three disks (see `three_disk_clump`)."""
    radius, offset = _check_clump(radius, offset)
    return _three_disk_boundary(radius, offset)[0].sample(n)


def three_disk_clump(radius: float, offset: float | None = None, *, n_nodes: int | None = None,
                     spacing: float | None = None, density: float = DEFAULT_DENSITY) -> GrainTemplates:
    """A non-convex clump: the union of three disks of ``radius`` whose centres are ``offset``
    from the clump centre at 90°, 210°, 330° (default offset 0.8·radius, convexity 0.955;
    0 < offset < radius).

    The boundary is three circular arcs: Φ is the exact distance to them, signed
    by exact membership in the union; area and inertia by Green's theorem on the
    arcs (exact). The 3-fold symmetry makes the second-moment tensor isotropic,
    so the body frame is the input frame.
    """
    radius, offset = _check_clump(radius, offset)
    bnd, centres = _three_disk_boundary(radius, offset)
    area, c, J = bnd.moments()

    def sdf(x):
        inside = np.min(np.linalg.norm(x[:, None, :] - centres[None], axis=2), axis=1) < radius
        d = bnd.distance(x)
        return np.where(inside, -d, d)

    dense = bnd.sample(2048)
    r_in = shapely.maximum_inscribed_circle(shapely.Polygon(dense), tolerance=1e-4 * radius).length
    h = min(np.sqrt(area / np.pi) / 10, r_in / 4) if spacing is None else spacing
    n = _node_count_2d(bnd.perimeter, h, n_nodes)
    return template_2d(sdf, area, c, J, dense, r_in=r_in, spacing=spacing, density=density,
                       nodes_world=bnd.sample(n), node_weight=np.full(n, bnd.perimeter / n),
                       radius=offset + radius)[0]


# ============================================================================ superellipse

def superellipse_outline(a: float, b: float, exponent: float, n: int = 200) -> np.ndarray:
    """[n, 2] points on |x/a|^p + |y/b|^p = 1, uniform in arc length (to O(1/4000²)), CCW."""
    a, b, p = positive("a", a), positive("b", b), check_exponent(exponent)
    t = np.linspace(0, 2 * np.pi, 40000, endpoint=False)
    c, s = np.cos(t), np.sin(t)
    dense = np.stack([a * np.sign(c) * np.abs(c) ** (2 / p), b * np.sign(s) * np.abs(s) ** (2 / p)], 1)
    return resample_closed(dense, n)[0]


def _dirichlet2(p, alpha, beta):
    """∫∫ x^α y^β over the first-quadrant unit superellipse |x|^p + |y|^p ≤ 1 (Dirichlet)."""
    return np.exp(gammaln((alpha + 1) / p) + gammaln((beta + 1) / p)
                  - gammaln((alpha + beta + 2) / p + 1)) / p**2


def superellipse(a: float, b: float, exponent: float = 4.0, *, n_nodes: int | None = None,
                 spacing: float | None = None, density: float = DEFAULT_DENSITY) -> GrainTemplates:
    """A superellipse |x/a|^p + |y/b|^p ≤ 1 (p ≥ 1; p = 2 ellipse, p → ∞ rectangle).

    Area 4ab Γ(1+1/p)²/Γ(1+2/p) and polar inertia from Dirichlet's integral
    (closed forms, stored as the template's mass properties); Φ is the exact
    signed distance to a 4000-point arc-length-uniform polygon of the curve,
    whose area differs from the closed form by O(4000⁻²).
    """
    a, b, p = positive("a", a), positive("b", b), check_exponent(exponent)
    poly = superellipse_outline(a, b, p, 4000)
    area = 4 * a * b * _dirichlet2(p, 0, 0)
    J = np.diag([4 * a**3 * b * _dirichlet2(p, 2, 0), 4 * a * b**3 * _dirichlet2(p, 0, 2)])
    h_probe = min(np.sqrt(area / np.pi) / 10, min(a, b) / 4) if spacing is None else spacing
    perimeter = np.sum(np.linalg.norm(np.roll(poly, -1, 0) - poly, axis=1))
    n = _node_count_2d(perimeter, h_probe, n_nodes)
    nodes, weights = resample_closed(poly, n)
    return template_2d(lambda x: polygon_sdf(poly, x), area, np.zeros(2), J, poly,
                       r_in=min(a, b), spacing=spacing, density=density, nodes_world=nodes,
                       node_weight=weights, radius=float(np.max(np.linalg.norm(poly, axis=1))))[0]

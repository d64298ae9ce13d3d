"""Canonical grain shapes (capabilities G6) and plain outline generators.

2D: `disk`, `ellipse`, `rounded_polygon`, `capsule`, `superellipse`,
`three_disk_clump`; 3D: `sphere`, `ellipsoid`, `rounded_box`, `superquadric`.
Each returns a `GrainTemplates` (T = 1) in its body frame (centroid at the
origin, major principal axis along x). Where the task allows it the geometry is
exact:

* Φ: exact signed distance everywhere it has a closed form or a robust exact
  algorithm — ellipse/ellipsoid by Eberly's bisection on the distance equation
  (converges to round-off; not the algebraic approximation), rounded polygon /
  capsule / rounded box as the signed distance of the sharp core minus the
  rounding radius, the clump as the distance to its three boundary arcs. The
  superellipse and superquadric have no closed-form distance: Φ is the exact
  distance to a dense polygon (4000 points) / fine mesh of the true surface.
* Mass properties: closed forms (ellipse, ellipsoid, superellipse,
  superquadric: Dirichlet integrals; rounded box: decomposition into box, slabs,
  quarter-cylinders and ball octants) or Green's theorem on the exact
  line-and-arc boundary (rounded polygon, capsule, clump; Gauss–Legendre on
  each arc, exact to round-off).
* Nodes: uniform in arc length on the exact curve (2D, weight = perimeter / n);
  3D nodes lie on the exact surface with area weights summing to the exact
  surface area.

`disk` and `sphere` live in `granjax.shape.templates` and are re-exported here.
"""

from __future__ import annotations

import numpy as np
import shapely
from scipy.special import ellipe, ellipeinc, ellipkinc, gammaln

from granjax.shape.mesh import _MeshDistance, face_areas, icosphere, surface_nodes
from granjax.shape.mesh import default_n_nodes, template_3d, validate_mesh
from granjax.shape.outline import (polygon_moments, polygon_sdf, resample_closed, segment_distance,
                                   template_2d)
from granjax.shape.templates import DEFAULT_DENSITY, GrainTemplates, disk, fibonacci_sphere, sphere

__all__ = [
    "disk", "ellipse", "rounded_polygon", "capsule", "superellipse", "three_disk_clump",
    "sphere", "ellipsoid", "rounded_box", "superquadric", "ellipse_outline",
    "rounded_polygon_outline", "capsule_outline", "superellipse_outline",
    "three_disk_clump_outline", "ellipse_sdf", "ellipsoid_sdf",
]


def _node_count_2d(perimeter, h, n_nodes):
    """Node count: n_nodes, or perimeter / (0.2π h) (a node every ≈ 0.63 h, as from_outline)."""
    n = max(16, int(round(perimeter / (0.2 * np.pi * h)))) if n_nodes is None else int(n_nodes)
    if n < 3:
        raise ValueError(f"n_nodes must be >= 3, got {n}")
    return n


def _positive(name, v):
    v = float(v)
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {v}")
    return v


# ============================================================================ ellipse / ellipsoid

_BISECT = 160  # bisection steps: the bracket shrinks by 2^-160, far below float64 round-off


def _robust_length(*xs):
    m = np.max(np.abs(np.stack(xs)), axis=0)
    safe = np.where(m > 0, m, 1.0)
    return m * np.sqrt(sum((x / safe) ** 2 for x in xs))


def _root2(r0, z0, z1, g):
    n0 = r0 * z0
    s0, s1 = z1 - 1, np.where(g < 0, 0.0, _robust_length(n0, z1) - 1)
    for _ in range(_BISECT):
        s = 0.5 * (s0 + s1)
        gs = (n0 / (s + r0)) ** 2 + (z1 / (s + 1)) ** 2 - 1
        s0, s1 = np.where(gs > 0, s, s0), np.where(gs > 0, s1, s)
    return 0.5 * (s0 + s1)


def _ellipse_closest(e0, e1, y0, y1):
    """Closest point (x0, x1) on the ellipse (e0 ≥ e1 > 0) to points y0, y1 ≥ 0 (Eberly 2011)."""
    y0, y1 = np.asarray(y0, dtype=np.float64), np.asarray(y1, dtype=np.float64)
    x0, x1 = np.empty_like(y0), np.empty_like(y1)
    gen = (y1 > 0) & (y0 > 0)
    if gen.any():
        z0, z1 = y0[gen] / e0, y1[gen] / e1
        g = z0 * z0 + z1 * z1 - 1
        r0 = (e0 / e1) ** 2
        sb = _root2(r0, z0, z1, g)
        x0[gen] = np.where(g == 0, y0[gen], r0 * y0[gen] / (sb + r0))
        x1[gen] = np.where(g == 0, y1[gen], y1[gen] / (sb + 1))
    on_minor = (y1 > 0) & ~(y0 > 0)
    x0[on_minor], x1[on_minor] = 0.0, e1
    on_major = ~(y1 > 0)
    if on_major.any():
        numer, denom = e0 * y0[on_major], e0 * e0 - e1 * e1
        ok = numer < denom
        xde = np.where(ok, numer / np.where(denom > 0, denom, 1.0), 1.0)
        x0[on_major] = np.where(ok, e0 * xde, e0)
        x1[on_major] = np.where(ok, e1 * np.sqrt(np.clip(1 - xde * xde, 0, None)), 0.0)
    return x0, x1


def ellipse_sdf(a: float, b: float, points) -> np.ndarray:
    """Exact signed distance [N] from points [N, 2] to the ellipse x²/a² + y²/b² = 1 (negative inside).

    Eberly, "Distance from a point to an ellipse, an ellipsoid, or a
    hyperellipsoid" (2011): the closest point from a bisection on the
    monotone root function, robust for all points including the axes.
    """
    p = np.asarray(points, dtype=np.float64)
    swap = a < b
    e = (b, a) if swap else (a, b)
    y = np.abs(p[:, ::-1] if swap else p)
    x0, x1 = _ellipse_closest(e[0], e[1], y[:, 0], y[:, 1])
    d = np.hypot(x0 - y[:, 0], x1 - y[:, 1])
    inside = (y[:, 0] / e[0]) ** 2 + (y[:, 1] / e[1]) ** 2 < 1
    return np.where(inside, -d, d)


def _root3(r0, r1, z0, z1, z2, g):
    n0, n1 = r0 * z0, r1 * z1
    s0, s1 = z2 - 1, np.where(g < 0, 0.0, _robust_length(n0, n1, z2) - 1)
    for _ in range(_BISECT):
        s = 0.5 * (s0 + s1)
        gs = (n0 / (s + r0)) ** 2 + (n1 / (s + r1)) ** 2 + (z2 / (s + 1)) ** 2 - 1
        s0, s1 = np.where(gs > 0, s, s0), np.where(gs > 0, s1, s)
    return 0.5 * (s0 + s1)


def ellipsoid_sdf(a: float, b: float, c: float, points) -> np.ndarray:
    """Exact signed distance [N] from points [N, 3] to the ellipsoid with semi-axes a, b, c (along x, y, z).

    Eberly (2011) bisection, with the 2D sub-problems for points on the
    coordinate planes; negative inside.
    """
    p = np.asarray(points, dtype=np.float64)
    ax = np.array([a, b, c], dtype=np.float64)
    perm = np.argsort(-ax, kind="stable")
    e0, e1, e2 = ax[perm]
    y = np.abs(p[:, perm])
    y0, y1, y2 = y[:, 0], y[:, 1], y[:, 2]
    x = np.zeros_like(y)
    gen = (y0 > 0) & (y1 > 0) & (y2 > 0)
    if gen.any():
        z0, z1, z2 = y0[gen] / e0, y1[gen] / e1, y2[gen] / e2
        g = z0 * z0 + z1 * z1 + z2 * z2 - 1
        r0, r1 = (e0 / e2) ** 2, (e1 / e2) ** 2
        sb = _root3(r0, r1, z0, z1, z2, g)
        x[gen, 0] = np.where(g == 0, y0[gen], r0 * y0[gen] / (sb + r0))
        x[gen, 1] = np.where(g == 0, y1[gen], r1 * y1[gen] / (sb + r1))
        x[gen, 2] = np.where(g == 0, y2[gen], y2[gen] / (sb + 1))
    # y2 > 0 with y0 == 0 or y1 == 0: the closest point is in that coordinate plane
    m = (y2 > 0) & (y1 > 0) & ~(y0 > 0)
    x[m, 1], x[m, 2] = _ellipse_closest(e1, e2, y1[m], y2[m])
    m = (y2 > 0) & ~(y1 > 0) & (y0 > 0)
    x[m, 0], x[m, 2] = _ellipse_closest(e0, e2, y0[m], y2[m])
    m = (y2 > 0) & ~(y1 > 0) & ~(y0 > 0)
    x[m, 2] = e2
    # y2 == 0: either the closest point leaves the plane (inside, near the xy-plane) or not
    m = ~(y2 > 0)
    if m.any():
        d0, d1 = e0 * e0 - e2 * e2, e1 * e1 - e2 * e2
        n0, n1 = e0 * y0[m], e1 * y1[m]
        with np.errstate(divide="ignore", invalid="ignore"):
            xd0 = np.where(d0 > 0, n0 / d0, np.inf)
            xd1 = np.where(d1 > 0, n1 / d1, np.inf)
        discr = 1 - xd0**2 - xd1**2
        off = (n0 < d0) & (n1 < d1) & (discr > 0)
        q0, q1 = _ellipse_closest(e0, e1, y0[m], y1[m])
        x[m, 0] = np.where(off, e0 * np.where(off, xd0, 0), q0)
        x[m, 1] = np.where(off, e1 * np.where(off, xd1, 0), q1)
        x[m, 2] = np.where(off, e2 * np.sqrt(np.where(off, discr, 0)), 0.0)
    d = np.linalg.norm(x - y, axis=1)
    inside = np.sum((y / np.array([e0, e1, e2])) ** 2, axis=1) < 1
    return np.where(inside, -d, d)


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
    a, b = _positive("a", a), _positive("b", b)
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
    a, b = _positive("a", a), _positive("b", b)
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
    size = _positive("size", size)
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
    length, radius = _positive("length", length), _positive("radius", radius)
    return _capsule_boundary(length, radius).sample(n)


def capsule(length: float, radius: float, *, n_nodes: int | None = None,
            spacing: float | None = None, density: float = DEFAULT_DENSITY) -> GrainTemplates:
    """A capsule (rectangle with semicircular caps): a segment of ``length`` dilated by ``radius``.

    Total length ``length + 2 radius``, width ``2 radius``. Φ = distance to the
    segment − radius (exact). Area 2 r L + π r², inertia from Green's theorem
    (exact). Default spacing min(r_eq/10, radius/4).
    """
    length, radius = _positive("length", length), _positive("radius", radius)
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
    radius = _positive("radius", radius)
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

def _check_exponent(p):
    p = float(p)
    if not np.isfinite(p) or p < 1:
        raise ValueError(f"exponent must be >= 1 (convex superellipse/superquadric), got {p}")
    return p


def superellipse_outline(a: float, b: float, exponent: float, n: int = 200) -> np.ndarray:
    """[n, 2] points on |x/a|^p + |y/b|^p = 1, uniform in arc length (to O(1/4000²)), CCW."""
    a, b, p = _positive("a", a), _positive("b", b), _check_exponent(exponent)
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
    a, b, p = _positive("a", a), _positive("b", b), _check_exponent(exponent)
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


# ============================================================================ 3D shapes

def _ellipsoid_area(a, b, c):
    """Exact surface area of an ellipsoid (Legendre's form with incomplete elliptic integrals)."""
    a, b, c = sorted((a, b, c), reverse=True)
    if a - c <= 1e-14 * a:
        return 4 * np.pi * a * a
    phi = np.arccos(c / a)
    m = (a * a * (b * b - c * c)) / (b * b * (a * a - c * c))
    s = np.sin(phi)
    return 2 * np.pi * c * c + 2 * np.pi * a * b / s * (ellipeinc(phi, m) * s * s
                                                        + ellipkinc(phi, m) * np.cos(phi) ** 2)


def ellipsoid(a: float, b: float, c: float, *, n_nodes: int | None = None,
              spacing: float | None = None, density: float = DEFAULT_DENSITY) -> GrainTemplates:
    """An ellipsoid with semi-axes a, b, c: exact Φ (Eberly), closed-form mass properties.

    Volume (4/3)πabc, principal moments m(b²+c²)/5, m(a²+c²)/5, m(a²+b²)/5 for
    the axes sorted so body x is the longest. Nodes: a Fibonacci lattice on the
    unit sphere mapped onto the ellipsoid, weighted by the mapped area element
    abc |(u/a, v/b, w/c)| (4π/n) and scaled so they sum to the exact surface
    area (Legendre's elliptic-integral formula). Default spacing r_eq/10
    (lowered to c/4 for flat ellipsoids); default node count as `from_mesh`.
    """
    ax = np.sort([_positive("a", a), _positive("b", b), _positive("c", c)])[::-1]
    A, B, C = ax
    vol = 4 / 3 * np.pi * A * B * C
    J = vol / 5 * np.diag(ax**2)
    S = _ellipsoid_area(A, B, C)
    r_eq = (A * B * C) ** (1 / 3)
    h = min(r_eq / 10, C / 4) if spacing is None else float(spacing)
    n = default_n_nodes(S, h) if n_nodes is None else int(n_nodes)
    if n < 4:
        raise ValueError(f"n_nodes must be >= 4, got {n}")
    u = fibonacci_sphere(n)
    nodes = u * ax
    w = np.prod(ax) * np.linalg.norm(u / ax, axis=1)
    w *= S / w.sum()
    extremes = np.vstack([np.diag(ax), -np.diag(ax)])
    return template_3d(lambda x: ellipsoid_sdf(A, B, C, x), vol, np.zeros(3), J,
                       np.vstack([nodes, extremes]), nodes, w,
                       spacing=h, density=density, radius=A, r_in=C)[0]


def _box_moments(half, rho):
    """Exact volume and diagonal second moments ∫ x_k² dV of a box of half-extents ``half``
    (outer) with edges and corners rounded to radius rho (core box dilated by a ball)."""
    E = np.asarray(half, dtype=np.float64) - rho
    # moments (∫1, ∫u, ∫u²) of the positive orthant of a k-ball of radius rho, per axis in it
    orth = {0: (1.0, 0.0, 0.0), 1: (rho, rho**2 / 2, rho**3 / 3),
            2: (np.pi * rho**2 / 4, rho**3 / 3, np.pi * rho**4 / 16),
            3: (np.pi * rho**3 / 6, np.pi * rho**4 / 16, np.pi * rho**5 / 30)}
    vol, m2 = 0.0, np.zeros(3)
    for mask in range(8):  # which coordinates lie beyond the core (first octant)
        out = [(mask >> k) & 1 for k in range(3)]
        k = sum(out)
        V0, M1, M2 = orth[k]
        inner = [E[i] for i in range(3) if not out[i]]
        vol += V0 * np.prod(inner)
        for i in range(3):
            others = np.prod([E[j] for j in range(3) if j != i and not out[j]])
            if out[i]:
                m2[i] += others * (E[i] ** 2 * V0 + 2 * E[i] * M1 + M2)
            else:
                m2[i] += others * V0 * E[i] ** 3 / 3
    return 8 * vol, 8 * m2


def _box_surface_nodes(half, rho, n_target):
    """Nodes on a rounded box surface with area weights (sum = exact area), ≈ n_target of them."""
    E = np.asarray(half, dtype=np.float64) - rho
    # faces + edge quarter-cylinders (π ρ E_i each, 4 per axis) + corner ball octants
    area = (8 * (E[0] * E[1] + E[1] * E[2] + E[0] * E[2]) + 4 * np.pi * rho * E.sum()
            + 4 * np.pi * rho**2)
    cell = np.sqrt(area / n_target)
    pts, wts = [], []
    for i in range(3):  # faces normal to axis i
        j, k = [a for a in range(3) if a != i]
        nj, nk = max(1, int(np.ceil(2 * E[j] / cell))), max(1, int(np.ceil(2 * E[k] / cell)))
        uj = -E[j] + (np.arange(nj) + 0.5) * 2 * E[j] / nj
        uk = -E[k] + (np.arange(nk) + 0.5) * 2 * E[k] / nk
        gj, gk = np.meshgrid(uj, uk, indexing="ij")
        for s in (-1, 1):
            p = np.zeros((gj.size, 3))
            p[:, i], p[:, j], p[:, k] = s * (E[i] + rho), gj.ravel(), gk.ravel()
            pts.append(p)
            wts.append(np.full(gj.size, 4 * E[j] * E[k] / gj.size))
    if rho > 0:
        for i in range(3):  # quarter-cylinders along axis i
            j, k = [a for a in range(3) if a != i]
            ni = max(1, int(np.ceil(2 * E[i] / cell)))
            nt = max(1, int(np.ceil(0.5 * np.pi * rho / cell)))
            ui = -E[i] + (np.arange(ni) + 0.5) * 2 * E[i] / ni
            th = (np.arange(nt) + 0.5) * 0.5 * np.pi / nt
            gi, gt = np.meshgrid(ui, th, indexing="ij")
            for sj in (-1, 1):
                for sk in (-1, 1):
                    p = np.zeros((gi.size, 3))
                    p[:, i] = gi.ravel()
                    p[:, j] = sj * (E[j] + rho * np.cos(gt.ravel()))
                    p[:, k] = sk * (E[k] + rho * np.sin(gt.ravel()))
                    pts.append(p)
                    wts.append(np.full(gi.size, np.pi * rho * E[i] / gi.size))
        nb = max(8, int(np.ceil(4 * np.pi * rho**2 / cell**2)))
        u = fibonacci_sphere(8 * max(1, nb // 8))
        for signs in np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).T.reshape(-1, 3):
            sel = np.all(u * signs > 0, axis=1)
            pts.append(signs * E + rho * u[sel])
            wts.append(np.full(sel.sum(), 0.5 * np.pi * rho**2 / sel.sum()))
    return np.concatenate(pts), np.concatenate(wts), area


def rounded_box(half_extents, corner_radius: float = 0.0, *, n_nodes: int | None = None,
                spacing: float | None = None, density: float = DEFAULT_DENSITY) -> GrainTemplates:
    """A box of ``half_extents`` [3] (outer) with edges and corners rounded to ``corner_radius``.

    Φ = (exact box signed distance of the core, half-extents − ρ) − ρ, exact.
    Volume and principal inertia in closed form (core box, face slabs, edge
    quarter-cylinders, corner ball octants). Nodes on a cell-centred grid on
    each face, strip and corner piece, weights = piece area / count (sum = exact
    area). ρ = 0 is the sharp box.
    """
    half = np.asarray(half_extents, dtype=np.float64)
    if half.shape != (3,) or not np.all(np.isfinite(half)) or np.any(half <= 0):
        raise ValueError(f"half_extents must be 3 positive numbers, got {half_extents}")
    rho = float(corner_radius)
    if not (0 <= rho < half.min()):
        raise ValueError(f"corner_radius must be in [0, min half-extent={half.min()}), got {corner_radius}")
    half = np.sort(half)[::-1]
    vol, m2 = _box_moments(half, rho)
    E = half - rho

    def sdf(x):
        q = np.abs(x) - E
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0) - rho

    r_eq = (3 * vol / (4 * np.pi)) ** (1 / 3)
    h = min(r_eq / 10, half[2] / 4) if spacing is None else float(spacing)
    area_guess = 8 * (half[0] * half[1] + half[1] * half[2] + half[0] * half[2])
    n = default_n_nodes(area_guess, h) if n_nodes is None else int(n_nodes)
    if n < 8:
        raise ValueError(f"n_nodes must be >= 8, got {n}")
    nodes, w, _ = _box_surface_nodes(half, rho, n)
    corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).T.reshape(-1, 3) * half
    return template_3d(sdf, vol, np.zeros(3), np.diag(m2), np.vstack([corners, nodes]), nodes, w,
                       spacing=h, density=density, radius=float(np.linalg.norm(E) + rho),
                       r_in=half[2])[0]


def _dirichlet3(p, alpha):
    """∫ x^α over the positive octant of the unit superquadric Σ|x_i|^p ≤ 1 (Dirichlet)."""
    return np.exp(gammaln((alpha + 1) / p) + 2 * gammaln(1 / p) - gammaln((alpha + 3) / p + 1)) / p**3


def superquadric(a: float, b: float, c: float, exponent: float = 4.0, *, level: int = 5,
                 n_nodes: int | None = None, spacing: float | None = None,
                 density: float = DEFAULT_DENSITY) -> GrainTemplates:
    """A superquadric |x/a|^p + |y/b|^p + |z/c|^p ≤ 1 (p ≥ 1; p = 2 ellipsoid, p → ∞ box).

    Volume 8abc Γ(1+1/p)³/Γ(1+3/p) and principal moments from Dirichlet's
    integral (closed forms, stored). Φ is the exact signed distance to a mesh of
    the surface: an icosphere of ``level`` subdivisions (20·4^level faces,
    radially projected), so Φ carries the mesh's O(edge²·curvature) error.
    """
    ax = np.array([_positive("a", a), _positive("b", b), _positive("c", c)])
    p = _check_exponent(exponent)
    ax = np.sort(ax)[::-1]
    V, F = icosphere(int(level))
    r = np.sum(np.abs(V / ax) ** p, axis=1) ** (-1 / p)
    V = V * r[:, None]
    V, F = validate_mesh(V, F)
    vol = 8 * np.prod(ax) * _dirichlet3(p, 0)
    m2 = 8 * np.prod(ax) * ax**2 * _dirichlet3(p, 2)
    area = float(face_areas(V, F).sum())
    r_eq = (3 * vol / (4 * np.pi)) ** (1 / 3)
    h = min(r_eq / 10, ax[2] / 4) if spacing is None else float(spacing)
    n = default_n_nodes(area, h) if n_nodes is None else int(n_nodes)
    nodes, w = surface_nodes(V, F, n)
    return template_3d(_MeshDistance(V, F), vol, np.zeros(3), np.diag(m2), V, nodes, w,
                       spacing=h, density=density, r_in=ax[2])[0]

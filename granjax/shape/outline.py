"""2D grains from closed outlines: exact polygon geometry → `GrainTemplates` (capabilities G1).

An outline is an ``[n, 2]`` array of points along a closed curve, taken as a
polygon (or, with ``spline=True``, as the periodic cubic spline through them).
Everything the template stores is exact for that polygon:

* Φ at every grid point is the exact signed distance to the polygon (minimum
  over its edges of the point–segment distance; the sign from shapely's exact
  point-in-polygon predicate), negative inside (§2.2, fig 5.2).
* Area, centroid and area second moments come from Green's theorem on the
  polygon (the shoelace formulas), so the polar inertia is exact.
* Body frame: centroid at the origin, the major principal axis of the area
  second-moment tensor ∫ x xᵀ dA along x (G1). Shapes with an isotropic
  tensor (disk, square, regular polygons) are only translated.
* Nodes are spaced uniformly in arc length along the polygon, ordered
  counter-clockwise; each carries the boundary length it represents, so the
  node weights sum to the perimeter (forces independent of node count).

Grid and node defaults (the task left them open; chosen here):

* ``spacing`` h = min(r_eq / 10, r_in / 4), r_eq = √(A/π) the equivalent
  radius, r_in the radius of the largest inscribed circle. r_eq / 10 is YADE's
  R1 resolution (the default of `disk`); the r_in bound keeps at least 8 cells
  across the thinnest part of an elongated grain.
* A grid with fewer than 4 cells across the inscribed diameter (h > r_in / 2)
  is refused as too coarse.
* ``n_nodes`` = perimeter / (0.2π h), i.e. a node every ≈ 0.63 h (100 nodes for
  a disk at h = r/10, as `disk` has).
"""

from __future__ import annotations

import numpy as np
import shapely

from granjax.shape.templates import (DEFAULT_DENSITY, MAX_GRID_POINTS, GrainTemplates, check_grid_size,
                                     make_template)

_SDF_CHUNK = 2_000_000  # point–segment pairs per chunk: bounds memory to ~100 MB
OPEN_GAP_RATIO = 10.0
"""An outline whose closing gap (last → first point) exceeds this many median edge
lengths is taken as open, unless the first point is repeated at the end."""


# ----------------------------------------------------------------------------- polygons

def as_polygon(points, *, name: str = "outline") -> np.ndarray:
    """Validate a closed outline and return it as a counter-clockwise polygon [n, 2].

    Drops a repeated closing point and consecutive duplicates. Raises
    `ValueError` for: wrong shape, NaN/Inf, fewer than 3 distinct points, an
    open outline (see `OPEN_GAP_RATIO`), self-intersection (shapely's exact
    `is_simple` predicate), zero area.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"{name} must be an [n, 2] array of points, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} contains NaN or Inf")
    explicitly_closed = p.shape[0] >= 2 and np.array_equal(p[0], p[-1])
    if explicitly_closed:
        p = p[:-1]
    keep = np.ones(p.shape[0], dtype=bool)
    keep[1:] = np.any(p[1:] != p[:-1], axis=1)
    p = p[keep]
    if p.shape[0] >= 2 and np.array_equal(p[0], p[-1]):
        p = p[:-1]
    if p.shape[0] < 3:
        raise ValueError(f"{name} needs at least 3 distinct points, got {p.shape[0]}")
    edges = np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)
    if not explicitly_closed:
        gap, median = edges[-1], np.median(edges[:-1])
        if gap > OPEN_GAP_RATIO * median:
            raise ValueError(
                f"{name} looks open: the gap from the last to the first point is {gap:.4g}, "
                f"{gap / median:.1f}x the median edge length (limit {OPEN_GAP_RATIO:g}x); "
                "close it by repeating the first point at the end if the long edge is intended")
    if not shapely.LinearRing(p).is_simple:
        raise ValueError(f"{name} is self-intersecting (its edges cross or touch)")
    area = _signed_area(p)
    scale = np.ptp(p, axis=0).max()
    if abs(area) <= 1e-12 * scale**2:
        raise ValueError(f"{name} encloses zero area (collinear or degenerate points)")
    return p if area > 0 else p[::-1].copy()


def _signed_area(p):
    q = np.roll(p, -1, axis=0)
    return 0.5 * np.sum(p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1])


def polygon_moments(polygon):
    """Exact area, centroid and central second-moment tensor of a simple polygon.

    Args:
      polygon: [n, 2] vertices (either orientation; the result is for the
        enclosed region).
    Returns:
      (area, centroid [2], J [2, 2]) with J = ∫ (x − c)(x − c)ᵀ dA (length⁴);
      the polar moment of inertia per unit density is trace(J).
    Green's theorem on each edge (the shoelace formulas, e.g. Steger 1996).
    """
    p = np.asarray(polygon, dtype=np.float64)
    shift = p.mean(axis=0)  # moments about a nearby point, for round-off
    p = p - shift
    q = np.roll(p, -1, axis=0)
    x0, y0, x1, y1 = p[:, 0], p[:, 1], q[:, 0], q[:, 1]
    cr = x0 * y1 - x1 * y0
    area = 0.5 * cr.sum()
    cx = ((x0 + x1) * cr).sum() / (6 * area)
    cy = ((y0 + y1) * cr).sum() / (6 * area)
    ixx = ((x0 * x0 + x0 * x1 + x1 * x1) * cr).sum() / 12  # ∫ x² dA
    iyy = ((y0 * y0 + y0 * y1 + y1 * y1) * cr).sum() / 12  # ∫ y² dA
    ixy = ((x0 * y1 + 2 * x0 * y0 + 2 * x1 * y1 + x1 * y0) * cr).sum() / 24
    s = np.sign(area)
    area = abs(area)
    c = np.array([cx, cy])
    J = s * np.array([[ixx, ixy], [ixy, iyy]]) - area * np.outer(c, c)
    return area, c + shift, J


def segment_distance(points, a, b):
    """[N] unsigned distance from points [N, 2|3] to the nearest of segments a→b [S, 2|3]."""
    points = np.asarray(points, dtype=np.float64)
    ab = b - a
    ab2 = np.maximum(np.sum(ab * ab, axis=1), np.finfo(np.float64).tiny)
    out = np.empty(points.shape[0])
    step = max(1, _SDF_CHUNK // max(1, a.shape[0]))
    for s in range(0, points.shape[0], step):
        p = points[s:s + step, None, :]
        t = np.clip(np.sum((p - a) * ab, axis=-1) / ab2, 0.0, 1.0)
        d = p - a - t[..., None] * ab
        out[s:s + step] = np.sqrt(np.min(np.sum(d * d, axis=-1), axis=1))
    return out


def polygon_sdf(polygon, points):
    """Exact signed distance [N] from points [N, 2] to a simple polygon [n, 2].

    Negative inside. Distance: minimum point–segment distance over all edges;
    sign: shapely's exact point-in-polygon test (points on the edge get 0).
    """
    p = np.asarray(polygon, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    dist = segment_distance(points, p, np.roll(p, -1, axis=0))
    poly = shapely.Polygon(p)
    shapely.prepare(poly)
    inside = shapely.contains_xy(poly, points[:, 0], points[:, 1])
    return np.where(inside, -dist, dist)


def resample_closed(polygon, n: int):
    """n points uniform in arc length along a closed polygon, and their weights.

    Returns (nodes [n, 2] ordered along the polygon starting at its first
    vertex, weights [n]): each weight is the boundary length the node stands
    for (half the arc to each neighbour), so they sum to the perimeter.
    """
    p = np.asarray(polygon, dtype=np.float64)
    if n < 3:
        raise ValueError(f"n_nodes must be >= 3, got {n}")
    closed = np.vstack([p, p[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    perimeter = s[-1]
    targets = perimeter * np.arange(n) / n
    nodes = np.stack([np.interp(targets, s, closed[:, k]) for k in range(2)], axis=1)
    return nodes, np.full(n, perimeter / n)


def spline_outline(points, n_dense: int = 4000) -> np.ndarray:
    """Dense polygon [n_dense, 2] on the periodic interpolating cubic spline through points.

    The spline (scipy `splprep`, per=1, s=0) passes through every input point
    with a chord-length parameter; sampling it at n_dense parameter values gives
    a polygon whose distance to the spline is O((L / n_dense)² κ).
    """
    from scipy.interpolate import splev, splprep

    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 4:
        raise ValueError(f"a spline outline needs an [n >= 4, 2] array of points, got shape {p.shape}")
    p = as_polygon(p, name="spline control outline")
    closed = np.vstack([p, p[:1]])
    tck, _ = splprep([closed[:, 0], closed[:, 1]], s=0, per=1)
    u = np.linspace(0.0, 1.0, n_dense, endpoint=False)
    return np.stack(splev(u, tck), axis=1)


# ----------------------------------------------------------------------------- frames

def principal_frame_2d(J) -> np.ndarray:
    """Rotation R [2, 2] whose first column is the major axis of the second-moment tensor J.

    World = centroid + R @ body. The major axis is the eigenvector of the largest
    eigenvalue of J = ∫ x xᵀ dA (the direction of largest spread), signed so its
    first nonzero component is positive; R is proper (det = +1). An isotropic J
    (relative eigenvalue gap < 1e-9) gives the identity.
    """
    lam, vec = np.linalg.eigh(np.asarray(J, dtype=np.float64))
    if lam[1] - lam[0] <= 1e-9 * abs(lam[1] + lam[0]):
        return np.eye(2)
    e1 = vec[:, 1]
    if e1[0] < 0 or (e1[0] == 0 and e1[1] < 0):
        e1 = -e1
    return np.array([[e1[0], -e1[1]], [e1[1], e1[0]]])


def grid_axes(origin, spacing, shape):
    """[*shape, d] grid-point coordinates (numpy)."""
    axes = [origin[k] + spacing * np.arange(shape[k]) for k in range(len(shape))]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def template_2d(sdf_world, area, centroid, J, outline_world, *, r_in, spacing=None,
                n_nodes=None, density=DEFAULT_DENSITY, nodes_world=None, node_weight=None,
                radius=None, max_grid_points: int = MAX_GRID_POINTS):
    """Assemble a 2D template from an exact shape description (building block).

    Args:
      sdf_world: callable [N, 2] → [N], exact signed distance in the input frame.
      area, centroid [2], J [2, 2]: exact area and central second moments.
      outline_world: [n, 2] ordered boundary points (CCW) in the input frame; used
        for the grid extent, the bounding radius and (if ``nodes_world`` is None)
        uniform arc-length nodes.
      r_in: inscribed radius (for the default spacing and the too-coarse check).
      nodes_world, node_weight: optional exact nodes [M, 2] and weights [M].
      radius: exact bounding radius (default: max |outline − centroid|).
      max_grid_points: bound on the grid's points (`check_grid_size`).
    Returns:
      (template, centroid [2], R [2, 2]) with world = centroid + R @ body.
    """
    r_eq = np.sqrt(area / np.pi)
    h = min(r_eq / 10, r_in / 4) if spacing is None else float(spacing)
    if not np.isfinite(h) or h <= 0:
        raise ValueError(f"spacing must be a finite number > 0, got {spacing}")
    if h > r_in / 2:
        raise ValueError(
            f"grid too coarse for the grain: spacing {h:.4g} leaves fewer than 4 cells across "
            f"the inscribed diameter {2 * r_in:.4g}; use spacing <= {r_in / 2:.4g}")
    R = principal_frame_2d(J)
    c = np.asarray(centroid, dtype=np.float64)
    body_outline = (np.asarray(outline_world) - c) @ R
    if nodes_world is None:
        perimeter = np.sum(np.linalg.norm(np.roll(outline_world, -1, 0) - outline_world, axis=1))
        n = max(16, int(round(perimeter / (0.2 * np.pi * h)))) if n_nodes is None else int(n_nodes)
        nodes_world, node_weight = resample_closed(outline_world, n)
    elif n_nodes is not None and n_nodes != len(nodes_world):
        raise ValueError("n_nodes disagrees with the nodes given")
    nodes = (np.asarray(nodes_world) - c) @ R
    lo, hi = body_outline.min(axis=0), body_outline.max(axis=0)
    origin, shape = check_grid_size(lo, hi, h, max_points=max_grid_points, coarsest=r_in / 2)
    pts = grid_axes(origin, h, shape).reshape(-1, 2)
    phi = sdf_world(pts @ R.T + c).reshape(tuple(shape))
    if radius is None:
        radius = float(np.max(np.linalg.norm(body_outline, axis=1)))
    tmpl = make_template(phi, origin, h, nodes, node_weight, area, np.trace(J),
                         density=density, radius=radius)
    return tmpl, c, R


# ----------------------------------------------------------------------------- public

def from_outline(points, *, spacing: float | None = None, n_nodes: int | None = None,
                 density: float = DEFAULT_DENSITY, spline: bool = False,
                 return_pose: bool = False):
    """A 2D grain template (T = 1) from a closed outline (G1; §5.1, fig 5.2).

    Args:
      points: [n, 2] points along the closed outline, either orientation, in the
        length unit of the grain (SI: m). A repeated first point is dropped.
      spacing: grid spacing h (default min(r_eq/10, r_in/4), see module doc).
      n_nodes: number of surface nodes (default perimeter / (0.2π h)).
      density: ρ, mass per length² (2D).
      spline: take the outline as the periodic interpolating cubic spline
        through the points (sampled as a 4000-point polygon) instead of the
        polygon.
      return_pose: also return (centroid [2], angle) of the body frame in the
        input frame: world = centroid + R(angle) @ body.
    Returns:
      `GrainTemplates` with exact Φ, area, polar inertia, nodes of weight
      perimeter / n; with ``return_pose`` the tuple (template, centroid, angle).
    Raises:
      ValueError: open, self-intersecting, degenerate or too-short outline, or
        a grid too coarse for the grain. "Open" is a heuristic: a closing gap
        (last → first point) longer than `OPEN_GAP_RATIO` median edges; repeat
        the first point at the end to declare such a long closing edge intended.
    """
    polygon = as_polygon(spline_outline(points) if spline else points)
    area, c, J = polygon_moments(polygon)
    shp = shapely.Polygon(polygon)
    r_in = shapely.maximum_inscribed_circle(shp, tolerance=1e-4 * np.sqrt(area)).length
    tmpl, c, R = template_2d(lambda x: polygon_sdf(polygon, x), area, c, J, polygon, r_in=r_in,
                             spacing=spacing, n_nodes=n_nodes, density=density)
    if return_pose:
        return tmpl, c, float(np.arctan2(R[1, 0], R[0, 0]))
    return tmpl


def outline_of(templates: GrainTemplates, t: int = 0) -> np.ndarray:
    """[n, 2] ordered surface nodes (the body-frame outline) of 2D template t."""
    if templates.dim != 2:
        raise ValueError(f"outline_of needs a 2D template, got {templates.dim}-D")
    mask = np.asarray(templates.node_mask[t])
    return np.asarray(templates.nodes[t])[mask]

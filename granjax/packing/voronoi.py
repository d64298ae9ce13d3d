"""Packing fraction φ by set-Voronoi tessellation of the grains' surface nodes.

Host code (numpy / scipy: Qhull has no JAX counterpart), evaluated once per finished
packing. Thesis §5.2 (φ from a Voronoi tessellation of the surface points; capabilities
P2). `packing_fraction` gives φ and, per grain, why a selected grain was left out
(`PackingFraction`: unbounded cell, cell past a wall, past the hull of the centroids, too
far); `granjax.packing.measure` re-exports its names.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull, Voronoi

from granjax.packing.inputs import _as_bool, _as_box

__all__ = ["PackingFraction", "packing_fraction"]


@dataclass(frozen=True)
class PackingFraction:
    """Result of `packing_fraction` (set-Voronoi φ over an RVE)."""

    phi: float
    """Σ grain areas / Σ cell areas over the counted grains (NaN if none counted)."""
    n_counted: int
    """Selected grains whose cell is bounded and inside the box."""
    n_excluded: int
    """Selected grains left out because their cell is unbounded or reaches a wall / the outside."""
    grain_area: float
    """Σ grain area (2D) / volume (3D) of the counted grains."""
    cell_area: float
    """Σ set-Voronoi cell area / volume of the counted grains."""
    cell: np.ndarray = field(repr=False)
    """[N] cell area / volume per grain (NaN where not computed or excluded)."""
    excluded: np.ndarray = field(repr=False)
    """[N] bool, selected grains that were excluded."""
    unbounded: np.ndarray | None = field(default=None, repr=False)
    """[N] bool, selected grains with a point whose Voronoi region is unbounded."""
    reaches_box: np.ndarray | None = field(default=None, repr=False)
    """[N] bool, selected grains whose cell has a vertex outside ``box`` (reaches a wall)."""
    reaches_hull: np.ndarray | None = field(default=None, repr=False)
    """[N] bool, selected grains whose cell leaves the convex hull of the centroids (the open
    space above a free surface or around the packing)."""
    reaches_far: np.ndarray | None = field(default=None, repr=False)
    """[N] bool, selected grains whose cell has a vertex farther than ``max_reach``."""


def _polygon_areas(vertices: np.ndarray, idx: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Areas of convex 2D polygons from padded vertex indices (shoelace after an angle sort)."""
    if len(idx) == 0:
        return np.zeros(0)
    p = vertices[idx]
    centre = (p * valid[..., None]).sum(1) / valid.sum(1, keepdims=True)
    ang = np.arctan2(p[..., 1] - centre[:, None, 1], p[..., 0] - centre[:, None, 0])
    ang = np.where(valid, ang, np.inf)
    order = np.argsort(ang, axis=1)
    p = np.take_along_axis(p - centre[:, None, :], order[..., None], axis=1)
    valid = np.take_along_axis(valid, order, axis=1)
    # padded slots repeat the first vertex so they add zero to the shoelace sum
    p = np.where(valid[..., None], p, p[:, :1, :])
    q = np.roll(p, -1, axis=1)
    return 0.5 * np.abs((p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0]).sum(1))


def packing_fraction(nodes, node_mask, grain_areas, selection=None, *, centroids=None, box=None,
                     outside: str | None = "hull", tolerance: float = 1e-9,
                     max_reach: float | None = None) -> PackingFraction:
    """Packing fraction φ of an RVE by set-Voronoi tessellation of the grains' surface nodes.

    All nodes (and centroids) of all grains are tessellated together; a grain's
    cell is the union of the Voronoi cells of its own points, so the cells tile
    the plane without overlap. φ = Σ_i a_i / Σ_i |cell_i| over the selected grains
    whose cell is bounded. A selected grain is *excluded* (and counted in
    ``n_excluded``) when any of its points has an unbounded Voronoi region, when a
    cell vertex lies outside ``box`` (the cell reaches a wall), when a cell vertex
    lies outside the convex hull of all centroids (``outside="hull"``: the cell
    reaches into the open space around the packing, e.g. a grain in a dip of the
    free surface), or when a cell vertex is farther than ``max_reach`` from the
    grain's centroid. Cells are never clipped.

    Only the points near the selection are tessellated, in a ball grown until
    every selected region is provably the same as in the diagram of all points
    (see `_verified_voronoi`); a small RVE in a large packing is then cheap.

    Args:
      nodes: [N, M, d] surface nodes in the world frame, m (d = 2 or 3).
      node_mask: [N, M] bool, real nodes (None: all real).
      grain_areas: [N] known grain area (2D, m²) or volume (3D, m³).
      selection: [N] bool, the grains of the RVE (e.g. from `rve`); default all.
        Unselected grains still take part in the tessellation.
      centroids: [N, d] centroids added as tessellation points (default: mean of
        each grain's nodes). They change nothing for a star-shaped grain with
        dense nodes but keep Qhull away from the all-cocircular degeneracy.
      box: [2, d] domain walls (lower and upper corner), m, or None.
      outside: "hull" (default) or None: whether cells with a vertex outside the
        convex hull of the centroids are excluded.
      tolerance: a vertex counts as outside the box / hull if beyond it by more than this, m.
      max_reach: optional distance bound for cell vertices from the centroid, m.

    Returns:
      `PackingFraction` (φ, counts, per-grain cells, the excluded mask).

    Thesis §5.2 ("performing a Voronoi tessellation on the points on the
    particles' surface in order to calculate the area of the domain, then using
    the known area of the grains to calculate φ for a given RVE"); capabilities P2.
    Points shared exactly by two grains (one Voronoi region) give half its area to each.
    """
    pts = np.asarray(nodes, dtype=np.float64)
    if pts.ndim != 3 or pts.shape[-1] not in (2, 3):
        raise ValueError(f"nodes must be [N, M, 2] or [N, M, 3], got {pts.shape}")
    n, m, d = pts.shape
    mask = np.ones((n, m), bool) if node_mask is None else np.asarray(node_mask, dtype=bool)
    if mask.shape != (n, m):
        raise ValueError(f"node_mask must have shape [{n}, {m}], got {mask.shape}")
    areas = np.asarray(grain_areas, dtype=np.float64)
    if areas.shape != (n,) or not np.all(areas > 0):
        raise ValueError(f"grain_areas must be [N={n}] positive values, got shape {areas.shape}")
    sel = _as_bool(selection, n, "selection")
    if np.any(sel & ~mask.any(axis=1)):
        raise ValueError("a selected grain has no real nodes (node_mask all False)")
    if not np.all(np.isfinite(pts[mask])):
        raise ValueError("nodes contain NaN or Inf")
    b = _as_box(box, d)
    if centroids is None:
        cnt = np.maximum(mask.sum(1, keepdims=True), 1)
        cen = (pts * mask[..., None]).sum(1) / cnt
    else:
        cen = np.asarray(centroids, dtype=np.float64)
        if cen.shape != (n, d):
            raise ValueError(f"centroids must have shape [{n}, {d}], got {cen.shape}")
    has_nodes = mask.any(axis=1)
    owner = np.concatenate([np.nonzero(mask)[0], np.nonzero(has_nodes)[0]])
    points = np.concatenate([pts[mask], cen[has_nodes]])
    if len(points) < d + 2:
        raise ValueError(f"need at least {d + 2} points for a {d}-D Voronoi tessellation, got {len(points)}")
    if outside not in ("hull", None):
        raise ValueError(f"outside must be 'hull' or None, got {outside!r}")
    if max_reach is not None and not max_reach > 0:
        raise ValueError(f"max_reach must be > 0, got {max_reach}")
    hull_eq = None
    if outside == "hull":
        try:
            hull_eq = ConvexHull(cen[has_nodes]).equations
        except Exception as err:  # Qhull: fewer than d+1 centroids or all in a plane / line
            raise ValueError("outside='hull' needs centroids spanning a full-dimensional convex hull; "
                             "pass outside=None for a degenerate arrangement") from err

    sel_pt = sel[owner]
    cell = np.full(n, np.nan)
    excluded = np.zeros(n, dtype=bool)
    if not sel_pt.any():
        return PackingFraction(phi=float("nan"), n_counted=0, n_excluded=0, grain_area=0.0, cell_area=0.0,
                               cell=cell, excluded=excluded, unbounded=excluded.copy(),
                               reaches_box=excluded.copy(), reaches_hull=excluded.copy(),
                               reaches_far=excluded.copy())
    vor, idx = _verified_voronoi(points, owner, sel_pt, cen)
    sub_owner = owner[idx]
    point_region = np.asarray(vor.point_region)
    vert = np.asarray(vor.vertices)

    # (region, grain) pairs of the selected grains, once each; a region shared by
    # points of several grains (coincident nodes) is split evenly between them
    n_reg = len(vor.regions)
    key = np.unique(point_region[sel_pt[idx]].astype(np.int64) * n + sub_owner[sel_pt[idx]])
    reg, grain = key // n, key % n
    multi = np.bincount(point_region, minlength=n_reg) > 1
    share = np.ones(n_reg)
    if multi.any():
        k2 = np.unique(point_region[multi[point_region]].astype(np.int64) * n + sub_owner[multi[point_region]])
        share += np.maximum(np.bincount(k2 // n, minlength=n_reg) - 1, 0)

    ridx, valid = _padded([vor.regions[r] for r in reg])
    bad = ~valid.any(1) | ((ridx < 0) & valid).any(1)
    vidx = np.where(valid, np.maximum(ridx, 0), 0)  # [regions, K] vertex indices
    # the box and hull tests per distinct vertex, in blocks (a [regions, K, facets] array
    # of a 3D packing would take gigabytes), then gathered back onto the regions
    used, inv = np.unique(vidx, return_inverse=True)
    inv = inv.reshape(vidx.shape)
    v_box = np.zeros(len(used), dtype=bool)
    v_hull = np.zeros(len(used), dtype=bool)
    for s0 in range(0, len(used), 16384):
        u = vert[used[s0:s0 + 16384]]
        if b is not None:
            v_box[s0:s0 + 16384] = (np.any(u < b[0] - tolerance, axis=-1)
                                    | np.any(u > b[1] + tolerance, axis=-1))
        if hull_eq is not None:
            v_hull[s0:s0 + 16384] = np.any(u @ hull_eq[:, :d].T + hull_eq[:, d] > tolerance, axis=-1)
    outside_box = v_box[inv]  # [regions, K]
    outside_hull = v_hull[inv]
    too_far = np.zeros(valid.shape, dtype=bool)
    if max_reach is not None:
        too_far = np.linalg.norm(vert[vidx] - cen[grain][:, None, :], axis=-1) > max_reach

    def per_grain(region_flag):  # [regions] → [N]: any region of the grain
        out = np.zeros(n, dtype=bool)
        np.logical_or.at(out, grain, region_flag)
        return out

    unbounded = per_grain(bad)
    reasons = {name: per_grain((flag & valid).any(1) & ~bad)
               for name, flag in (("box", outside_box), ("hull", outside_hull), ("far", too_far))}
    excluded = unbounded | reasons["box"] | reasons["hull"] | reasons["far"]
    keep = ~excluded[grain]
    if d == 2:
        size = _polygon_areas(vert, ridx[keep], valid[keep])
    else:
        size = np.array([ConvexHull(vert[r[m]]).volume for r, m in zip(ridx[keep], valid[keep])])
    counted = sel & ~excluded
    cell[counted] = 0.0
    np.add.at(cell, grain[keep], size / share[reg[keep]])
    grain_area = float(areas[counted].sum())
    cell_area = float(cell[counted].sum())
    phi = grain_area / cell_area if counted.any() else float("nan")
    return PackingFraction(phi=phi, n_counted=int(counted.sum()), n_excluded=int(excluded.sum()),
                           grain_area=grain_area, cell_area=cell_area, cell=cell, excluded=excluded,
                           unbounded=unbounded, reaches_box=reasons["box"],
                           reaches_hull=reasons["hull"], reaches_far=reasons["far"])


def _padded(regions: list[list[int]]) -> tuple[np.ndarray, np.ndarray]:
    """Ragged vertex index lists → (indices [R, K] padded with 0, valid [R, K])."""
    k = max((len(r) for r in regions), default=0)
    lens = np.fromiter((len(r) for r in regions), dtype=np.int64, count=len(regions))
    valid = np.arange(k)[None, :] < lens[:, None]
    idx = np.zeros((len(regions), k), dtype=np.int64)
    if regions:
        idx[valid] = np.fromiter((i for r in regions for i in r), dtype=np.int64, count=int(lens.sum()))
    return idx, valid


def _verified_voronoi(points, owner, sel_pt, cen):
    """Voronoi diagram of the points near the selection, enlarged until provably exact.

    Only points within R of the selection's centre are tessellated. A region of
    the smaller diagram equals the full one if no left-out point is closer to
    any of its vertices than the region's own point (a half-plane cut of a convex
    region always contains one of its vertices); that holds when every vertex v
    satisfies |v − centre| + |v − p| < R. Otherwise R grows (×2 margin) up to
    the full point set. Returns (diagram, indices of the points used).
    """
    centre = points[sel_pt].mean(axis=0)
    dist = np.linalg.norm(points - centre, axis=1)
    r_sel = dist[sel_pt].max()
    extent = max(float(np.linalg.norm(points - cen[owner], axis=1).max()), 1e-300)
    margin = 4 * extent
    while True:
        use = dist <= r_sel + margin
        if use.mean() > 0.5:  # most points: tessellating them all costs about as much
            use[:] = True
        idx = np.nonzero(use)[0]
        vor = Voronoi(points[idx])
        if use.all():
            return vor, idx
        loc = np.nonzero(sel_pt[idx])[0]
        ridx, valid = _padded([vor.regions[r] for r in np.asarray(vor.point_region)[loc]])
        if valid.any(1).all() and not ((ridx < 0) & valid).any():
            v = np.asarray(vor.vertices)[ridx]
            reach = np.linalg.norm(v - centre, axis=-1) + np.linalg.norm(v - points[idx][loc][:, None], axis=-1)
            if np.all(np.where(valid, reach, 0.0) < r_sel + margin):
                return vor, idx
        margin *= 2

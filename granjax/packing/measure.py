"""Mesoscale measures of a packing: RVE selection, packing fraction φ, coordination number Z.

All functions here run on the host (numpy / scipy): they are evaluated once per
finished packing, not inside the engine's step, and Voronoi tessellation
(Qhull) has no JAX counterpart. Inputs may be numpy or JAX arrays.

Thesis: §5.2 (RVE: circle of diameter D = 50 m about the mean centroid; φ from a
Voronoi tessellation of the surface points; Z = mean number of grains a grain
touches) and §5.5 "Determination of RVE size" (capabilities P2, P3).

A bulk measure for small or 3D boxes, where every grain of the RVE ball may touch a
wall or the free surface (φ = NaN): `core_region`, the grains at least one mean grain
diameter away from every wall and from the free surface, whose set-Voronoi cells
(`packing_fraction` with that selection) are closed by neighbours on all sides.
`exclusions` says which grains of a selection were left out of φ and why.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull, Voronoi

__all__ = [
    "CoreRegion",
    "Exclusions",
    "PackingFraction",
    "RVEStudy",
    "contact_degree",
    "coordination_number",
    "core_region",
    "exclusions",
    "free_surface_height",
    "packing_fraction",
    "rve",
    "rve_study",
    "world_nodes",
]


# --------------------------------------------------------------------------- helpers


def _as_box(box, d: int) -> np.ndarray | None:
    """Validate a domain box [[lo_1..lo_d], [hi_1..hi_d]] → float array [2, d] (or None)."""
    if box is None:
        return None
    b = np.asarray(box, dtype=np.float64)
    if b.shape != (2, d):
        raise ValueError(f"box must have shape [2, {d}] (lower and upper corner), got {b.shape}")
    if not np.all(b[1] > b[0]):
        raise ValueError(f"box upper corner must exceed the lower corner on every axis, got {b.tolist()}")
    return b


def _as_bool(mask, n: int, name: str) -> np.ndarray:
    if mask is None:
        return np.ones(n, dtype=bool)
    m = np.asarray(mask)
    if m.shape != (n,):
        raise ValueError(f"{name} must have shape [{n}], got {m.shape}")
    return m.astype(bool)


def world_nodes(nodes_body, node_mask, template, x, orientation):
    """Surface nodes of every grain in the world frame.

    Args:
      nodes_body: [T, M, d] template nodes in the body frame (``GrainTemplates.nodes``).
      node_mask: [T, M] real-node flags (``GrainTemplates.node_mask``).
      template: [N] int template index of each grain.
      x: [N, d] centroid positions, length.
      orientation: [N] rotation angle in rad (2D) or [N, d, d] rotation matrices
        (any d; body → world).

    Returns:
      (nodes [N, M, d], mask [N, M]) with nodes = R_i · n_body + x_i.
    """
    nodes_body = np.asarray(nodes_body, dtype=np.float64)
    node_mask = np.asarray(node_mask, dtype=bool)
    template = np.asarray(template, dtype=np.int64)
    x = np.asarray(x, dtype=np.float64)
    orientation = np.asarray(orientation, dtype=np.float64)
    n, d = x.shape
    if nodes_body.ndim != 3 or nodes_body.shape[-1] != d:
        raise ValueError(f"nodes_body must be [T, M, {d}], got {nodes_body.shape}")
    if template.shape != (n,) or template.min(initial=0) < 0 or template.max(initial=0) >= nodes_body.shape[0]:
        raise ValueError(f"template must be [N={n}] indices in [0, {nodes_body.shape[0]}), got shape "
                         f"{template.shape}")
    if orientation.shape == (n,) and d == 2:
        c, s = np.cos(orientation), np.sin(orientation)
        rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    elif orientation.shape == (n, d, d):
        rot = orientation
    else:
        raise ValueError(f"orientation must be [N] angles (2D) or [N, {d}, {d}] rotation matrices, "
                         f"got {orientation.shape}")
    pts = np.einsum("nij,nmj->nmi", rot, nodes_body[template]) + x[:, None, :]
    return pts, node_mask[template]


# --------------------------------------------------------------------------- RVE


def rve(centroids, active=None, *, diameter: float = 50.0, center=None, box=None, radius=None,
        wall_margin: float = 0.0, touching_wall=None) -> np.ndarray:
    """Grains of the representative volume element: centroid inside a ball of diameter D.

    Args:
      centroids: [N, d] grain centroids, m.
      active: [N] bool, grains present (default all).
      diameter: D of the RVE circle (2D) / sphere (3D), m; §5.2 uses 50 m. ``np.inf``
        selects every grain that is not wall-adjacent.
      center: [d] RVE centre, m (default: mean centroid of the active grains, §5.2).
      box: [2, d] domain walls (lower, upper corner), m; grains whose bounding
        circle comes within ``wall_margin`` of a wall (gap ≤ wall_margin, so a grain
        resting on a wall with gap 0 always) are wall-adjacent.
      radius: [N] bounding radius per grain, m (default 0: centroid distance only).
      wall_margin: extra clearance from the walls, m (≥ 0).
      touching_wall: [N] bool, grains in contact with a wall (from the engine's
        contact list); they are wall-adjacent too.

    Returns:
      [N] bool selection: active, centroid within D/2 of the centre, not wall-adjacent.

    Thesis §5.2 ("circle of diameter D = 50 m centered at the centroid of grain
    positions"; the text says "radius" once, fig 5.9 and §5.5 say diameter).
    """
    c = np.asarray(centroids, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] not in (2, 3):
        raise ValueError(f"centroids must be [N, 2] or [N, 3], got {c.shape}")
    n, d = c.shape
    act = _as_bool(active, n, "active")
    if not diameter > 0:
        raise ValueError(f"diameter must be > 0, got {diameter}")
    if not wall_margin >= 0:
        raise ValueError(f"wall_margin must be >= 0, got {wall_margin}")
    if center is None:
        if not act.any():
            raise ValueError("rve: no active grain to take the mean centroid of")
        center = c[act].mean(axis=0)
    center = np.asarray(center, dtype=np.float64)
    if center.shape != (d,):
        raise ValueError(f"center must have shape [{d}], got {center.shape}")
    sel = act & (np.linalg.norm(c - center, axis=1) <= diameter / 2)
    b = _as_box(box, d)
    if b is not None:
        r = np.zeros(n) if radius is None else np.broadcast_to(np.asarray(radius, float), (n,))
        gap = np.minimum((c - b[0]).min(axis=1), (b[1] - c).min(axis=1)) - r
        sel &= gap > wall_margin
    if touching_wall is not None:
        sel &= ~_as_bool(touching_wall, n, "touching_wall")
    return sel


# --------------------------------------------------------------------------- core region


def _mean_diameter(radius, volume, act, d):
    if volume is not None:
        vol = np.broadcast_to(np.asarray(volume, dtype=np.float64), act.shape)[act]
        if not np.all(vol > 0):
            raise ValueError("volume must be > 0 for every active grain")
        r_eq = (3 * vol / (4 * np.pi)) ** (1 / 3) if d == 3 else np.sqrt(vol / np.pi)
        return float(2 * r_eq.mean())
    return float(2 * np.broadcast_to(np.asarray(radius, dtype=np.float64), act.shape)[act].mean())


def free_surface_height(centroids, radius, box, active=None, *, column: float | None = None) -> float:
    """Height of the lowest point of a packing's free surface (along the last axis, up), m.

    The box's horizontal extent (every axis but the last) is cut into square columns of
    side ≈ ``column`` (default: twice the mean bounding diameter); a column's surface is the
    highest grain top (centroid height + bounding radius) of the active grains whose
    centroid lies in it, and the free surface height is the lowest column surface (an empty
    column gives the floor). Conservative: the packing reaches at least this high in every
    column.

    Args:
      centroids: [N, d]; radius: [N] (or scalar) bounding radii; box: [2, d] walls, m.
      active: [N] bool (default all); column: column side, m.
    """
    c = np.asarray(centroids, dtype=np.float64)
    n, d = c.shape
    act = _as_bool(active, n, "active")
    b = _as_box(box, d)
    if b is None:
        raise ValueError("free_surface_height needs the box walls")
    r = np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,))
    if not act.any():
        return float(b[0, -1])
    col = 4.0 * float(r[act].mean()) if column is None else float(column)
    if not col > 0:
        raise ValueError(f"column must be > 0, got {column}")
    width = b[1, :-1] - b[0, :-1]
    k = np.maximum(1, np.floor(width / col).astype(np.int64))  # columns per horizontal axis
    cell = np.clip(((c[act, :-1] - b[0, :-1]) / width * k).astype(np.int64), 0, k - 1)
    flat = np.ravel_multi_index(tuple(cell.T), tuple(k))
    top = np.full(int(np.prod(k)), b[0, -1])
    np.maximum.at(top, flat, c[act, -1] + r[act])
    return float(top.min())


@dataclass(frozen=True)
class CoreRegion:
    """Result of `core_region`: the grains far enough from the walls and the free surface."""

    selection: np.ndarray = field(repr=False)
    """[N] bool, active grains whose bounding sphere lies ≥ ``margin`` from every wall and
    below the free surface by ≥ ``margin``."""
    lower: np.ndarray
    """[d] lower corner of the box their bounding spheres lie in, m (walls + margin)."""
    upper: np.ndarray
    """[d] upper corner: side walls − margin, and free surface − margin on the last axis, m."""
    surface: float
    """free-surface height (`free_surface_height`), m."""
    margin: float
    """clearance from walls and free surface, m."""
    diameter: float
    """mean grain diameter d̄ (volume-equivalent if volumes were given), m."""

    @property
    def n(self) -> int:
        return int(self.selection.sum())

    def describe(self) -> str:
        """One line: the region, the margin and the grain count (for warnings and logs)."""
        lo = ", ".join(f"{v:.3g}" for v in self.lower)
        hi = ", ".join(f"{v:.3g}" for v in self.upper)
        return (f"core region [{lo}] – [{hi}] m (margin {self.margin:.3g} m = "
                f"{self.margin / self.diameter:.2g} d̄, d̄ = {self.diameter:.3g} m; free surface at "
                f"{self.surface:.3g} m): {self.n} grains")


def core_region(centroids, box, *, radius, active=None, volume=None, margin: float | None = None,
                column: float | None = None) -> CoreRegion:
    """The bulk of a packing in a box: grains at least ``margin`` from every wall and the free surface.

    A grain is in the core when its bounding sphere (centroid ± bounding radius) keeps a gap
    ≥ ``margin`` to the floor and the side walls and lies ≥ ``margin`` below the free surface
    (`free_surface_height`, the lowest top of the packing's columns; last axis up). The
    default margin is one mean grain diameter d̄: at least one layer of grains separates a
    core grain from a wall or from the open space above, so its set-Voronoi cell is closed
    by neighbours on all sides, and the first layer along the wall (ordered by it, and
    whose cells reach the wall) is left out. Give `packing_fraction` this selection for φ
    and `coordination_number` for Z of the bulk. With the default margin a grain fits in
    the core only if the box is wider than 3 d̄ (two margins and the grain) and the packing
    taller than 3 d̄; a useful count (tens of grains) needs ≳ 6 d̄ both ways.

    Args:
      centroids: [N, d] grain centroids, m; box: [2, d] walls (lower, upper corner), m.
      radius: [N] (or scalar) bounding radius per grain, m.
      active: [N] bool, grains present (default all).
      volume: [N] grain areas (2D) / volumes (3D): d̄ is then the mean volume-equivalent
        diameter (else twice the mean bounding radius).
      margin: clearance, m (default d̄; ≥ 0).
      column: column side of the free-surface estimate, m (default 4 × mean bounding radius).
    """
    c = np.asarray(centroids, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] not in (2, 3):
        raise ValueError(f"centroids must be [N, 2] or [N, 3], got {c.shape}")
    n, d = c.shape
    act = _as_bool(active, n, "active")
    b = _as_box(box, d)
    if b is None:
        raise ValueError("core_region needs the box walls")
    r = np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,))
    if not np.all(np.isfinite(r)) or np.any(r < 0):
        raise ValueError("radius must be finite and >= 0")
    if not act.any():
        raise ValueError("core_region: no active grain")
    dia = _mean_diameter(r, volume, act, d)
    m = dia if margin is None else float(margin)
    if not (np.isfinite(m) and m >= 0):
        raise ValueError(f"margin must be a finite length >= 0, got {margin}")
    surface = free_surface_height(c, r, b, act, column=column)
    lower = b[0] + m
    upper = b[1] - m
    upper[-1] = min(b[1, -1], surface) - m
    sel = act & np.all(c - r[:, None] >= lower, axis=1) & np.all(c + r[:, None] <= upper, axis=1)
    return CoreRegion(selection=sel, lower=lower, upper=upper, surface=surface, margin=m, diameter=dia)


# --------------------------------------------------------------------------- why grains are left out


_CAUSES = {
    "near_wall": "rest on a wall or come within wall_margin of one",
    "touching_wall": "touch a wall (contact list)",
    "unbounded": "have an unbounded set-Voronoi cell (no grain beyond them: the free surface)",
    "reaches_box": "have a cell reaching past a wall",
    "reaches_hull": ("have a cell reaching out of the convex hull of the centroids (open space "
                     "above the free surface or along a wall)"),
    "reaches_far": "have a cell vertex farther than max_reach",
}


@dataclass(frozen=True)
class Exclusions:
    """Which candidate grains a measure left out, and why (`exclusions`)."""

    candidates: np.ndarray
    """[K] indices of the candidates (e.g. the active grains whose centroid is in the RVE ball)."""
    causes: dict
    """cause → [k] indices, each candidate under its first cause (keys: see `_CAUSES`)."""

    @property
    def n_excluded(self) -> int:
        return int(sum(len(v) for v in self.causes.values()))

    def summary(self, max_listed: int = 8) -> str:
        """'7 touch a wall (grains 3, 17, …); 5 have a cell reaching past the free surface (…)'."""
        parts = []
        for key, idx in self.causes.items():
            if len(idx):
                shown = ", ".join(str(int(i)) for i in idx[:max_listed])
                more = f", … {len(idx) - max_listed} more" if len(idx) > max_listed else ""
                parts.append(f"{len(idx)} {_CAUSES[key]} (grains {shown}{more})")
        return "; ".join(parts) if parts else "none excluded"


def exclusions(candidates, fraction: "PackingFraction | None" = None, *, near_wall=None,
               touching_wall=None) -> Exclusions:
    """Why candidates of a φ / Z measure were left out, each under its first cause.

    Args:
      candidates: [N] bool, the grains considered (e.g. active, centroid in the RVE ball).
      fraction: the `PackingFraction` computed on the kept candidates (its per-grain reasons:
        unbounded cell, cell past a wall, past the hull of the centroids, too far).
      near_wall: [N] bool, candidates dropped by the RVE's wall clearance (`rve`).
      touching_wall: [N] bool, candidates dropped for touching a wall.
    """
    cand = np.asarray(candidates, dtype=bool)
    n = cand.shape[0]
    left = cand.copy()
    causes = {}
    flags = [("near_wall", near_wall), ("touching_wall", touching_wall)]
    if fraction is not None:
        flags += [(k, getattr(fraction, k)) for k in ("unbounded", "reaches_box", "reaches_hull",
                                                       "reaches_far")]
    for key, flag in flags:
        if flag is None:
            continue
        hit = left & _as_bool(flag, n, key)
        causes[key] = np.flatnonzero(hit)
        left &= ~hit
    return Exclusions(candidates=np.flatnonzero(cand), causes=causes)


# --------------------------------------------------------------------------- packing fraction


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


# --------------------------------------------------------------------------- coordination number


def _distinct_pairs(pairs, n_grains: int, mask=None, include_walls: bool = False):
    """Unique unordered grain–grain pairs [P, 2] and unique (grain, wall) pairs [Q, 2]."""
    if n_grains < 1:
        raise ValueError(f"n_grains must be >= 1, got {n_grains}")
    p = np.asarray(pairs)
    if p.ndim == 2 and p.shape == (n_grains, n_grains) and p.dtype == bool:
        if mask is not None:
            raise ValueError("mask is only used with a [K, 2] pair list, not an adjacency matrix")
        i, j = np.nonzero(p | p.T)
        p = np.stack([i, j], 1)
    elif p.size == 0:
        p = np.zeros((0, 2), dtype=np.int64)
    elif p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"pairs must be [K, 2] grain indices or an [N, N] bool adjacency matrix, got {p.shape}")
    p = p.astype(np.int64)
    if mask is not None:
        mk = np.asarray(mask, dtype=bool)
        if mk.shape != (len(p),):
            raise ValueError(f"mask must have shape [{len(p)}], got {mk.shape}")
        p = p[mk]
    if np.any(p >= n_grains):
        raise ValueError(f"pair index out of range: max {int(p.max())} >= n_grains={n_grains} "
                         "(walls are negative indices)")
    is_wall = (p < 0).any(axis=1)
    if np.any((p < 0).all(axis=1)):
        raise ValueError("a pair joins two walls; each contact must involve at least one grain")
    gg = p[~is_wall]
    gg = gg[gg[:, 0] != gg[:, 1]]
    gg = np.unique(np.sort(gg, axis=1), axis=0) if len(gg) else np.zeros((0, 2), np.int64)
    gw = np.zeros((0, 2), np.int64)
    if include_walls and is_wall.any():
        w = p[is_wall]
        grain = w.max(axis=1)
        wall = w.min(axis=1)
        gw = np.unique(np.stack([grain, wall], 1), axis=0)
    return gg, gw


def contact_degree(pairs, n_grains: int, *, mask=None, include_walls: bool = False) -> np.ndarray:
    """[N] number of distinct grains (and walls, if asked) each grain touches.

    Args:
      pairs: [K, 2] int contacts (i, j); a negative index is a wall (−1 − wall id),
        repeated pairs (one per touching node) count once; or an [N, N] bool
        adjacency matrix.
      n_grains: N.
      mask: [K] bool, valid rows of a fixed-capacity contact list.
      include_walls: count each distinct wall a grain touches as a neighbour.
    """
    gg, gw = _distinct_pairs(pairs, n_grains, mask, include_walls)
    deg = np.bincount(gg.ravel(), minlength=n_grains)
    if len(gw):
        deg = deg + np.bincount(gw[:, 0], minlength=n_grains)
    return deg


def coordination_number(pairs, n_grains: int, selection=None, *, mask=None,
                        include_walls: bool = False) -> float:
    """Coordination number Z: mean number of distinct grains each selected grain touches.

    Counted per grain pair, not per node: several touching nodes of the same pair
    are one contact. Grain–wall contacts are left out unless ``include_walls``.
    Neighbours outside the selection still count for a selected grain.

    Args: see `contact_degree`; selection: [N] bool grains to average over (e.g. `rve`).

    Returns: Z (NaN if the selection is empty). Thesis §5.2 ("Z is computed by
    measuring the average number of grains a given particle is contacting").
    """
    deg = contact_degree(pairs, n_grains, mask=mask, include_walls=include_walls)
    sel = _as_bool(selection, n_grains, "selection")
    return float(deg[sel].mean()) if sel.any() else float("nan")


# --------------------------------------------------------------------------- RVE-size study


@dataclass(frozen=True)
class RVEStudy:
    """Result of `rve_study` (§5.5): Z in growing circles and its fluctuation."""

    diameters: np.ndarray
    """[I] circle diameters D_i, m."""
    z: np.ndarray
    """[I] Z_i of the grains whose centroid is inside circle i (NaN if none)."""
    z_smooth: np.ndarray
    """[I] moving average (Z_{i−1} + Z_i + Z_{i+1}) / 3; NaN at both ends."""
    deviation: np.ndarray
    """[I] |Z̄_i − Z| with Z = ``reference``."""
    fluctuation: np.ndarray
    """[I] |Z̄_i − Z_i| (the quantity fig 5.9's caption plots)."""
    n_grains: np.ndarray
    """[I] grains inside circle i."""
    reference: float
    """Z used in ``deviation``: Z of all active non-wall-adjacent grains unless given."""


def rve_study(centroids, contacts, *, diameters=None, active=None, center=None, box=None,
              radius=None, wall_margin: float = 0.0, touching_wall=None, contact_mask=None,
              reference: float | None = None) -> RVEStudy:
    """RVE-size study: Z_i in circles of growing diameter, moving average, |Z̄_i − Z| vs D.

    Args:
      centroids: [N, d] centroids, m. contacts: [K, 2] contact pairs (see `contact_degree`).
      diameters: [I] increasing diameters, m (default 1, 2, … m up to twice the
        largest centroid distance from the centre: the 1 m steps of §5.5).
      active, center, box, radius, wall_margin, touching_wall: as in `rve`.
      contact_mask: [K] valid rows of the contact list.
      reference: the Z to compare against (default: Z over every active grain
        that is not wall-adjacent, i.e. the largest wall-free RVE).

    Thesis §5.5 "Determination of RVE size"; capabilities P3. **(reading)** the text
    compares Z̄_i with "Z" and the caption of fig 5.9 writes |Z̄_i − Z_i|; both
    are returned (``deviation`` and ``fluctuation``).
    """
    c = np.asarray(centroids, dtype=np.float64)
    n = len(c)
    act = _as_bool(active, n, "active")
    if center is None:
        if not act.any():
            raise ValueError("rve_study: no active grain")
        center = c[act].mean(axis=0)
    if diameters is None:
        dmax = 2 * np.linalg.norm(c[act] - center, axis=1).max()
        diameters = np.arange(1.0, np.floor(dmax) + 2.0)
    diameters = np.asarray(diameters, dtype=np.float64)
    if diameters.ndim != 1 or len(diameters) < 1 or np.any(np.diff(diameters) <= 0) or diameters[0] <= 0:
        raise ValueError("diameters must be a non-empty increasing 1-D array of positive values")
    deg = contact_degree(contacts, n, mask=contact_mask)
    kw = dict(active=act, center=center, box=box, radius=radius, wall_margin=wall_margin,
              touching_wall=touching_wall)
    z = np.full(len(diameters), np.nan)
    count = np.zeros(len(diameters), dtype=np.int64)
    for i, dia in enumerate(diameters):
        sel = rve(c, diameter=dia, **kw)
        count[i] = sel.sum()
        if count[i]:
            z[i] = deg[sel].mean()
    if reference is None:
        sel = rve(c, diameter=np.inf, **kw)
        reference = float(deg[sel].mean()) if sel.any() else float("nan")
    smooth = np.full_like(z, np.nan)
    if len(z) >= 3:
        smooth[1:-1] = (z[:-2] + z[1:-1] + z[2:]) / 3
    return RVEStudy(diameters=diameters, z=z, z_smooth=smooth, deviation=np.abs(smooth - reference),
                    fluctuation=np.abs(smooth - z), n_grains=count, reference=float(reference))

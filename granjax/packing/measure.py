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

Here: `world_nodes`, `rve`, `exclusions`, `contact_degree` / `coordination_number` (Z) and
`rve_study`. The set-Voronoi φ (`packing_fraction`, `PackingFraction`) lives in
`granjax.packing.voronoi`, the core region (`core_region`, `CoreRegion`,
`free_surface_height`) in `granjax.packing.core`; both are importable from here too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from granjax.packing.core import CoreRegion, core_region, free_surface_height
from granjax.packing.inputs import _as_bool, _as_box
from granjax.packing.voronoi import PackingFraction, packing_fraction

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


# --------------------------------------------------------------------------- world frame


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

"""The core region of a packing in a box: the grains away from every wall and the free surface.

A bulk measure for small or 3D boxes, where every grain of the RVE ball may touch a
wall or the free surface (φ = NaN): `core_region`, the grains at least one mean grain
diameter away from every wall and from the free surface (`free_surface_height`), whose
set-Voronoi cells (`granjax.packing.voronoi.packing_fraction` with that selection) are
closed by neighbours on all sides. Host code (numpy), as every packing measure;
`granjax.packing.measure` re-exports its names.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from granjax.packing.inputs import _as_bool, _as_box

__all__ = ["CoreRegion", "core_region", "free_surface_height"]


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

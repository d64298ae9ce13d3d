"""Analytic walls: planes, boxes, cylinders and frusta (cones) (capabilities D4).

A `Walls` pytree holds W walls of three kinds in flat arrays so one code path
evaluates all of them (the kinds are selected with ``where``, no Python
branching in the step):

* kind 0, plane: ``point`` on the plane, ``axis`` = unit normal pointing into
  the domain (the side grains live on);
* kind 1, cylinder: ``point`` on the axis, ``axis`` unit axis direction,
  ``radius``; grains inside when ``inside`` = +1, outside when −1. In 2D it is a
  circle (``axis`` unused);
* kind 2, frustum (3D cone surface, infinite along its axis): ``point`` = centre
  of the base circle, ``axis`` from base to top, radius ``radius`` at the base
  and ``radius_top`` at height ``height``; grains inside. Use `frustum` to get
  the cone plus its floor.

`signed_distance` returns s > 0 on the grains' side and the unit normal n
pointing into the domain (the direction of the force a wall exerts). A node with
s < 0 penetrates by −s and gets the same traction law as grain–grain contacts.
Walls are static (moving walls: change ``point`` between chunks).
"""

from __future__ import annotations

import numpy as np
import jax.numpy as jnp
from flax import struct

PLANE, CYLINDER, FRUSTUM = 0, 1, 2


@struct.dataclass
class Walls:
    """W analytic walls (a pytree; W may be 0)."""

    kind: jnp.ndarray
    """[W] int32: 0 plane, 1 cylinder, 2 frustum."""
    point: jnp.ndarray
    """[W, d] reference point, m."""
    axis: jnp.ndarray
    """[W, d] unit normal (plane, into the domain) or axis (cylinder, frustum)."""
    radius: jnp.ndarray
    """[W] cylinder radius / frustum base radius, m (0 for planes)."""
    radius_top: jnp.ndarray
    """[W] frustum radius at ``height``, m."""
    height: jnp.ndarray
    """[W] frustum height, m (1 elsewhere)."""
    inside: jnp.ndarray
    """[W] +1: grains inside the cylinder, −1 outside."""

    @property
    def n_walls(self) -> int:
        return int(self.kind.shape[0])

    def __add__(self, other: "Walls") -> "Walls":
        return Walls(**{f: jnp.concatenate([getattr(self, f), getattr(other, f)])
                        for f in ("kind", "point", "axis", "radius", "radius_top", "height",
                                  "inside")})


def _make(kind, point, axis, radius=0.0, radius_top=0.0, height=1.0, inside=1.0):
    point = np.atleast_2d(np.asarray(point, dtype=np.float64))
    axis = np.atleast_2d(np.asarray(axis, dtype=np.float64))
    if point.shape != axis.shape or point.shape[-1] not in (2, 3):
        raise ValueError(f"wall point and axis must both be [d] with d = 2 or 3, got "
                         f"{point.shape} and {axis.shape}")
    norm = np.linalg.norm(axis, axis=-1, keepdims=True)
    if np.any(norm == 0) or not np.all(np.isfinite(point)) or not np.all(np.isfinite(axis)):
        raise ValueError("wall axis must be a finite non-zero vector and point finite")
    w = point.shape[0]
    full = lambda v: jnp.asarray(np.broadcast_to(np.asarray(v, dtype=np.float64), (w,)))
    return Walls(kind=jnp.full((w,), kind, dtype=jnp.int32), point=jnp.asarray(point),
                 axis=jnp.asarray(axis / norm), radius=full(radius),
                 radius_top=full(radius_top), height=full(height), inside=full(inside))


def none(dim: int) -> Walls:
    """No walls (W = 0) in ``dim`` dimensions."""
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim}")
    z = jnp.zeros((0,))
    return Walls(kind=jnp.zeros((0,), jnp.int32), point=jnp.zeros((0, dim)),
                 axis=jnp.zeros((0, dim)), radius=z, radius_top=z, height=z, inside=z)


def plane(point, normal) -> Walls:
    """An infinite plane through ``point`` [d] with unit ``normal`` [d] pointing into the domain."""
    return _make(PLANE, point, normal)


def box(lo, hi, *, open_top: bool = False) -> Walls:
    """The 2d planes of the axis-aligned box [lo, hi] (grains inside).

    ``open_top`` drops the upper wall of the last axis (gravity axis).
    """
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    if lo.shape != hi.shape or lo.shape[0] not in (2, 3) or np.any(hi <= lo):
        raise ValueError(f"box needs lo < hi, both [d] with d = 2 or 3, got {lo} and {hi}")
    d = lo.shape[0]
    pts, nrm = [], []
    for k in range(d):
        e = np.eye(d)[k]
        pts.append(lo.copy()); nrm.append(e)
        if not (open_top and k == d - 1):
            pts.append(hi.copy()); nrm.append(-e)
    return _make(PLANE, pts, nrm)


def cylinder(point, axis, radius: float, *, inside: bool = True) -> Walls:
    """A cylinder (3D) or circle (2D) of ``radius`` about the line through ``point`` along ``axis``."""
    if radius <= 0:
        raise ValueError(f"cylinder radius must be > 0, got {radius}")
    return _make(CYLINDER, point, axis, radius=radius, inside=1.0 if inside else -1.0)


def frustum(base_center=(0.0, 0.0, 0.0), axis=(0.0, 0.0, 1.0), base_radius: float = 0.035,
            top_radius: float = 0.049, height: float = 0.114, *, floor: bool = True) -> Walls:
    """A truncated-cone container (grains inside), with its floor plane at the base.

    Defaults: the §4.1 container, 11.4 cm high, 7 cm and 9.8 cm diameters
    **(reading: the narrow end is taken at the bottom)**.
    """
    if base_radius <= 0 or top_radius <= 0 or height <= 0:
        raise ValueError(f"frustum radii and height must be > 0, got {base_radius}, "
                         f"{top_radius}, {height}")
    cone = _make(FRUSTUM, base_center, axis, radius=base_radius, radius_top=top_radius,
                 height=height)
    return cone + plane(base_center, axis) if floor else cone


def signed_distance(walls_one, x):
    """(s, n) for one wall (unbatched leaves) and one point x [d]: s > 0 on the grains' side.

    n [d] is the unit normal into the domain at the closest surface point.
    """
    kind, p, a = walls_one.kind, walls_one.point, walls_one.axis
    r = x - p
    d = x.shape[-1]
    # (sums written out: under vmap a reduction over the trailing 2 or 3 coordinates is
    # not vectorised by XLA on the CPU, elementwise arithmetic is)
    dot = lambda u, v: sum(u[..., k] * v[..., k] for k in range(d))
    # plane
    s_plane = dot(r, a)
    # cylinder / frustum: radial part (in 2D the whole offset is radial)
    z = s_plane
    rperp = r - z * a if d == 3 else r
    rho_sq = dot(rperp, rperp)
    ok = rho_sq > 0
    rho = jnp.where(ok, jnp.sqrt(jnp.where(ok, rho_sq, 1.0)), 0.0)
    rhat = jnp.where(ok, rperp / jnp.where(ok, rho, 1.0), jnp.zeros_like(r))
    s_cyl = walls_one.inside * (walls_one.radius - rho)
    n_cyl = -walls_one.inside * rhat
    slope = (walls_one.radius_top - walls_one.radius) / walls_one.height
    cos_psi = 1.0 / jnp.sqrt(1.0 + slope * slope)
    sin_psi = slope * cos_psi
    s_cone = (walls_one.radius + slope * z - rho) * cos_psi
    n_cone = -rhat * cos_psi + a * sin_psi
    s = jnp.where(kind == PLANE, s_plane, jnp.where(kind == CYLINDER, s_cyl, s_cone))
    n = jnp.where(kind == PLANE, a, jnp.where(kind == CYLINDER, n_cyl, n_cone))
    return s, n


def enclosed_domain(walls):
    """(lo, hi) [d] of the region the walls enclose along each axis (NaN where unbounded).

    Axis-aligned planes bound their axis; a circle (2D) or an axis-aligned cylinder or
    frustum (3D) with grains inside bounds the axes across it. Used as the cell box of
    the neighbour list, so grains that spread inside their container never force a
    reallocation.
    """
    kind, point = np.asarray(walls.kind), np.asarray(walls.point)
    axis, inside = np.asarray(walls.axis), np.asarray(walls.inside)
    rad = np.maximum(np.asarray(walls.radius), np.asarray(walls.radius_top))
    d = point.shape[1]
    lo, hi = np.full(d, -np.inf), np.full(d, np.inf)
    for w in range(kind.shape[0]):
        k = int(np.argmax(np.abs(axis[w])))
        aligned = abs(abs(axis[w, k]) - 1.0) < 1e-12
        if kind[w] == PLANE and aligned:
            if axis[w, k] > 0:
                lo[k] = max(lo[k], point[w, k])
            else:
                hi[k] = min(hi[k], point[w, k])
        elif kind[w] != PLANE and inside[w] > 0 and (d == 2 or aligned):
            across = [a for a in range(d) if d == 2 or a != k]
            for a in across:
                lo[a] = max(lo[a], point[w, a] - rad[w])
                hi[a] = min(hi[a], point[w, a] + rad[w])
    ok = np.isfinite(lo) & np.isfinite(hi) & (hi > lo)
    return np.where(ok, lo, np.nan), np.where(ok, hi, np.nan)

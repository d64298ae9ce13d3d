"""A differentiable path from a decoded grain image to engine geometry: contour nodes, level set, mass (V4, D10).

The grain boundary is the marching-squares contour of the image at level ½.
Its *topology* (which pixel edges it crosses, in which order) is found on the
host (skimage) and is piecewise constant in the image; its *vertex
positions* are recomputed in JAX by linear interpolation along each crossed
edge, t = (½ − p_a) / (p_b − p_a). They are smooth functions of the pixel
values p, hence of the latent vector that decoded them, as long as the
topology does not change. Area, centroid, second moments, a level set and
resampled nodes are then smooth functions of those vertices, so
d(grain property)/dz exists and matches finite differences (tests).

Coordinates follow G5 (`granjax.shape.images`): pixel (i, j) has its
centre at x = (j + ½ − W/2)·px, y = (H/2 − i − ½)·px.

Capability ids (G5, V4, D10) are the rows of docs/capabilities.md; §, eq and table numbers are
the thesis's.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["ContourTopology", "contour_points", "contour_topology", "polygon_properties", "polygon_template",
           "smooth_template"]


class ContourTopology(NamedTuple):
    """The crossed pixel edges of one closed contour, in order (indices into the image padded by 1 pixel)."""

    a: np.ndarray
    """[n, 2] int (row, col) of the first pixel of each crossed edge."""
    b: np.ndarray
    """[n, 2] int (row, col) of the second pixel (a neighbour of a)."""
    shape: tuple[int, int]
    """(H, W) of the unpadded image."""


def contour_topology(image, *, level: float = 0.5) -> ContourTopology:
    """Topology of the largest closed level-``level`` contour of ``image`` [H, W] (host, skimage marching squares).

    The image is padded with one pixel of 0 so every contour closes.
    Raises ValueError if the image has no pixel above ``level``.
    """
    from skimage.measure import find_contours

    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2:
        raise ValueError(f"image must be [H, W], got shape {img.shape}")
    if not np.any(img > level):
        raise ValueError(f"image has no pixel above level {level}: no grain")
    padded = np.pad(img, 1)
    contours = find_contours(padded, level)
    areas = [abs(_shoelace_np(c)) for c in contours]
    c = contours[int(np.argmax(areas))]
    if np.allclose(c[0], c[-1]):
        c = c[:-1]
    a = np.floor(c).astype(np.int64)
    on_row = np.abs(c[:, 0] - np.round(c[:, 0])) < 1e-9  # vertex on a horizontal edge (fixed row)
    a[on_row, 0] = np.round(c[on_row, 0]).astype(np.int64)
    on_col = ~on_row  # otherwise it lies on a vertical edge (fixed column)
    a[on_col, 1] = np.round(c[on_col, 1]).astype(np.int64)
    b = a.copy()
    b[on_row, 1] += 1
    b[on_col, 0] += 1
    # keep the drawn order; make the polygon counter-clockwise in (x, y)
    xy = np.stack([c[:, 1], -c[:, 0]], axis=1)
    if _shoelace_np(xy) < 0:
        a, b = a[::-1].copy(), b[::-1].copy()
    return ContourTopology(a=a, b=b, shape=img.shape)


def _shoelace_np(p):
    x, y = p[:, 0], p[:, 1]
    return 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)


def contour_points(image, topology: ContourTopology, *, level: float = 0.5, pixel_size: float = 1.0) -> jax.Array:
    """[n, 2] contour vertices (G5 frame, length unit of ``pixel_size``), differentiable in the image values."""
    H, W = topology.shape
    if tuple(jnp.shape(image)) != (H, W):
        raise ValueError(f"image shape {jnp.shape(image)} does not match the topology's {topology.shape}")
    p = jnp.pad(jnp.asarray(image), 1)
    a, b = jnp.asarray(topology.a), jnp.asarray(topology.b)
    pa, pb = p[a[:, 0], a[:, 1]], p[b[:, 0], b[:, 1]]
    t = (level - pa) / (pb - pa)
    rc = a + t[:, None] * (b - a) - 1.0  # (row, col) in unpadded pixel indices
    return jnp.stack([(rc[:, 1] + 0.5 - W / 2), (H / 2 - rc[:, 0] - 0.5)], axis=1) * pixel_size


def polygon_properties(p) -> dict[str, jax.Array]:
    """Area, centroid [2] and second-moment tensor J [2, 2] about the centroid of a CCW polygon [n, 2].

    J = ∫ (x − c)(x − c)ᵀ dA (length⁴); polar moment = trace J.
    """
    q = jnp.roll(p, -1, axis=0)
    cross = p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]
    area = 0.5 * jnp.sum(cross)
    cx = jnp.sum((p[:, 0] + q[:, 0]) * cross) / (6 * area)
    cy = jnp.sum((p[:, 1] + q[:, 1]) * cross) / (6 * area)
    ixx = jnp.sum((p[:, 0] ** 2 + p[:, 0] * q[:, 0] + q[:, 0] ** 2) * cross) / 12 - area * cx**2
    iyy = jnp.sum((p[:, 1] ** 2 + p[:, 1] * q[:, 1] + q[:, 1] ** 2) * cross) / 12 - area * cy**2
    ixy = jnp.sum((p[:, 0] * q[:, 1] + 2 * p[:, 0] * p[:, 1] + 2 * q[:, 0] * q[:, 1] + q[:, 0] * p[:, 1])
                  * cross) / 24 - area * cx * cy
    return {"area": area, "centroid": jnp.stack([cx, cy]), "J": jnp.array([[ixx, ixy], [ixy, iyy]])}


def _resample(p, n: int):
    """n points equally spaced in arc length along the closed polygon p (differentiable in p)."""
    closed = jnp.concatenate([p, p[:1]])
    seg = jnp.linalg.norm(jnp.diff(closed, axis=0), axis=1)
    s = jnp.concatenate([jnp.zeros(1, p.dtype), jnp.cumsum(seg)])
    t = jnp.arange(n) * s[-1] / n
    k = jnp.clip(jnp.searchsorted(jax.lax.stop_gradient(s), jax.lax.stop_gradient(t), side="right") - 1,
                 0, p.shape[0] - 1)
    w = (t - s[k]) / jnp.where(seg[k] > 0, seg[k], 1.0)
    return closed[k] + w[:, None] * (closed[k + 1] - closed[k]), s[-1]


def _signed_distance(poly, pts):
    """Signed distance (negative inside) of points [m, 2] to the closed polygon [n, 2]; sign by crossing count."""
    a, b = poly, jnp.roll(poly, -1, axis=0)
    ab = b - a
    ap = pts[:, None, :] - a[None]
    t = jnp.clip(jnp.sum(ap * ab, -1) / jnp.sum(ab * ab, -1), 0.0, 1.0)
    d2 = jnp.sum((ap - t[..., None] * ab) ** 2, -1)
    dist = jnp.sqrt(jnp.min(d2, axis=1))
    pa, pb = jax.lax.stop_gradient(a), jax.lax.stop_gradient(b)
    y = jax.lax.stop_gradient(pts)[:, None, 1]
    crosses = (pa[None, :, 1] > y) != (pb[None, :, 1] > y)
    xint = pa[None, :, 0] + (y - pa[None, :, 1]) * (pb[None, :, 0] - pa[None, :, 0]) / jnp.where(
        pb[None, :, 1] != pa[None, :, 1], pb[None, :, 1] - pa[None, :, 1], 1.0)
    inside = jnp.sum(crosses & (jax.lax.stop_gradient(pts)[:, None, 0] < xint), axis=1) % 2 == 1
    return jnp.where(inside, -dist, dist)


def smooth_template(image, *, pixel_size: float = 0.045, n_nodes: int = 128, grid_size: int = 72,
                    density: float = 2650.0, level: float = 0.5, topology: ContourTopology | None = None):
    """A `GrainTemplates` (T = 1) from a grain image, every array a differentiable function of the image.

    Contour at ``level`` → body frame (centroid at 0, major principal axis
    along x) → ``n_nodes`` nodes equally spaced in arc length, Φ = signed
    distance to the contour polygon on a ``grid_size``² grid of spacing
    ``pixel_size`` centred on the centroid, area / mass / polar inertia /
    bounding radius from the polygon, culling radius = bounding radius + h √2 / 2
    (proven below). The topology is taken from the image
    (host) unless given. The polygon → template step is `polygon_template`. Capabilities G5, V4.
    """
    if pixel_size <= 0:
        raise ValueError(f"need pixel_size > 0, got {pixel_size}")
    image = jnp.asarray(image)
    if topology is None and isinstance(image, jax.core.Tracer):
        raise ValueError("smooth_template under jax.grad / jit needs topology=contour_topology(image) "
                         "computed outside the transformation (the contour topology is host-side)")
    topo = contour_topology(np.asarray(jax.lax.stop_gradient(image)), level=level) if topology is None else topology
    poly = contour_points(image, topo, level=level, pixel_size=pixel_size)
    return polygon_template(poly, spacing=pixel_size, n_nodes=n_nodes, grid_size=grid_size,
                            density=density)


def polygon_template(poly, *, spacing: float, n_nodes: int = 128, grid_size: int = 72,
                     density: float = 2650.0):
    """A `GrainTemplates` (T = 1) from a CCW polygon [n, 2] (world frame, any position and
    orientation), every array a differentiable function of the vertices: the body frame puts
    the centroid at 0 and the major principal axis along x; ``n_nodes`` nodes equally spaced
    in arc length carry equal weights (the perimeter / n); Φ is the exact signed distance to
    the polygon on a ``grid_size``² grid of ``spacing``; area / mass / polar inertia /
    bounding radius from the polygon; culling radius = bounding radius + h √2 / 2 (proven
    below). Differentiable almost everywhere (the min in Φ and the arc-length resampling
    have kinks where the nearest segment or the segment holding a node changes)."""
    from granjax.shape.templates import GrainTemplates

    if spacing <= 0 or n_nodes < 8 or grid_size < 8 or density <= 0:
        raise ValueError(f"need spacing > 0, n_nodes >= 8, grid_size >= 8, density > 0; got "
                         f"{spacing}, {n_nodes}, {grid_size}, {density}")
    poly = jnp.asarray(poly)
    props = polygon_properties(poly)
    J = props["J"]
    num, den = 2 * J[0, 1], J[0, 0] - J[1, 1]
    iso = jnp.abs(num) + jnp.abs(den) < 1e-12 * jnp.trace(J)
    angle = 0.5 * jnp.arctan2(jnp.where(iso, 0.0, num), jnp.where(iso, 1.0, den))
    c, s = jnp.cos(angle), jnp.sin(angle)
    rot = jnp.array([[c, s], [-s, c]])  # world → body: rotate by −angle
    body = (poly - props["centroid"]) @ rot.T
    nodes, length = _resample(body, n_nodes)
    h = jnp.asarray(spacing, dtype=poly.dtype)
    ax = (jnp.arange(grid_size) - (grid_size - 1) / 2) * h
    gx, gy = jnp.meshgrid(ax, ax, indexing="ij")
    phi = _signed_distance(body, jnp.stack([gx.ravel(), gy.ravel()], 1)).reshape(grid_size, grid_size)
    area = props["area"]
    polar = jnp.trace(J)
    radius = jnp.max(jnp.linalg.norm(body, axis=1))
    # Culling radius, proven without a host-side search (so it stays traceable): Φ is the
    # polygon's exact signed distance, 1-Lipschitz, so at a point x of a grid cell its
    # multilinear interpolant Σ w_c Φ(c) ≥ Φ(x) − Σ w_c |x − c| ≥ Φ(x) − h √d / 2 (Jensen:
    # Σ w_c |x − c|² = h² Σ_i t_i (1 − t_i) ≤ d h² / 4). Where the interpolant is < 0, x lies
    # within h √2 / 2 of the polygon, whose points are within its farthest vertex (radius).
    reach = radius + h * np.sqrt(2.0) / 2
    one = lambda x: jnp.asarray(x)[None]
    return GrainTemplates(
        phi=phi[None], origin=one(jnp.array([ax[0], ax[0]])), spacing=one(h),
        grid_shape=jnp.array([[grid_size, grid_size]], dtype=jnp.int32), nodes=nodes[None],
        node_weight=jnp.full((1, n_nodes), length / n_nodes), node_mask=jnp.ones((1, n_nodes), bool),
        volume=one(area), mass=one(density * area), inertia=one(density * polar), radius=one(radius),
        density=one(jnp.asarray(density, dtype=poly.dtype)), reach=one(reach))

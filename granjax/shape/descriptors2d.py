"""2D morphological descriptors of closed outlines, batched in JAX (capabilities M1–M3; §5.1).

Outlines are ``[n, 2]`` or ``[B, n, 2]`` and results a scalar or ``[B]``, as
in `granjax.shape.kernels2d`. Descriptors (thesis eqs 5.1–5.3, with the
readings of docs/capabilities.md):

* roundness R (eq. 5.1): in `granjax.shape.roundness2d`; the inscribed
  radius r_max in `granjax.shape.inscribed2d`.
* convexity C (eq. 5.2, reading M2): polygon area / convex-hull area ≤ 1.
* aspect ratio A (eq. 5.3, reading M3): sqrt(λ1/λ2) of the polygon's
  area second-moment tensor, λ1 ≤ λ2; exactly b/a for an ellipse, W/L for a
  rectangle.

This module holds the exact polygon measures (area, centroid, second
moments, convex-hull area, self-intersection), C, A, and `descriptors_2d`,
which evaluates R, C and A of a whole GA population in one jitted call.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from granjax.shape.kernels2d import as_outlines, batch_kernel, cross2, signed_area
from granjax.shape.roundness2d import DEFAULT_SMOOTHING, roundness_args, roundness_kernel

__all__ = [
    "aspect_ratio", "convexity", "convex_hull_area", "descriptors_2d", "polygon_area",
    "polygon_centroid", "polygon_second_moments", "self_intersects",
]


# ----------------------------------------------------------------------------- polygon integrals


def _moments_one(p):
    """Signed area, centroid [2] and centred second moments [2, 2] of one polygon."""
    shift = jnp.mean(p, axis=0)
    q = p - shift  # centring first keeps the moment sums well conditioned
    x, y = q[:, 0], q[:, 1]
    xn, yn = jnp.roll(x, -1), jnp.roll(y, -1)
    cr = x * yn - xn * y
    area = 0.5 * jnp.sum(cr)
    cx = jnp.sum((x + xn) * cr) / (6.0 * area)
    cy = jnp.sum((y + yn) * cr) / (6.0 * area)
    ixx = jnp.sum((x * x + x * xn + xn * xn) * cr) / 12.0
    iyy = jnp.sum((y * y + y * yn + yn * yn) * cr) / 12.0
    ixy = jnp.sum((x * yn + 2 * x * y + 2 * xn * yn + xn * y) * cr) / 24.0
    j = jnp.array([[ixx - area * cx * cx, ixy - area * cx * cy],
                   [ixy - area * cx * cy, iyy - area * cy * cy]])
    # The Green's-theorem sums carry the orientation sign; the tensor does not.
    return area, jnp.array([cx, cy]) + shift, j * jnp.sign(area)


def _area_kernel(p):
    return jnp.abs(signed_area(p))


def _centroid_kernel(p):
    return _moments_one(p)[1]


def _moment_kernel(p):
    return _moments_one(p)[2]


def polygon_area(outline) -> jax.Array:
    """Area enclosed by a closed outline (shoelace formula), either orientation.

    ``outline``: [n, 2] or [B, n, 2], length. Returns a scalar or [B], length².
    """
    return batch_kernel(_area_kernel)(outline)


def polygon_centroid(outline) -> jax.Array:
    """Area centroid of a closed outline (Green's theorem).

    ``outline``: [n, 2] or [B, n, 2], length. Returns [2] or [B, 2], length.
    """
    return batch_kernel(_centroid_kernel)(outline)


def polygon_second_moments(outline) -> jax.Array:
    """Area second-moment tensor J = ∫ (x − c)(x − c)ᵀ dA about the centroid c.

    ``outline``: [n, 2] or [B, n, 2], length. Returns [2, 2] or [B, 2, 2],
    length⁴, symmetric positive definite, exact for the polygon (Green's theorem).
    Trace J is the polar moment of area (mass polar inertia / density).
    """
    return batch_kernel(_moment_kernel)(outline)


# ----------------------------------------------------------------------------- aspect ratio


def _aspect_kernel(p):
    j = _moments_one(p)[2]
    mean = 0.5 * (j[0, 0] + j[1, 1])
    dev = jnp.sqrt(0.25 * (j[0, 0] - j[1, 1]) ** 2 + j[0, 1] ** 2)
    return jnp.sqrt((mean - dev) / (mean + dev))


def aspect_ratio(outline) -> jax.Array:
    """Aspect ratio A = sqrt(λ1 / λ2), λ1 ≤ λ2 the eigenvalues of the area second moments.

    ``outline``: [n, 2] or [B, n, 2]. Returns a scalar or [B] in (0, 1]; exactly
    b/a for an ellipse of semi-axes a ≥ b, W/L for a W × L rectangle, 1 for a
    disk or any shape with 3-fold or higher rotational symmetry.
    Thesis eq. 5.3 with reading M3 of docs/capabilities.md (the printed "PCA of the surface
    points" gives 0.587 for a 1:2 ellipse; the area tensor gives exactly 0.5).
    """
    return batch_kernel(_aspect_kernel)(outline)


# ----------------------------------------------------------------------------- convex hull / convexity


def _pseudo_angle(x, y):
    """A monotone stand-in for the polar angle atan2(y, x) mod 2π, in [0, 4) (no transcendentals)."""
    s = jnp.abs(x) + jnp.abs(y)
    t = y / jnp.where(s > 0, s, 1.0)
    a = jnp.where(x >= 0, t, 2.0 - t)
    return jnp.where(a < 0, a + 4.0, a)


def _first_argmin(a):
    """``jnp.argmin(a, axis=-1)`` (first index of the minimum) as two plain reductions.

    XLA's CPU argmin is a variadic (value, index) reduction; in float64 it
    does not vectorise, and a min followed by a min over the matching indices
    gives the same index ~8x faster (float32: no measurable difference).
    Rows holding NaN give index 0.
    """
    m = jnp.min(a, axis=-1, keepdims=True)
    idx = jnp.arange(a.shape[-1], dtype=jnp.int32)
    first = jnp.min(jnp.where(a == m, idx, a.shape[-1]), axis=-1)
    return jnp.where(first < a.shape[-1], first, 0)


def _hull_area_kernel(p):
    """Exact convex-hull area of a point set [n, 2], loop-free, O(n²).

    1. Candidate supporting line at each point i: the direction u_i to the
       point met first when a ray from p_i turns counterclockwise from the
       outward direction p_i − c (c the vertex mean, inside the hull). For a
       hull vertex that is its hull successor, so every other point lies on
       or left of the line p_i + s u_i (the gift-wrapping step; a pseudo-angle
       replaces atan2).
    2. i is on the hull iff no point lies right of its candidate line (an
       interior point has points on every side). The test allows 64 ulps of
       the coordinates, so points on a hull edge (collinear) pass and points
       within rounding of the boundary may: either changes the area by
       rounding only.
    3. The marked points, sorted by angle about c (distinct for boundary
       points seen from an interior point), form the hull polygon; its
       shoelace sum is the area. No sequential chain walk.
    """
    q = p - jnp.mean(p, axis=0)
    scale = jnp.max(jnp.abs(q))
    eps = jnp.finfo(p.dtype).eps
    vx = q[None, :, 0] - q[:, None, 0]  # v[i, j] = q_j − q_i
    vy = q[None, :, 1] - q[:, None, 1]
    ox, oy = q[:, 0:1], q[:, 1:2]  # outward direction at point i
    far = jnp.abs(vx) + jnp.abs(vy) > 4 * eps * scale  # j is not (a duplicate of) i
    ang = jnp.where(far, _pseudo_angle(ox * vx + oy * vy, ox * vy - oy * vx), jnp.inf)
    j = _first_argmin(ang)
    ux, uy = jnp.take_along_axis(vx, j[:, None], 1), jnp.take_along_axis(vy, j[:, None], 1)
    side = ux * vy - uy * vx  # cross(u_i, v_ik) ≥ 0: k on or left of i's line
    tol = 64 * eps * scale * (jnp.abs(ux) + jnp.abs(uy))
    on_hull = jnp.all(side >= -tol, axis=1)
    order = jnp.argsort(jnp.where(on_hull, _pseudo_angle(q[:, 0], q[:, 1]), jnp.inf))
    h = q[order]
    k = jnp.sum(on_hull)
    idx = jnp.arange(q.shape[0])
    nxt = jnp.where(idx + 1 < k, idx + 1, 0)
    return 0.5 * jnp.sum(jnp.where(idx < k, cross2(h, h[nxt]), 0.0))


def convex_hull_area(outline) -> jax.Array:
    """Area of the convex hull of the outline's points, exact (up to rounding).

    ``outline``: [n, 2] or [B, n, 2], length. Returns a scalar or [B], length².
    """
    return batch_kernel(_hull_area_kernel)(outline)


def _convexity_kernel(p):
    return jnp.abs(signed_area(p)) / _hull_area_kernel(p)


def convexity(outline) -> jax.Array:
    """Convexity C = area / convex-hull area of a closed outline.

    ``outline``: [n, 2] or [B, n, 2]. Returns a scalar or [B] in (0, 1], 1 for
    convex polygons. Thesis eq. 5.2 with reading M2 of docs/capabilities.md (the printed
    a_hull / a contradicts the stated range [0, 1]). Computed on the polygon
    itself (not on the spline that `roundness` measures): exact for polygons.
    """
    return batch_kernel(_convexity_kernel)(outline)


# ----------------------------------------------------------------------------- self intersection


def _self_intersects_kernel(p):
    n = p.shape[0]
    a, b = p, jnp.roll(p, -1, axis=0)
    A, B = a[:, None, :], b[:, None, :]
    C, D = a[None, :, :], b[None, :, :]

    def orient(u, v, w):
        return cross2(v - u, w - u)

    d1, d2 = orient(C, D, A), orient(C, D, B)
    d3, d4 = orient(A, B, C), orient(A, B, D)
    proper = (((d1 > 0) & (d2 < 0)) | ((d1 < 0) & (d2 > 0))) & \
             (((d3 > 0) & (d4 < 0)) | ((d3 < 0) & (d4 > 0)))

    def on_segment(u, v, w):  # w collinear with u–v: is it inside the box of u–v?
        lo, hi = jnp.minimum(u, v), jnp.maximum(u, v)
        return jnp.all((w >= lo) & (w <= hi), axis=-1)

    touching = ((d1 == 0) & on_segment(C, D, A)) | ((d2 == 0) & on_segment(C, D, B)) | \
               ((d3 == 0) & on_segment(A, B, C)) | ((d4 == 0) & on_segment(A, B, D))
    i = jnp.arange(n)
    gap = (i[None, :] - i[:, None]) % n
    non_adjacent = (gap > 1) & (gap < n - 1)
    return jnp.any((proper | touching) & non_adjacent)


def self_intersects(outline) -> jax.Array:
    """Whether a closed polygon crosses or touches itself (not a simple polygon).

    ``outline``: [n, 2] or [B, n, 2]. Returns a bool scalar or [B]. Tests all
    pairs of non-adjacent edges with orientation predicates (O(n²),
    vectorised; exact in the sense of no approximation beyond the rounding
    of the cross products). Touching counts as intersecting. This is the SI
    term of the GA cost (thesis eq. 5.4, there by Bentley–Ottmann).
    """
    return batch_kernel(_self_intersects_kernel)(outline)


# ----------------------------------------------------------------------------- all three


@functools.partial(jax.jit, static_argnames=("n_samples", "window", "stride"))
def _rca_batch(x, smoothing, max_corner_radius, *, n_samples, window, stride):
    def one(p):
        details = roundness_kernel(p, n_samples=n_samples, window=window, smoothing=smoothing,
                                    max_corner_radius=max_corner_radius, stride=stride)
        return details.R, _convexity_kernel(p), _aspect_kernel(p)
    return jax.vmap(one)(x)


def descriptors_2d(outlines, *, n_samples: int = 500, window: int = 20,
                   smoothing: float = DEFAULT_SMOOTHING, max_corner_radius: float = 1.05):
    """Roundness, convexity and aspect ratio (R, C, A) of outlines in one jitted call.

    ``outlines``: [n, 2] or [B, n, 2] (a GA population). Returns a tuple of
    three scalars or three [B] arrays, each dimensionless in (0, 1].
    Keyword arguments are those of `roundness`. Thesis eqs 5.1–5.3.
    """
    x, batched = as_outlines(outlines, "outlines")
    args = roundness_args(n_samples, window, smoothing, max_corner_radius)
    out = _rca_batch(x, args.pop("smoothing"), args.pop("max_corner_radius"), **args)
    return out if batched else tuple(a[0] for a in out)

"""2D morphological descriptors of closed outlines, batched in JAX (capabilities M1–M3; §5.1).

An outline is a closed polygon ``[n, 2]`` (first point not repeated, either
orientation). Every public function accepts one outline ``[n, 2]`` or a batch of
outlines with equal point count ``[B, n, 2]`` and returns a scalar or ``[B]``; the
kernels are written for one outline and batched with `jax.vmap`, so a whole GA
population is evaluated in one jitted call (`descriptors_2d`).

Descriptors (thesis eqs 5.1–5.3, with the readings of docs/capabilities.md):

* roundness R (eq. 5.1): mean radius of curvature of the corners of the
  smoothed spline through the points, divided by the radius r_max of the
  largest inscribed circle. R = 1 for a disk, b/a for an ellipse.
* convexity C (eq. 5.2, reading M2): polygon area / convex-hull area ≤ 1.
* aspect ratio A (eq. 5.3, reading M3): sqrt(λ1/λ2) of the polygon's
  area second-moment tensor, λ1 ≤ λ2; exactly b/a for an ellipse, W/L for a
  rectangle.

How roundness is computed (details in `roundness`):

1. A periodic cubic spline interpolates the points, parameterised by
   cumulative chord length t ∈ [0, L) (the default of scipy's ``splprep``).
   Its second-derivative coefficients solve a cyclic tridiagonal system that
   is strictly diagonally dominant with Jacobi contraction exactly 1/2, so a
   fixed number of Jacobi sweeps solves it to machine precision: batchable,
   jittable, GPU-friendly (no sequential Thomas sweep).
2. The spline and its derivatives are sampled at ``n_samples`` uniform values
   of t (≈ uniform in arc length) and smoothed by the periodic Gaussian
   filter H(q) = exp(−(q ℓ)² / 2), q the wavenumber in 1/length: "fit a
   spline, then smooth it" becomes a diagonal operation in Fourier space.
   ℓ = ``smoothing`` × r_eq with r_eq = sqrt(area / π), so R is scale
   invariant. (Not the transfer function of the periodic smoothing spline,
   1 / (1 + (qℓ)⁴): its kernel has negative lobes, so at a jump of
   curvature — a straight side meeting a round corner — the smoothed
   curvature overshoots by ≈ 3 % and the corner radius comes out 3 % small
   at every resolution. The Gaussian kernel is positive: no overshoot.)
3. Signed curvature κ at each sample (κ > 0 convex); radius r = 1/κ.
4. Corners: samples whose r is the minimum of the ``window`` samples ahead
   and behind (the thesis's 20 of 500), convex, and with r ≤
   ``max_corner_radius`` × r_max (a local curvature maximum flatter than the
   inscribed circle is not a corner; see `roundness`).
5. r_max of the smoothed curve by the shrinking-ball method (Ma, Bae, Choi,
   Kwon 2012) on every 4th sample: the largest ball tangent at sample i
   (centre p_i − t n_i) that contains no other sample has
   t_i = min_j |d|² / (2 d·n_i), d = p_i − p_j, over the j with d·n_i > 0;
   then a compass search of the best centre against the nearest samples at
   full resolution. Error ≤ 6e-5 r_max on the test shapes (disk, ellipses,
   rounded squares; most of it the smoothing's shrinkage of the curve).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "RoundnessDetails", "aspect_ratio", "convexity", "convex_hull_area",
    "descriptors_2d", "inscribed_radius", "polygon_area", "polygon_centroid",
    "polygon_second_moments", "roundness", "roundness_details", "self_intersects",
]

# Jacobi sweeps for the spline system: contraction 1/2 per sweep, so the
# residual after k sweeps is 2^-k: 56 sweeps reach float64 resolution
# (2^-52), 26 float32's (2^-23), with margin.
_SPLINE_SWEEPS = {4: 26, 8: 56}


# ----------------------------------------------------------------------------- input checks


def _as_outlines(outline, name: str = "outline"):
    """Validate an outline argument; return (array [B, n, 2], batched flag)."""
    if not isinstance(outline, jax.Array):
        outline = np.asarray(outline)
        if not np.issubdtype(outline.dtype, np.floating):
            outline = outline.astype(np.float64 if jax.config.jax_enable_x64 else np.float32)
    if outline.ndim not in (2, 3) or outline.shape[-1] != 2:
        raise ValueError(
            f"{name} must have shape [n, 2] or [B, n, 2] (closed outline, first point not "
            f"repeated), got shape {tuple(outline.shape)}"
        )
    if outline.shape[-2] < 3:
        raise ValueError(f"{name} needs at least 3 points, got n = {outline.shape[-2]}")
    if not isinstance(outline, jax.core.Tracer):
        host = np.asarray(outline)
        if not np.all(np.isfinite(host)):
            raise ValueError(f"{name} contains NaN or Inf")
    batched = outline.ndim == 3
    outline = jnp.asarray(outline)
    return (outline if batched else outline[None]), batched


def _check_positive(value, name: str, integer: bool = False):
    if integer and (int(value) != value or value < 1):
        raise ValueError(f"{name} must be a positive integer, got {value}")
    if not integer and not value > 0:
        raise ValueError(f"{name} must be > 0, got {value}")


# ----------------------------------------------------------------------------- polygon integrals


def _cross2(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _signed_area_one(p):
    return 0.5 * jnp.sum(_cross2(p, jnp.roll(p, -1, axis=0)))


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


def _batched(kernel):
    """Apply an unbatched kernel to [n, 2] or [B, n, 2] input."""
    def wrapper(outline):
        x, batched = _as_outlines(outline)
        out = _jit_vmap(kernel)(x)
        return out if batched else jax.tree_util.tree_map(lambda a: a[0], out)
    wrapper.__wrapped__ = kernel
    return wrapper


@functools.cache
def _jit_vmap(kernel):
    return jax.jit(jax.vmap(kernel))


def _area_kernel(p):
    return jnp.abs(_signed_area_one(p))


def _centroid_kernel(p):
    return _moments_one(p)[1]


def _moment_kernel(p):
    return _moments_one(p)[2]


def polygon_area(outline) -> jax.Array:
    """Area enclosed by a closed outline (shoelace formula), either orientation.

    ``outline``: [n, 2] or [B, n, 2], length. Returns a scalar or [B], length².
    """
    return _batched(_area_kernel)(outline)


def polygon_centroid(outline) -> jax.Array:
    """Area centroid of a closed outline (Green's theorem).

    ``outline``: [n, 2] or [B, n, 2], length. Returns [2] or [B, 2], length.
    """
    return _batched(_centroid_kernel)(outline)


def polygon_second_moments(outline) -> jax.Array:
    """Area second-moment tensor J = ∫ (x − c)(x − c)ᵀ dA about the centroid c.

    ``outline``: [n, 2] or [B, n, 2], length. Returns [2, 2] or [B, 2, 2],
    length⁴, symmetric positive definite, exact for the polygon (Green's theorem).
    Trace J is the polar moment of area (mass polar inertia / density).
    """
    return _batched(_moment_kernel)(outline)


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
    return _batched(_aspect_kernel)(outline)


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
    return 0.5 * jnp.sum(jnp.where(idx < k, _cross2(h, h[nxt]), 0.0))


def convex_hull_area(outline) -> jax.Array:
    """Area of the convex hull of the outline's points, exact (up to rounding).

    ``outline``: [n, 2] or [B, n, 2], length. Returns a scalar or [B], length².
    """
    return _batched(_hull_area_kernel)(outline)


def _convexity_kernel(p):
    return jnp.abs(_signed_area_one(p)) / _hull_area_kernel(p)


def convexity(outline) -> jax.Array:
    """Convexity C = area / convex-hull area of a closed outline.

    ``outline``: [n, 2] or [B, n, 2]. Returns a scalar or [B] in (0, 1], 1 for
    convex polygons. Thesis eq. 5.2 with reading M2 of docs/capabilities.md (the printed
    a_hull / a contradicts the stated range [0, 1]). Computed on the polygon
    itself (not on the spline that `roundness` measures): exact for polygons.
    """
    return _batched(_convexity_kernel)(outline)


# ----------------------------------------------------------------------------- self intersection


def _self_intersects_kernel(p):
    n = p.shape[0]
    a, b = p, jnp.roll(p, -1, axis=0)
    A, B = a[:, None, :], b[:, None, :]
    C, D = a[None, :, :], b[None, :, :]

    def orient(u, v, w):
        return _cross2(v - u, w - u)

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
    return _batched(_self_intersects_kernel)(outline)


# ----------------------------------------------------------------------------- roundness


class RoundnessDetails(NamedTuple):
    """Everything `roundness` computes, per outline (a leading [B] where batched).

    Lengths are in the unit of the outline.
    """

    R: jax.Array
    """[] roundness, eq. 5.1."""
    r_max: jax.Array
    """[] radius of the largest inscribed circle of the smoothed curve."""
    radius: jax.Array
    """[N] radius of curvature at each sample (+inf where the curve is not convex)."""
    is_corner: jax.Array
    """[N] bool, True at the samples counted as corners."""
    n_corners: jax.Array
    """[] int, number of corners."""
    samples: jax.Array
    """[N, 2] the smoothed curve, counterclockwise, centred as the input."""


def _spline_samples(p, n_samples: int, smoothing):
    """Positions, first and second derivatives of the smoothed periodic spline.

    p: [n, 2] counterclockwise. Returns (x, dx, ddx), each [N, 2], derivatives
    with respect to the chord-length parameter t.
    """
    n = p.shape[0]
    seg = jnp.roll(p, -1, axis=0) - p
    h = jnp.sqrt(jnp.sum(seg * seg, axis=-1))
    perimeter = jnp.sum(h)
    # Repeated points would give zero-length intervals; a floor keeps the
    # system regular (such a knot then carries a sharp corner of the polygon).
    h = jnp.maximum(h, perimeter * 1e-9)
    perimeter = jnp.sum(h)
    hp = jnp.roll(h, 1)  # h_{i-1}
    slope = seg / h[:, None]
    rhs = 6.0 * (slope - jnp.roll(slope, 1, axis=0))
    diag = 2.0 * (hp + h)

    def sweep(_, m):
        return (rhs - hp[:, None] * jnp.roll(m, 1, axis=0)
                - h[:, None] * jnp.roll(m, -1, axis=0)) / diag[:, None]

    m = jax.lax.fori_loop(0, _SPLINE_SWEEPS[p.dtype.itemsize], sweep, rhs / diag[:, None])

    knots = jnp.concatenate([jnp.zeros((1,), p.dtype), jnp.cumsum(h)[:-1]])
    t = jnp.arange(n_samples, dtype=p.dtype) * (perimeter / n_samples)
    j = jnp.clip(jnp.searchsorted(knots, t, side="right", method="compare_all") - 1, 0, n - 1)
    jn = (j + 1) % n
    hj = h[j][:, None]
    bw = ((t - knots[j])[:, None]) / hj
    aw = 1.0 - bw
    y0, y1, m0, m1 = p[j], p[jn], m[j], m[jn]
    x = aw * y0 + bw * y1 + ((aw ** 3 - aw) * m0 + (bw ** 3 - bw) * m1) * hj ** 2 / 6.0
    dx = (y1 - y0) / hj + ((1.0 - 3.0 * aw ** 2) * m0 + (3.0 * bw ** 2 - 1.0) * m1) * hj / 6.0
    ddx = aw * m0 + bw * m1

    # Periodic Gaussian smoothing along t, diagonal in Fourier space.
    area = jnp.abs(_signed_area_one(p))
    ell = smoothing * jnp.sqrt(area / jnp.pi)
    q = 2.0 * jnp.pi * jnp.fft.fftfreq(n_samples, d=perimeter / n_samples)
    gain = jnp.exp(-0.5 * (q * ell) ** 2)

    def smooth(f):
        return jnp.real(jnp.fft.ifft(jnp.fft.fft(f, axis=0) * gain[:, None], axis=0)).astype(p.dtype)

    return smooth(x), smooth(dx), smooth(ddx)


def _shrinking_ball(x, normal, stride: int, n_near: int = 64):
    """r_max of a sampled closed curve with outward unit normals [N, 2].

    Stage 1, shrinking ball (Ma et al. 2012) on every ``stride``-th sample
    (all pairs, both as tangent points and obstacles): the largest ball
    tangent at p_i that contains no sample has radius min_j |d|² / (2 d·n_i),
    d = p_i − p_j, over the j with d·n_i > 0. Stage 2, compass search of its
    centre against the ``n_near`` samples (of all N) nearest to it and the
    strided samples: recovers the O(h) loss when the ball is wedged (a
    square's opposite sides) and of the coarse sampling, at a fraction of
    the all-pairs cost. Away from the near samples the strided ones bound
    the ball to within their chord sag, (stride h)² / (8 r_max).
    """
    xs, ns = x[::stride], normal[::stride]
    # Component-wise (not einsum): XLA fuses the whole all-pairs stage into
    # one loop instead of materialising d [m, m, 2] for a dot product.
    dx = xs[:, None, 0] - xs[None, :, 0]
    dy = xs[:, None, 1] - xs[None, :, 1]
    dn = dx * ns[:, None, 0] + dy * ns[:, None, 1]
    d2 = dx * dx + dy * dy
    ok = dn > 0
    radii = jnp.min(jnp.where(ok, d2 / (2.0 * jnp.where(ok, dn, 1.0)), jnp.inf), axis=1)
    k = jnp.argmax(radii)
    centre = xs[k] - radii[k] * ns[k]
    dist2 = (centre[0] - x[:, 0]) ** 2 + (centre[1] - x[:, 1]) ** 2
    # Ranked in float32: XLA's CPU top_k is ~6x slower in float64, and only
    # the membership of the near set depends on it (ties within float32
    # rounding are samples equally near, either of which serves).
    _, near = jax.lax.top_k(-dist2.astype(jnp.float32), min(n_near, x.shape[0]))
    # The strided samples keep the search from escaping through gaps between
    # the near samples; the near ones set the contacts to full resolution.
    obstacles = jnp.concatenate([x[near], xs], axis=0)
    spacing = jnp.sqrt(jnp.sum((xs[1] - xs[0]) ** 2))
    return _pattern_ascent_points(obstacles, centre, jnp.min(dist2), spacing, n_iter=16)


def _pattern_ascent_points(obstacles, centre, f2_centre, step, n_iter: int):
    """`_pattern_ascent` of f² = min squared distance to ``obstacles`` [m, 2].

    The same search, written on the x and y components separately: XLA then
    fuses each iteration into one loop over [8, m] instead of reducing a
    trailing axis of length 2 (~10x faster on CPU; identical arithmetic).
    """
    compass = jnp.asarray(_COMPASS, centre.dtype)
    ox, oy = obstacles[:, 0], obstacles[:, 1]

    def body(_, carry):
        c, best, delta = carry
        tx = c[0] + delta * compass[:, 0]
        ty = c[1] + delta * compass[:, 1]
        vals = jnp.min((tx[:, None] - ox) ** 2 + (ty[:, None] - oy) ** 2, axis=1)
        k = jnp.argmax(vals)
        better = vals[k] > best
        trial = jnp.stack([tx[k], ty[k]])
        return (jnp.where(better, trial, c), jnp.where(better, vals[k], best),
                jnp.where(better, delta, 0.5 * delta))

    _, best, _ = jax.lax.fori_loop(0, n_iter, body, (centre, f2_centre, step))
    return jnp.sqrt(best)


# Eight compass directions of the pattern search below.
_COMPASS = np.array([[np.cos(a), np.sin(a)] for a in np.arange(8) * np.pi / 4])


def _pattern_ascent(f2, centre, f2_centre, step, n_iter: int = 14):
    """Refine a maximiser of f (given as f² = ``f2``) by compass search.

    When the inscribed ball touches the boundary on both sides of its
    tangent point (a square's opposite sides), the best sampled ball is off
    by O(h); moving the centre (8 directions, step halved when none
    improves, starting at ``step``) recovers the maximum of the distance to
    the samples to step / 2^n_iter. Returns sqrt(max f²).
    """
    compass = jnp.asarray(_COMPASS, centre.dtype)

    def body(_, carry):
        c, best, delta = carry
        trial = c[None, :] + delta * compass
        vals = jax.vmap(f2)(trial)
        k = jnp.argmax(vals)
        better = vals[k] > best
        return (jnp.where(better, trial[k], c), jnp.where(better, vals[k], best),
                jnp.where(better, delta, 0.5 * delta))

    _, best, _ = jax.lax.fori_loop(0, n_iter, body, (centre, f2_centre, step))
    return jnp.sqrt(best)


def _window_min(r, window: int):
    """min of r over the circular window [i − window, i + window], by doubling (log₂ rolls)."""
    length = 2 * window + 1
    span, m = 1, r
    while 2 * span <= length:
        m = jnp.minimum(m, jnp.roll(m, -span))  # m[j] = min r[j .. j + 2·span − 1]
        span *= 2
    return jnp.minimum(jnp.roll(m, window), jnp.roll(m, window - (length - span)))


def _roundness_kernel(p, *, n_samples, window, smoothing, max_corner_radius, stride):
    """Roundness of one outline [n, 2]; returns RoundnessDetails (unbatched)."""
    shift = jnp.mean(p, axis=0)
    q = p - shift
    ccw = _signed_area_one(q) > 0
    q = jnp.where(ccw, q, q[::-1])
    x, dx, ddx = _spline_samples(q, n_samples, smoothing)
    speed = jnp.sqrt(jnp.sum(dx * dx, axis=-1))
    kappa = _cross2(dx, ddx) / speed ** 3
    normal = jnp.stack([dx[:, 1], -dx[:, 0]], axis=-1) / speed[:, None]  # outward for CCW
    r_max = _shrinking_ball(x, normal, stride)

    convex = kappa > 0
    radius = jnp.where(convex, 1.0 / jnp.where(convex, kappa, 1.0), jnp.inf)
    local_min = radius <= _window_min(radius, window)
    is_corner = convex & local_min & (radius <= max_corner_radius * r_max)
    # The sharpest point is always a corner (for a convex curve its radius is
    # ≤ r_max by Blaschke's rolling theorem), so the mean is never empty.
    is_corner = is_corner | (radius <= jnp.min(radius))
    n_corners = jnp.sum(is_corner)
    clipped = jnp.minimum(radius, r_max)
    R = jnp.sum(jnp.where(is_corner, clipped, 0.0)) / (n_corners * r_max)
    return RoundnessDetails(R=R, r_max=r_max, radius=radius, is_corner=is_corner,
                            n_corners=n_corners, samples=x + shift)


def _roundness_args(n_samples, window, smoothing, max_corner_radius):
    _check_positive(n_samples, "n_samples", integer=True)
    _check_positive(window, "window", integer=True)
    if not 2 * window + 1 <= n_samples:
        raise ValueError(f"window must satisfy 2*window + 1 <= n_samples, got window = "
                         f"{window}, n_samples = {n_samples}")
    if n_samples < 16:
        raise ValueError(f"n_samples must be >= 16, got {n_samples}")
    if not smoothing >= 0:
        raise ValueError(f"smoothing must be >= 0 (fraction of the equivalent radius), "
                         f"got {smoothing}")
    if not max_corner_radius >= 1:
        raise ValueError(f"max_corner_radius must be >= 1 (in units of r_max), got "
                         f"{max_corner_radius}")
    stride = max(1, n_samples // 128)  # ~128 points for the all-pairs r_max stage
    return dict(n_samples=int(n_samples), window=int(window), smoothing=float(smoothing),
                max_corner_radius=float(max_corner_radius), stride=stride)


@functools.partial(jax.jit, static_argnames=("n_samples", "window", "stride"))
def _roundness_batch(x, smoothing, max_corner_radius, *, n_samples, window, stride):
    kernel = functools.partial(_roundness_kernel, n_samples=n_samples, window=window,
                               smoothing=smoothing, max_corner_radius=max_corner_radius,
                               stride=stride)
    return jax.vmap(kernel)(x)


DEFAULT_SMOOTHING = 0.01
"""Default smoothing length ℓ of `roundness`, as a fraction of the equivalent radius."""


def roundness_details(outline, *, n_samples: int = 500, window: int = 20,
                      smoothing: float = DEFAULT_SMOOTHING,
                      max_corner_radius: float = 1.05) -> RoundnessDetails:
    """Roundness R with its intermediate results (corners, radii, r_max, samples).

    Same arguments as `roundness`. Fields of the result carry a leading [B]
    when ``outline`` is batched. The GA's sharp-corner penalty (eq. 5.4,
    corners with r/r_max < 0.08) reads ``radius``, ``is_corner`` and ``r_max``.
    """
    x, batched = _as_outlines(outline)
    args = _roundness_args(n_samples, window, smoothing, max_corner_radius)
    out = _roundness_batch(x, args.pop("smoothing"), args.pop("max_corner_radius"), **args)
    return out if batched else jax.tree_util.tree_map(lambda a: a[0], out)


def roundness(outline, *, n_samples: int = 500, window: int = 20,
              smoothing: float = DEFAULT_SMOOTHING, max_corner_radius: float = 1.05) -> jax.Array:
    """Roundness R = mean corner radius of curvature / r_max (thesis eq. 5.1, §5.1).

    ``outline``: [n, 2] or [B, n, 2] closed outline (either orientation,
    first point not repeated). Returns a scalar or [B], dimensionless, in
    (0, 1]: 1 for a disk, b/a for an ellipse (corners at the two ends of
    the major axis with radius b²/a; r_max = b), ρ/s for a square of half
    side s with corners rounded to radius ρ.

    The points are interpolated by a periodic cubic spline (chord-length
    parameter, as scipy's ``splprep``), which is sampled at ``n_samples``
    ordered points (thesis: 500) and smoothed by a periodic Gaussian filter
    of standard deviation ℓ = ``smoothing`` × sqrt(area/π). A sample
    is a corner if its radius of curvature is the minimum over the
    ``window`` samples ahead and behind (thesis: 20), the curve is convex
    there, and its radius is ≤ ``max_corner_radius`` × r_max.

    Choices where the thesis is silent (documented in docs/descriptors.md):

    * ``smoothing`` default 0.01: a Gaussian of standard deviation
      ℓ = 1 % of the equivalent radius along the curve. It suppresses the
      interpolating spline's ringing on dense outlines (wavelengths of a
      few point spacings) once the spacing is ≲ ℓ, and barely touches
      corners: an arc of radius ρ shrinks by exp(−ℓ²/2ρ²), < 0.5 % for
      ρ ≥ 0.08 r_max (the GA's sharpness limit, eq. 5.4) on compact
      grains. On sparse outlines (the GA's 8–64 points) it does nothing
      measurable and R is that of the interpolating spline, as in the
      thesis. Larger values round sharp polygon corners to radii ~ ℓ.
    * Concave samples (κ ≤ 0) are never corners (Wadell's corners are
      convex).
    * Flat parts: on a straight side κ ≈ 0 and rounding noise makes
      spurious window minima with huge radii. A local minimum with radius
      > ``max_corner_radius`` × r_max is not counted (no corner circle can
      exceed the inscribed one); radii are clipped to r_max, so R ≤ 1.
      The default 1.05 keeps every sample of a disk (r ≈ r_max within the
      discretisation error) a corner, so R(disk) = 1.
    * The sharpest sample is always a corner, so R is defined for every
      outline.
    """
    return roundness_details(outline, n_samples=n_samples, window=window,
                             smoothing=smoothing, max_corner_radius=max_corner_radius).R


# ----------------------------------------------------------------------------- inscribed radius


def _inscribed_kernel(p, *, n_samples):
    shift = jnp.mean(p, axis=0)
    q = p - shift
    q = jnp.where(_signed_area_one(q) > 0, q, q[::-1])
    seg = jnp.roll(q, -1, axis=0) - q
    h = jnp.sqrt(jnp.sum(seg * seg, axis=-1))
    knots = jnp.concatenate([jnp.zeros((1,), q.dtype), jnp.cumsum(h)])
    t = (jnp.arange(n_samples, dtype=q.dtype) + 0.5) * (knots[-1] / n_samples)
    j = jnp.clip(jnp.searchsorted(knots, t, side="right", method="compare_all") - 1, 0, q.shape[0] - 1)
    w = ((t - knots[j]) / h[j])[:, None]
    x = q[j] + w * seg[j]
    tangent = seg[j] / h[j][:, None]
    normal = jnp.stack([tangent[:, 1], -tangent[:, 0]], axis=-1)
    # Obstacles: edge samples and the vertices (so no ball swallows a reflex vertex).
    obstacles = jnp.concatenate([x, q], axis=0)

    def ball(tangent_point, n_vec):
        d = tangent_point - obstacles
        dn = d @ n_vec
        d2 = jnp.sum(d * d, axis=-1)
        ok = dn > 1e-12 * jnp.sqrt(d2)
        return jnp.min(jnp.where(ok, d2 / (2.0 * jnp.where(ok, dn, 1.0)), jnp.inf))

    # Candidate balls at reflex vertices: a fan of directions between the two edge normals.
    n_fan = 16
    prev_n = jnp.roll(_edge_normals(q), 1, axis=0)
    next_n = _edge_normals(q)
    a0 = jnp.arctan2(prev_n[:, 1], prev_n[:, 0])
    turn = jnp.arctan2(_cross2(prev_n, next_n), jnp.sum(prev_n * next_n, axis=-1))
    reflex = turn < 0  # the boundary turns clockwise: reflex (concave) vertex
    frac = (jnp.arange(n_fan, dtype=q.dtype) + 0.5) / n_fan
    ang = a0[:, None] + turn[:, None] * frac[None, :]
    fan = jnp.stack([jnp.cos(ang), jnp.sin(ang)], axis=-1)  # [n, n_fan, 2]
    fan_r = jax.vmap(lambda v, dirs: jax.vmap(lambda u: ball(v, u))(dirs))(q, fan)
    fan_r = jnp.where(reflex[:, None], fan_r, 0.0)
    edge_r = jax.vmap(ball)(x, normal)
    k_fan = jnp.argmax(fan_r.reshape(-1))
    k_edge = jnp.argmax(edge_r)
    r_fan, r_edge = fan_r.reshape(-1)[k_fan], edge_r[k_edge]
    c_fan = q[k_fan // n_fan] - r_fan * fan.reshape(-1, 2)[k_fan]
    c_edge = x[k_edge] - r_edge * normal[k_edge]
    use_fan = r_fan > r_edge
    centre = jnp.where(use_fan, c_fan, c_edge)
    radius = jnp.maximum(r_fan, r_edge)
    # Refine on the exact distance to the edges (segments, not samples).
    seg_len2 = jnp.sum(seg * seg, axis=-1)

    def dist2_to_polygon(c):
        w = jnp.clip(jnp.sum((c - q) * seg, axis=-1) / seg_len2, 0.0, 1.0)
        foot = q + w[:, None] * seg
        return jnp.min(jnp.sum((c - foot) ** 2, axis=-1))

    return _pattern_ascent(dist2_to_polygon, centre, dist2_to_polygon(centre),
                           knots[-1] / n_samples, n_iter=20)


def _edge_normals(q):
    seg = jnp.roll(q, -1, axis=0) - q
    t = seg / jnp.sqrt(jnp.sum(seg * seg, axis=-1))[:, None]
    return jnp.stack([t[:, 1], -t[:, 0]], axis=-1)


@functools.partial(jax.jit, static_argnames=("n_samples",))
def _inscribed_batch(x, *, n_samples):
    return jax.vmap(functools.partial(_inscribed_kernel, n_samples=n_samples))(x)


def inscribed_radius(outline, *, n_samples: int = 1024) -> jax.Array:
    """Radius of the largest circle inside a closed polygon (r_max = |min Φ|, §5.1).

    ``outline``: [n, 2] or [B, n, 2], length. Returns a scalar or [B], length.
    Shrinking-ball method on ``n_samples`` points spaced uniformly along the
    edges (edge normals), plus fans of 16 directions at reflex vertices, with
    all samples and vertices as obstacles; the best ball's centre is then
    refined by compass search on the exact distance to the edges. The
    result is a lower bound (the distance from a point inside); its error on
    the test shapes is given in tests/shape/test_descriptors.py.
    """
    x, batched = _as_outlines(outline)
    _check_positive(n_samples, "n_samples", integer=True)
    out = _inscribed_batch(x, n_samples=int(n_samples))
    return out if batched else out[0]


# ----------------------------------------------------------------------------- all three


@functools.partial(jax.jit, static_argnames=("n_samples", "window", "stride"))
def _rca_batch(x, smoothing, max_corner_radius, *, n_samples, window, stride):
    def one(p):
        details = _roundness_kernel(p, n_samples=n_samples, window=window, smoothing=smoothing,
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
    x, batched = _as_outlines(outlines, "outlines")
    args = _roundness_args(n_samples, window, smoothing, max_corner_radius)
    out = _rca_batch(x, args.pop("smoothing"), args.pop("max_corner_radius"), **args)
    return out if batched else tuple(a[0] for a in out)

"""Roundness R of closed 2D outlines, batched in JAX (capabilities M1; thesis eq. 5.1, §5.1).

R is the mean radius of curvature of the corners of the smoothed spline
through the points, divided by the radius r_max of the largest inscribed
circle: R = 1 for a disk, b/a for an ellipse. Outlines are ``[n, 2]`` or
``[B, n, 2]`` as in `granjax.shape.kernels2d`.

How R is computed (details in `roundness`):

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
5. r_max of the smoothed curve by the shrinking-ball method
   (`granjax.shape.inscribed2d.shrinking_ball`).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from granjax.shape.inscribed2d import shrinking_ball
from granjax.shape.kernels2d import as_outlines, check_positive, cross2, signed_area

__all__ = ["DEFAULT_SMOOTHING", "RoundnessDetails", "roundness", "roundness_args", "roundness_details",
           "roundness_kernel"]


# Jacobi sweeps for the spline system: contraction 1/2 per sweep, so the
# residual after k sweeps is 2^-k: 56 sweeps reach float64 resolution
# (2^-52), 26 float32's (2^-23), with margin.
_SPLINE_SWEEPS = {4: 26, 8: 56}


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
    area = jnp.abs(signed_area(p))
    ell = smoothing * jnp.sqrt(area / jnp.pi)
    q = 2.0 * jnp.pi * jnp.fft.fftfreq(n_samples, d=perimeter / n_samples)
    gain = jnp.exp(-0.5 * (q * ell) ** 2)

    def smooth(f):
        return jnp.real(jnp.fft.ifft(jnp.fft.fft(f, axis=0) * gain[:, None], axis=0)).astype(p.dtype)

    return smooth(x), smooth(dx), smooth(ddx)


def _window_min(r, window: int):
    """min of r over the circular window [i − window, i + window], by doubling (log₂ rolls)."""
    length = 2 * window + 1
    span, m = 1, r
    while 2 * span <= length:
        m = jnp.minimum(m, jnp.roll(m, -span))  # m[j] = min r[j .. j + 2·span − 1]
        span *= 2
    return jnp.minimum(jnp.roll(m, window), jnp.roll(m, window - (length - span)))


def roundness_kernel(p, *, n_samples, window, smoothing, max_corner_radius, stride):
    """Roundness of one outline [n, 2]; returns RoundnessDetails (unbatched)."""
    shift = jnp.mean(p, axis=0)
    q = p - shift
    ccw = signed_area(q) > 0
    q = jnp.where(ccw, q, q[::-1])
    x, dx, ddx = _spline_samples(q, n_samples, smoothing)
    speed = jnp.sqrt(jnp.sum(dx * dx, axis=-1))
    kappa = cross2(dx, ddx) / speed ** 3
    normal = jnp.stack([dx[:, 1], -dx[:, 0]], axis=-1) / speed[:, None]  # outward for CCW
    r_max = shrinking_ball(x, normal, stride)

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


def roundness_args(n_samples, window, smoothing, max_corner_radius):
    """Validated keyword arguments of `roundness_kernel` (with the r_max stride)."""
    check_positive(n_samples, "n_samples", integer=True)
    check_positive(window, "window", integer=True)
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
    kernel = functools.partial(roundness_kernel, n_samples=n_samples, window=window,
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
    x, batched = as_outlines(outline)
    args = roundness_args(n_samples, window, smoothing, max_corner_radius)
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

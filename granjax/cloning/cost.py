"""The GA cost of eq. 5.4, for a whole population in one jit-compiled call.

cost = (C − C*)² + (R − R*)² + (A − A*)²
       + P · #{corners with r_i / r_max < 0.08} + P · SI + P · BN          (eq. 5.4)

The grain of an individual is the periodic cubic spline through its control
points, sampled at ``n_samples`` ordered points — exactly the curve on which
`granjax.shape.roundness` finds corners. C, A and the self-intersection test
are evaluated on those samples (the grain), not on the control polygon.

* SI: exact segment-intersection predicates (`granjax.shape.self_intersects`;
  any proper crossing or touching of non-adjacent segments).
* C and SI are evaluated on every ``geometry_stride``-th sample (default 4:
  125 of 500 points). Both are O(n²) per outline; on the smooth spline the
  decimated polygon's area and hull area differ from the full sampling's by
  O((2π/125)²/6) ≈ 4e-4 relative, and their ratio by far less (the errors of
  area and hull area cancel to first order), below the GA's tolerance on C
  (√0.0005 ≈ 0.022). A crossing of the spline shows as a crossing of the
  decimated polygon unless it is smaller than ~4 sample spacings.
* BN (bottleneck, §5.1 "two opposite points within a distance 7"): control
  points i and i + n/2 ("opposite" along the outline) closer than
  ``bottleneck_distance``. n is even in every configuration the GA uses
  (8 in the thesis); for odd n the partner is i + (n − 1)/2.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from granjax.shape import descriptors as d2

def population_cost_fn(params):
    """A jitted ``f(control_xy [P, n, 2], target [P, 3] or [3]) -> (cost [P], terms)``.

    ``terms`` holds per-individual R, C, A, n_sharp, self_intersecting and
    bottleneck ([P] each) and the sampled outlines ([P, n_samples, 2]).
    The function is cached on the parameters it depends on, so successive
    batches of a library (and GAs with other operator settings) reuse one
    compiled program per input shape instead of compiling again.
    """
    return _cost_fn(params.n_samples, float(params.corner_ratio_min), float(params.penalty),
                    float(params.bottleneck_distance), params.geometry_stride)

@functools.lru_cache(maxsize=16)
def _cost_fn(n_samples, ratio_min, penalty, bn, stride):
    @jax.jit
    def f(xy, target):
        det = d2.roundness_details(xy, n_samples=n_samples)
        samples = det.samples
        R = det.R
        C = d2.convexity(samples[:, ::stride])
        A = d2.aspect_ratio(samples)
        si = d2.self_intersects(samples[:, ::stride])
        sharp = det.is_corner & (det.radius < ratio_min * det.r_max[:, None])
        n_sharp = jnp.sum(sharp, axis=1)
        n = xy.shape[1]
        opposite = jnp.roll(xy, -(n // 2), axis=1)
        gap = jnp.min(jnp.linalg.norm(xy - opposite, axis=-1), axis=1)
        bottleneck = gap < bn
        target = jnp.broadcast_to(target, (xy.shape[0], 3))
        cost = ((C - target[:, 1]) ** 2 + (R - target[:, 0]) ** 2 + (A - target[:, 2]) ** 2
                + penalty * (n_sharp + si.astype(xy.dtype) + bottleneck.astype(xy.dtype)))
        # A degenerate individual (e.g. all points collapsed) can give NaN
        # descriptors; it must lose every tournament, not poison the minimum.
        cost = jnp.where(jnp.isfinite(cost), cost, 10 * penalty)
        terms = dict(R=R, C=C, A=A, n_sharp=n_sharp, self_intersecting=si,
                     bottleneck=bottleneck, samples=samples)
        return cost, terms

    return f

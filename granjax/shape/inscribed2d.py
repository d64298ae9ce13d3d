"""Largest inscribed circle of a closed 2D curve or polygon, batched in JAX (r_max of capabilities M1; §5.1).

* `shrinking_ball`: r_max of a sampled smooth closed curve with outward unit
  normals — the r_max of `granjax.shape.roundness2d` — by the shrinking-ball
  method (Ma, Bae, Choi, Kwon 2012) on every ``stride``-th sample: the largest
  ball tangent at sample i (centre p_i − t n_i) that contains no other sample
  has t_i = min_j |d|² / (2 d·n_i), d = p_i − p_j, over the j with d·n_i > 0;
  then a compass search of the best centre against the nearest samples at
  full resolution. Error ≤ 6e-5 r_max on the test shapes (disk, ellipses,
  rounded squares; most of it the smoothing's shrinkage of the curve).
* `inscribed_radius`: r_max of a polygon (outline ``[n, 2]`` or ``[B, n, 2]``,
  as in `granjax.shape.kernels2d`), the shrinking ball on points along its
  edges and fans at its reflex vertices, refined on the exact distance to the
  edges.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from granjax.shape.kernels2d import as_outlines, check_positive, cross2, signed_area

__all__ = ["inscribed_radius", "shrinking_ball"]


# ----------------------------------------------------------------------------- sampled curve


def shrinking_ball(x, normal, stride: int, n_near: int = 64):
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


# ----------------------------------------------------------------------------- polygon


def _inscribed_kernel(p, *, n_samples):
    shift = jnp.mean(p, axis=0)
    q = p - shift
    q = jnp.where(signed_area(q) > 0, q, q[::-1])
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
    turn = jnp.arctan2(cross2(prev_n, next_n), jnp.sum(prev_n * next_n, axis=-1))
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
    x, batched = as_outlines(outline)
    check_positive(n_samples, "n_samples", integer=True)
    out = _inscribed_batch(x, n_samples=int(n_samples))
    return out if batched else out[0]

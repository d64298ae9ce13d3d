"""Level-set grids: interpolation of the signed distance Φ and its gradient.

All kernels here are written for one point and one grid (unbatched) and batched
with `jax.vmap` at the call site. Conventions (capabilities G1/G2):

* ``phi[i, j(, k)]`` is Φ at ``origin + spacing * (i, j(, k))``; Φ < 0 inside.
* ``grid_shape`` is the number of valid grid points per axis. Grids of several
  templates are padded to a common array shape; points beyond ``grid_shape`` are
  never read.
* Outside the valid grid, Φ is continued as Φ(x_c) + |x − x_c| with x_c the
  nearest point of the grid box. It is positive (grids carry a positive margin
  around the grain), continuous, and its gradient points away from the box — a
  "safe positive value" in the sense of capabilities G2.

Two interpolants:

* ``smooth=False``: bilinear (2D) / trilinear (3D), the LS-DEM standard
  (Kawamoto et al. 2016). C⁰: ∇Φ jumps across cell faces.
* ``smooth=True``: Catmull-Rom cubic convolution (Keys 1981, a = −1/2) per axis,
  4^d points. C¹ and interpolating (exact at grid points, reproduces quadratics),
  for gradient-based work where forces must be differentiable in positions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _axis_weights(t, smooth: bool):
    """Interpolation weights along one axis at fraction t: linear (offsets 0, 1) or Keys'
    (a = −1/2) cubic convolution (offsets −1, 0, 1, 2)."""
    if smooth:
        t2, t3 = t * t, t * t * t
        return jnp.stack([0.5 * (-t3 + 2 * t2 - t), 0.5 * (3 * t3 - 5 * t2 + 2),
                          0.5 * (-3 * t3 + 4 * t2 + t), 0.5 * (t3 - t2)])
    return jnp.stack([1.0 - t, t])


def stacked_value(phi, t, origin, spacing, grid_shape, x, *, smooth: bool = False):
    """Φ of grid ``t`` of a stack ``phi`` [T, *G] at one point ``x`` [d] (``origin`` [d],
    ``spacing`` and ``grid_shape`` [d] of that grid): the one unbatched interpolant.

    Reads one 2^d (4^d if smooth) block of the stack with a single dynamic slice (a slice
    gather under vmap, where ``t`` may be traced) instead of 2^d scalar gathers; `value` is
    this on a stack of one grid. At the border the cubic stencil's indices are clamped to
    the valid grid (constant extrapolation of the edge value, still C¹ inside).
    """
    d = x.shape[0]
    n = jnp.asarray(grid_shape, jnp.int32)
    h = spacing
    u = (x - origin) / h
    u_c = jnp.clip(u, 0.0, (n - 1).astype(u.dtype))
    i0 = jnp.clip(jnp.floor(u_c), 0, n - 2).astype(jnp.int32)
    frac = u_c - i0
    width = 4 if smooth else 2
    start = jnp.clip(i0 - 1, 0, n - 4) if smooth else i0
    t = jnp.asarray(t, jnp.int32)
    block = jax.lax.dynamic_slice(phi, (t, *[start[k] for k in range(d)]), (1,) + (width,) * d)[0]
    value = block
    for k in range(d):
        w = _axis_weights(frac[k], smooth)
        if smooth:
            # stencil index i0 + o − 1, clamped to the valid grid, relative to the block start
            local = jnp.clip(i0[k] + jnp.arange(4) - 1, 0, n[k] - 1) - start[k]
            w = jnp.sum(w[:, None] * (local[:, None] == jnp.arange(4)[None, :]), axis=0)
        value = jnp.tensordot(w, value, axes=([0], [0]))
    sq = jnp.sum((u - u_c) ** 2)
    ok = sq > 0
    return value + h * jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def value(phi, origin, spacing, x, grid_shape=None, *, smooth: bool = False):
    """Φ at one point ``x`` [d] (same length unit as ``origin``/``spacing``).

    Args:
      phi: [*G] signed-distance samples (d = phi.ndim axes).
      origin: [d] position of grid point 0.
      spacing: scalar grid spacing h.
      x: [d] query point in the grid's (body) frame.
      grid_shape: [d] number of valid points per axis (defaults to phi.shape).
      smooth: use the C¹ Catmull-Rom interpolant instead of (bi/tri)linear.
    """
    n = jnp.asarray(phi.shape if grid_shape is None else grid_shape, dtype=jnp.int32)
    return stacked_value(phi[None], 0, origin, spacing, n, x, smooth=smooth)


def value_and_grad(phi, origin, spacing, x, grid_shape=None, *, smooth: bool = False):
    """(Φ(x), ∇Φ(x)) at one point; ∇Φ is the (unnormalised) outward normal."""
    return jax.value_and_grad(
        lambda p: value(phi, origin, spacing, p, grid_shape, smooth=smooth)
    )(x)


def grid_points(origin, spacing, shape):
    """[*shape, d] coordinates of all grid points (numpy-friendly helper)."""
    axes = [origin[k] + spacing * jnp.arange(shape[k]) for k in range(len(shape))]
    return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1)

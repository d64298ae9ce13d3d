"""Level-set grids: interpolation of the signed distance Φ and its gradient.

All kernels here are written for one point and one grid (unbatched) and batched
with `jax.vmap` at the call site. Conventions (SPEC G1/G2):

* ``phi[i, j(, k)]`` is Φ at ``origin + spacing * (i, j(, k))``; Φ < 0 inside.
* ``grid_shape`` is the number of valid grid points per axis. Grids of several
  templates are padded to a common array shape; points beyond ``grid_shape`` are
  never read.
* Outside the valid grid, Φ is continued as Φ(x_c) + |x − x_c| with x_c the
  nearest point of the grid box. It is positive (grids carry a positive margin
  around the grain), continuous, and its gradient points away from the box — a
  "safe positive value" in the sense of SPEC G2.

Two interpolants:

* ``smooth=False``: bilinear (2D) / trilinear (3D), the LS-DEM standard
  (Kawamoto et al. 2016). C⁰: ∇Φ jumps across cell faces.
* ``smooth=True``: Catmull-Rom cubic convolution (Keys 1981, a = −1/2) per axis,
  4^d points. C¹ and interpolating (exact at grid points, reproduces quadratics),
  for gradient-based work where forces must be differentiable in positions.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp


def _safe_norm(v):
    """|v| with a zero (not NaN) derivative at v = 0 (double-where trick)."""
    sq = jnp.sum(v * v)
    nonzero = sq > 0
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def _linear_value(phi, u, n):
    d = u.shape[0]
    i0 = jnp.clip(jnp.floor(u), 0, n - 2).astype(jnp.int32)
    t = u - i0
    value = 0.0
    for corner in itertools.product((0, 1), repeat=d):
        c = jnp.asarray(corner)
        w = jnp.prod(jnp.where(c == 1, t, 1.0 - t))
        value = value + w * phi[tuple(i0 + c)]
    return value


def _catmull_rom_weights(t):
    """Keys (a = −1/2) cubic convolution weights for offsets −1, 0, 1, 2."""
    t2 = t * t
    t3 = t2 * t
    return jnp.stack([
        0.5 * (-t3 + 2 * t2 - t),
        0.5 * (3 * t3 - 5 * t2 + 2),
        0.5 * (-3 * t3 + 4 * t2 + t),
        0.5 * (t3 - t2),
    ])


def _cubic_value(phi, u, n):
    d = u.shape[0]
    i0 = jnp.clip(jnp.floor(u), 0, n - 2).astype(jnp.int32)
    t = u - i0
    w = [_catmull_rom_weights(t[k]) for k in range(d)]
    value = 0.0
    for offs in itertools.product(range(4), repeat=d):
        # Indices beyond the valid grid are clamped: at the border the stencil
        # degrades to constant extrapolation of the edge value (still C¹ inside).
        idx = tuple(jnp.clip(i0[k] + offs[k] - 1, 0, n[k] - 1) for k in range(d))
        wt = 1.0
        for k in range(d):
            wt = wt * w[k][offs[k]]
        value = value + wt * phi[idx]
    return value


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
    u = (x - origin) / spacing
    u_c = jnp.clip(u, 0.0, (n - 1).astype(u.dtype))
    inside = _cubic_value(phi, u_c, n) if smooth else _linear_value(phi, u_c, n)
    return inside + spacing * _safe_norm(u - u_c)


def value_and_grad(phi, origin, spacing, x, grid_shape=None, *, smooth: bool = False):
    """(Φ(x), ∇Φ(x)) at one point; ∇Φ is the (unnormalised) outward normal."""
    return jax.value_and_grad(
        lambda p: value(phi, origin, spacing, p, grid_shape, smooth=smooth)
    )(x)


def grid_points(origin, spacing, shape):
    """[*shape, d] coordinates of all grid points (numpy-friendly helper)."""
    axes = [origin[k] + spacing * jnp.arange(shape[k]) for k in range(len(shape))]
    return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1)

"""The shared layer of the 2D descriptors (capabilities M1–M3): outline arguments, batching, polygon primitives.

An outline is a closed polygon ``[n, 2]`` (first point not repeated, either
orientation). Every public 2D descriptor accepts one outline ``[n, 2]`` or a
batch of outlines with equal point count ``[B, n, 2]`` (checked by
`as_outlines`) and returns a scalar or ``[B]``; the kernels are written for
one outline and batched with `jax.vmap` (`batch_kernel`), so a whole GA
population is evaluated in one jitted call.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["as_outlines", "batch_kernel", "check_positive", "cross2", "signed_area"]


# ----------------------------------------------------------------------------- input checks


def as_outlines(outline, name: str = "outline"):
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


def check_positive(value, name: str, integer: bool = False):
    """ValueError unless value > 0 (a positive integer when ``integer``)."""
    if integer and (int(value) != value or value < 1):
        raise ValueError(f"{name} must be a positive integer, got {value}")
    if not integer and not value > 0:
        raise ValueError(f"{name} must be > 0, got {value}")


# ----------------------------------------------------------------------------- polygon primitives


def cross2(a, b):
    """z-component of the 2D cross product a × b over the last axis."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def signed_area(p):
    """Signed shoelace area of one polygon [n, 2] (positive counterclockwise)."""
    return 0.5 * jnp.sum(cross2(p, jnp.roll(p, -1, axis=0)))


# ----------------------------------------------------------------------------- batching


def batch_kernel(kernel):
    """Apply an unbatched kernel to [n, 2] or [B, n, 2] input."""
    def wrapper(outline):
        x, batched = as_outlines(outline)
        out = _jit_vmap(kernel)(x)
        return out if batched else jax.tree_util.tree_map(lambda a: a[0], out)
    wrapper.__wrapped__ = kernel
    return wrapper


@functools.cache
def _jit_vmap(kernel):
    return jax.jit(jax.vmap(kernel))

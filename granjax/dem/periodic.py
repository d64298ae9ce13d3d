"""Periodic boundaries: the periodic cell, minimum images and the per-pair image shift.

A periodic box is described by ``Params.period`` (per axis the period L_a, 0 = not
periodic; None when no axis is periodic) and ``Params.origin`` (the lower corner
of the periodic cell). Positions are **never wrapped** in the `State`: a grain that
crosses the cell keeps its unwrapped coordinate (so the rebuild trigger, the
trajectories and the momenta stay continuous). Every pair quantity uses the
minimum-image convention instead: for a listed pair (i, j) the image of j nearest
i is x_j + s_ij with the **image shift**

    s_ij = −L ∘ round((x_j − x_i) / L)      (0 on non-periodic axes),

computed once per force evaluation (`pair_shift`; `narrow.narrow_phase` stores it in
`PairGeometry.shift`, `step` passes it on in `ContactForces.shift`) and used for
everything that pairs x_i with x_j: the pruning of the candidates, the culling
of nodes, the node transforms of both directions, the torque arms, the relative
velocity at the contact point and the Love–Weber branch vectors. With
L_a ≥ 3 × the broad-phase cutoff (2 r_max + skin, checked by `broad.BroadPhase`) a pair
within reach has exactly one image closer than L_a / 2, so the choice is unique.

Only jax-md sees wrapped positions: its cell list runs on (x − origin) mod L on
the periodic axes with a cell box equal to the period there.
"""

from __future__ import annotations

import math

import numpy as np
import jax.numpy as jnp

from granjax.dem import jaxmd_modules
from granjax.dem import walls as walls_mod


def normalize(period, origin, dim: int):
    """Validated (period, origin) as static tuples of floats (period None: nothing periodic).

    ``period``: None, a scalar (every axis periodic with that period) or a length-``dim``
    sequence whose entries are the periods, None or 0 for a non-periodic axis.
    ``origin``: the periodic cell's lower corner, [dim] (default 0).
    """
    if period is None:
        if origin is not None:
            raise ValueError("origin is the lower corner of the periodic cell: give a period too")
        return None, None
    if np.ndim(period) == 0:
        period = [period] * dim
    period = list(period)
    if len(period) != dim:
        raise ValueError(f"period must be a scalar or have {dim} entries (one per axis, "
                         f"0 or None = not periodic), got {len(period)}")
    out = []
    for a, val in enumerate(period):
        v = 0.0 if val is None else float(val)
        if not math.isfinite(v) or v < 0:
            raise ValueError(f"period along axis {a} is {val}: it must be a finite length > 0 "
                             "(or 0 / None for a non-periodic axis)")
        out.append(v)
    if not any(v > 0 for v in out):
        if origin is not None:
            raise ValueError("origin given but no axis is periodic")
        return None, None
    org = np.zeros(dim) if origin is None else np.asarray(origin, dtype=np.float64)
    if org.shape != (dim,) or not np.all(np.isfinite(org)):
        raise ValueError(f"origin must be a finite [{dim}] vector, got {origin}")
    return tuple(out), tuple(float(o) for o in org)


def periodic_axes(period) -> np.ndarray:
    """[d] bool mask of the periodic axes (all False for period None)."""
    return np.zeros(0, bool) if period is None else np.asarray(period) > 0


def check_walls(walls, period) -> None:
    """ValueError for a wall that is not invariant under a translation along a periodic axis.

    An image of a grain one period away would see the wall at another distance, so a
    wall must be "parallel" to every periodic axis: a plane's normal must be orthogonal
    to them (a floor under a laterally periodic strip is fine; a plane normal to a
    periodic axis would be crossed by images); a 3D cylinder is allowed only with its
    axis along the (single) periodic axis (a periodic pipe); circles (2D) and frusta
    vary along every axis and cannot be combined with periodic axes.
    """
    if period is None or walls.n_walls == 0:
        return
    per = periodic_axes(period)
    kind, axis = np.asarray(walls.kind), np.asarray(walls.axis)
    d = axis.shape[1]
    for w in range(kind.shape[0]):
        bad = []
        for a in np.flatnonzero(per):
            if kind[w] == walls_mod.PLANE:
                if abs(axis[w, a]) > 1e-12:
                    bad.append(a)
            elif kind[w] == walls_mod.CYLINDER and d == 3:
                if abs(abs(axis[w, a]) - 1.0) > 1e-12:  # the cylinder axis must be along a
                    bad.append(a)
            else:
                bad.append(a)
        if bad:
            name = {walls_mod.PLANE: "plane", walls_mod.CYLINDER: "cylinder" if d == 3 else "circle",
                    walls_mod.FRUSTUM: "frustum"}[int(kind[w])]
            raise ValueError(
                f"wall {w} ({name}, axis/normal {axis[w].tolist()}) is not invariant along the "
                f"periodic axis {int(bad[0])} (period {period[int(bad[0])]}): its images would "
                "cross it. Plane normals must be orthogonal to the periodic axes; a 3D cylinder "
                "must have its axis along the only periodic axis; circles and frusta cannot be "
                "used with periodic axes")


def _consts(period, dtype):
    per = periodic_axes(period)
    length = np.where(per, np.asarray(period, dtype=np.float64), 1.0)
    return jnp.asarray(per), jnp.asarray(length, dtype=dtype)


def image_shift(dx, period):
    """[..., d] shift s with x_j + s the image of j nearest i, for dx = x_j − x_i [..., d].

    s = −L round(dx / L) on the periodic axes, exactly 0 elsewhere (zeros for period None).
    """
    if period is None:
        return jnp.zeros_like(dx)
    per, length = _consts(period, dx.dtype)
    return jnp.where(per, -length * jnp.round(dx / length), 0.0)


def pair_shift(x, pairs, period):
    """[P, d] image shift s of every listed pair: x_j + s is the image of j nearest x_i.

    Exactly 0 on non-periodic axes (and everywhere for period None); padding rows give 0.
    The one place where the image of a pair is chosen: `narrow.narrow_phase` stores it in
    `PairGeometry.shift`, and the step, the contact forces and the stresses use that.
    """
    n = x.shape[0]
    if period is None:
        return jnp.zeros((pairs.shape[0], x.shape[1]), x.dtype)
    xi = x[jnp.minimum(pairs[:, 0], n - 1)]
    xj = x[jnp.minimum(pairs[:, 1], n - 1)]
    return image_shift(xj - xi, period)


def min_image(dx, period):
    """Minimum-image displacement dx − L round(dx / L) on the periodic axes (dx itself elsewhere)."""
    if period is None:
        return dx
    per, length = _consts(period, dx.dtype)
    return jnp.where(per, dx - length * jnp.round(dx / length), dx)


def to_cell(x, lo, period):
    """Positions for jax-md's cell list: x − lo, wrapped into [0, L) on the periodic axes."""
    y = x - lo
    if period is None:
        return y
    per, length = _consts(period, y.dtype)
    wrapped = jnp.mod(y, length)
    wrapped = jnp.where(wrapped >= length, wrapped - length, wrapped)  # mod can round up to L
    return jnp.where(per, wrapped, y)


def displacement_fn(period):
    """jax-md displacement: minimum image on the periodic axes, free space elsewhere."""
    space = jaxmd_modules.module("space")

    if period is None:
        return space.free()[0]

    def displacement(ra, rb, **unused):
        return min_image(ra - rb, period)

    return displacement

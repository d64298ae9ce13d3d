"""The narrow phase's level-set lookups: Φ and ∇Φ of the grain templates at body-frame points.

* `phi_lookup_linear`: the batched (bi/tri)linear lookup of the narrow phase, in
  structure-of-arrays form, optionally reading one row of a `coefficient_table` per point;
* `phi_value` / `phi_value_and_grad`: one point of one template, the interpolant of
  `granjax.shape.levelset` (linear or C¹ Catmull-Rom) on the stacked template grids;
* `lookup_lipschitz`: a Lipschitz bound of the linear lookup where the node list's
  level-set test needs it.
"""

from __future__ import annotations

import math

import numpy as np
import jax
import jax.numpy as jnp

from granjax.shape import levelset


def phi_value(templates, t, y, smooth: bool = False):
    """Φ of template t at body-frame point y [d] (`granjax.shape.levelset.stacked_value`).
    Outside the valid grid Φ continues as Φ(x_c) + |y − x_c|."""
    return levelset.stacked_value(templates.phi, t, templates.origin[t], templates.spacing[t],
                                  templates.grid_shape[t], y, smooth=smooth)


def phi_value_and_grad(templates, t, y, smooth: bool = False):
    """(Φ, ∇Φ) of template t at body-frame point y [d] (`phi_value`)."""
    return jax.value_and_grad(lambda p: phi_value(templates, t, p, smooth))(y)


def coefficient_table(templates):
    """[T·G, 2^d]: for every grid point (flattened over the templates' common grid shape G)
    the coefficients of the multilinear interpolant on the cell it is the lower corner of,
    Φ(f) = Σ_S c_S Π_{k ∈ S} f_k with f ∈ [0, 1]^d the point's place in the cell, over the
    subsets S of the axes (column a is the subset with indicator ``np.ndindex(2, ..., 2)[a]``).
    c_S = Σ_{c ⊆ S} (−1)^{|S| − |c|} Φ_c is the Möbius inversion of the cell's corner values
    (2D: c_0 = Φ_00, c_y = Φ_01 − Φ_00, c_x = Φ_10 − Φ_00, c_xy = Φ_11 − Φ_10 − Φ_01 + Φ_00).
    The last plane per axis repeats its edge; a lookup never reads it, as its cell index is
    clipped to n − 2. A linear function of ``templates.phi``, so gradients with respect to
    the level-set values flow through it.

    Why coefficients, not the corner values: each output of a lookup is its own expression
    in XLA's CPU fusion (`phi_lookup_linear`), and ∂Φ/∂f_k reads only the 2^(d−1)
    coefficients whose S holds k, with fewer operations than differencing corners
    (benchmarks/bench_lookup.py)."""
    phi = templates.phi
    d = phi.ndim - 1
    g = phi.shape[1:]
    padded = jnp.pad(phi, ((0, 0),) + ((0, 1),) * d, mode="edge")
    offs = list(np.ndindex(*(2,) * d))
    corner = {}
    for off in offs:
        sl = (slice(None),) + tuple(slice(o, o + g[k]) for k, o in enumerate(off))
        corner[off] = padded[sl].reshape(-1)
    # c_S by finite differences along the axes in S, one axis at a time (exact in the
    # corner values' arithmetic: each difference is one subtraction of two coefficients)
    coef = dict(corner)
    for k in range(d):
        coef = {o: (coef[o] - coef[o[:k] + (0,) + o[k + 1:]]) if o[k] else coef[o]
                for o in offs}
    return jnp.stack([coef[o] for o in offs], -1)


def use_coefficient_table(templates, n_points: int) -> bool:
    """Whether the narrow phase builds a `coefficient_table` for ``n_points`` lookups: when
    the table (T·G rows, rebuilt at each evaluation) is not much larger than the lookups it
    serves: one row gather per point is faster on the CPU than 2^d scalar gathers
    (benchmarks/bench_lookup.py)."""
    return int(np.prod(templates.phi.shape)) <= 4 * n_points


def _multilinear(coef, f, d, skip=None):
    """Σ_S coef[S] Π_{k ∈ S, k ≠ skip} f_k over the subsets S (indicator tuples) in ``coef``,
    nested axis by axis from the last (Horner in each axis)."""
    cur = dict(coef)
    for k in reversed(range(d)):
        if k == skip:
            continue
        nxt = {}
        for o, v in cur.items():
            key = o[:k] + (0,) + o[k + 1:]
            v = v * f[k] if o[k] else v
            nxt[key] = v if key not in nxt else nxt[key] + v
        cur = nxt
    (v,) = cur.values()
    return v


def phi_lookup_linear(templates, t, y, table=None, columns: bool = False):
    """(Φ [S], ∇Φ [S, d]) of the (bi/tri)linear interpolant at body-frame points y [S, d] of
    templates t [S] (int array, or None for template 0): the narrow phase's batched lookup.

    Same values and gradients as ``vmap(phi_value_and_grad)`` (tested), computed in
    structure-of-arrays form: the grid corners gathered from the flattened grids (one
    gather per corner), or with ``table`` = `coefficient_table` one row of 2^d multilinear
    coefficients per point; the interpolation and its analytic gradient are elementwise
    arithmetic on [S] vectors (XLA on the CPU vectorises those, not the reductions over
    tiny trailing axes that the per-point form lowers to). Outside the valid grid Φ
    continues as Φ(x_c) + |y − x_c|. ``columns``: ∇Φ as a tuple of d [S] columns instead
    of [S, d] (the narrow phase's form: no interleaved copy).
    """
    s_count, d = y.shape
    phi = templates.phi
    g = phi.shape[1:]
    flat = phi.reshape(-1)
    if t is None:
        org = [templates.origin[0, k] for k in range(d)]
        h = templates.spacing[0]
        n = [templates.grid_shape[0, k] for k in range(d)]
        base = jnp.zeros((s_count,), jnp.int32)
    else:
        org = [templates.origin[t, k] for k in range(d)]
        h = templates.spacing[t]
        n = [templates.grid_shape[t, k] for k in range(d)]
        base = t.astype(jnp.int32) * int(np.prod(g))
    u = [(y[:, k] - org[k]) / h for k in range(d)]
    uc = [jnp.clip(u[k], 0.0, (n[k] - 1).astype(u[k].dtype)) for k in range(d)]
    # the cell: uc ≥ 0, so truncation is floor (and cheaper on the CPU: one convert)
    i0 = [jnp.clip(uc[k].astype(jnp.int32), 0, n[k] - 2) for k in range(d)]
    f = [uc[k] - i0[k] for k in range(d)]
    stride = [int(np.prod(g[k + 1:])) for k in range(d)]
    idx = base + sum(i0[k] * stride[k] for k in range(d))
    offs = list(np.ndindex(*(2,) * d))
    if table is not None:  # one row of 2^d coefficients per point (idx is in range)
        rows = table.at[idx].get(mode="promise_in_bounds")
        coef = {o: rows[:, a] for a, o in enumerate(offs)}
        value = _multilinear(coef, f, d)
        gf = [_multilinear({o: c for o, c in coef.items() if o[k]}, f, d, skip=k)
              for k in range(d)]
    else:
        corner = {off: flat[idx + sum(o * stride[k] for k, o in enumerate(off))]
                  for off in offs}
        # interpolate axis by axis from the last; carry ∂/∂f of the axes already eliminated
        vals = {off: (corner[off], [None] * d) for off in corner}
        for k in reversed(range(d)):
            nxt = {}
            for off in {o[:k] for o in vals}:
                (a, ga), (b, gb) = vals[off + (0,)], vals[off + (1,)]
                grad = [None if ga[m] is None else ga[m] + f[k] * (gb[m] - ga[m])
                        for m in range(d)]
                grad[k] = b - a
                nxt[off] = (a + f[k] * (b - a), grad)
            vals = nxt
        value, gf = vals[()]
    # d/dy: 1/h per axis inside the grid, 0 along axes where y was clamped (as jnp.clip's
    # derivative); the outside continuation adds h|u − u_c| and its gradient
    e = [u[k] - uc[k] for k in range(d)]
    sq = sum(ek * ek for ek in e)
    ok = sq > 0
    dist = jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)
    inv = jnp.where(ok, 1.0 / jnp.where(ok, dist, 1.0), 0.0)
    grad = [jnp.where(e[k] == 0, gf[k] / h, 0.0) + e[k] * inv for k in range(d)]
    return value + h * dist, (tuple(grad) if columns else jnp.stack(grad, -1))


def lookup_lipschitz(templates, margin: float, skin: float) -> float:
    """A Lipschitz bound L of the (bi/tri)linear lookup `phi_lookup_linear` where it matters
    for the node list's level-set test Φ < margin + L·skin (`NodeList`), which is exact with it.

    A listed-out node (Φ ≥ cut = margin + L·skin at the build) that touches later
    (Φ < margin) has crossed the band margin ≤ Φ ≤ cut along its path, shorter than skin
    in the host's frame; in the band Φ drops by cut − margin = L·skin, so L only has to
    bound |∇Φ| in the cells whose corner values reach into the band (not at the medial
    axis deep inside, where a sphere's sampled distance has corner gradients up to √d).
    Inside a cell |∇Φ| is largest at a corner (each component is constant along its own
    axis and multilinear in the others, so |∇Φ|² is convex along every axis), where it is
    the vector of the cell's edge differences / h. The band depends on L, so L starts at
    √d and is lowered to the band's value (the smaller band's cells are a subset). Outside
    the grid Φ continues as Φ(x_c) + |y − x_c|, with gradient norm ≤ √(1 + L²): a node
    outside can reach Φ < margin only through the grid, so L suffices where the grid's
    boundary values are all ≥ cut, else √(1 + L²) is returned. Host-side numpy, once
    per broad phase (per contact margin)."""
    phi = np.asarray(templates.phi, np.float64)
    shapes = np.asarray(templates.grid_shape)
    spacing = np.asarray(templates.spacing, np.float64).reshape(-1)
    d = phi.ndim - 1
    cells, bounds = [], []
    for t in range(phi.shape[0]):
        n = [int(v) for v in shapes[t]]
        g = phi[(t,) + tuple(slice(0, v) for v in n)]
        h = float(spacing[t])
        diffs = [np.diff(g, axis=k) / h for k in range(d)]
        g2 = lo = hi = None
        for corner in np.ndindex(*(2,) * d):
            cell = tuple(slice(o, o + v - 1) for o, v in zip(corner, n))
            sq = sum(diffs[k][tuple(slice(None) if j == k else cell[j] for j in range(d))] ** 2
                     for k in range(d))
            val = g[cell]
            g2 = sq if g2 is None else np.maximum(g2, sq)
            lo = val if lo is None else np.minimum(lo, val)
            hi = val if hi is None else np.maximum(hi, val)
        cells.append((np.sqrt(g2).ravel(), lo.ravel(), hi.ravel()))
        bounds.append(min(float(np.min(np.take(g, i, axis=k))) for k in range(d) for i in (0, -1)))
    lip = math.sqrt(d)
    for _ in range(20):
        cut = margin + lip * skin
        band = max(float(np.max(gn[(lo <= cut) & (hi >= margin)], initial=0.0))
                   for gn, lo, hi in cells)
        if band <= lip:
            lip = max(band, 1e-3)
            break
        lip = band
    cut = margin + lip * skin
    if min(bounds) < cut:
        lip = math.sqrt(1.0 + lip * lip)
    return lip * (1.0 + 1e-6)  # (1e-6: round-off of the float32 lookup's arithmetic)
